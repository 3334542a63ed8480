import json

from cli import main


def test_latency_bench_reports_cold_and_warm(test_checkpoint, tiny_data, monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("VITATOUCH_BENCH_DATA", str(tiny_data))
    out = tmp_path / "latency.json"
    code = main(["bench", "latency", "--quick", "--checkpoint", str(test_checkpoint), "--json", str(out)])
    assert code == 0, capsys.readouterr().err
    result = json.loads(out.read_text())["latency"]
    from vitatouch.checkpoint import read_revision

    assert result["checkpoint"]["checkpoint"] == read_revision(test_checkpoint)
    assert result["pairs"] == 4 and result["questions"] == 16
    timed = ("all_questions", "closed_cold", "closed_warm", "encode", "familiarity", "routing")
    for kind in timed:
        assert result[kind]["p50_ms"] > 0 and result[kind]["n"] > 0
    assert result["tactile_frame"]["n"] == 4 and result["tactile_frame"]["p50_ms"] > 0  # once a pair
    assert result["all_questions"]["n"] == 16
    assert isinstance(result["meets_paper"], bool)
