"""``vitatouch bench storage``: the store's queries and inserts timed, written with its options."""

from __future__ import annotations

import json

from cli import main


def test_bench_storage_times_every_query_and_the_inserts(tmp_path, capsys):
    out = tmp_path / "storage.json"
    assert main(["bench", "storage", "--quick", "--json", str(out)]) == 0, capsys.readouterr().err
    written = json.loads(out.read_text())
    assert written["options"] == {"quick": True, "rows": None}
    assert written["machine"]["date"] and written["machine"]["cpu_count"]
    r = written["storage"]
    assert r["rows"] == 5_000 and r["target_ms"] > 0
    assert r["queries_ms"] and all(ms >= 0 for ms in r["queries_ms"].values())
    assert r["insert"]["pairs"] == 30 and r["insert"]["pairs_per_s"] > 0
