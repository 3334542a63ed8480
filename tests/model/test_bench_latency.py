from benchmarks import latency


def test_latency_bench_reports_cold_and_warm(test_checkpoint, tiny_data, monkeypatch):
    monkeypatch.setenv("VITATOUCH_BENCH_DATA", str(tiny_data))
    result = latency.run(quick=True, checkpoint=str(test_checkpoint))
    assert result["pairs"] == 4 and result["questions"] == 16
    timed = ("all_questions", "closed_cold", "closed_warm", "encode", "familiarity", "routing")
    for kind in timed:
        assert result[kind]["p50_ms"] > 0 and result[kind]["n"] > 0
    assert result["tactile_frame"]["n"] == 4 and result["tactile_frame"]["p50_ms"] > 0  # once a pair
    assert result["all_questions"]["n"] == 16
    assert isinstance(result["meets_paper"], bool)
