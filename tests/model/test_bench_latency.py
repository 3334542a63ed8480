import json

from cli import main


def test_latency_bench_reports_cold_and_warm(test_checkpoint, tiny_data, tmp_path, capsys):
    out = tmp_path / "latency.json"
    argv = ["bench", "latency", "--quick", "--data", str(tiny_data), "--checkpoint", str(test_checkpoint)]
    code = main([*argv, "--json", str(out)])
    assert code == 0, capsys.readouterr().err
    written = json.loads(out.read_text())
    # the run records the options it had, given or default, a folder by its name (not where it lay)
    assert written["options"] == {"quick": True, "checkpoint": test_checkpoint.name, "data": tiny_data.name}
    result = written["latency"]
    from vitatouch.checkpoint import read_revision

    assert result["checkpoint"]["checkpoint"] == read_revision(test_checkpoint)
    assert result["pairs"] == 4 and result["questions"] == 16
    timed = ("all_questions", "closed_cold", "closed_warm", "encode", "familiarity", "routing")
    for kind in timed:
        assert result[kind]["p50_ms"] > 0 and result[kind]["n"] > 0
    assert result["tactile_frame"]["n"] == 4 and result["tactile_frame"]["p50_ms"] > 0  # once a pair
    assert result["all_questions"]["n"] == 16
    assert isinstance(result["meets_paper"], bool)
