"""``vitatouch bench familiarity`` on the test preset: every real set the data dir has, and the
after-adapting rows, on the tests' own copies (a stand-in billets folder made of VitaSim pairs)."""

from __future__ import annotations

import csv
import json
import shutil

from benchmarks import familiarity
from tests.realdata import REAL


def test_familiarity_bench_reports_each_real_set_and_the_adapted_rows(
    test_checkpoint, tiny_data, tmp_path, monkeypatch
):
    real = tmp_path / "real"
    shutil.copytree(REAL / "taxim_ball_presses", real / "taxim_ball_presses")
    shutil.copytree(REAL / "digit_background", real / "digit_background")
    # A billets folder in the manifest format, three "billets" of VitaSim pairs, two classes.
    billets = real / "billets_gsmini_dev"
    billets.mkdir()
    rows = [json.loads(line) for line in (tiny_data / "pairs.jsonl").read_text().splitlines() if line.strip()]
    with open(billets / "manifest.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["rgb", "tactile", "tactile_background", "part_id", "billet", "roughness"])
        for i, r in enumerate(rows[:16]):
            w.writerow([f"../../{tiny_data.name}/{r['rgb']}", f"../../{tiny_data.name}/{r['tactile']}", "",
                        f"p{i}", str(1 + i % 3), "Rough" if i % 2 else "Smooth"])  # fmt: skip
    shutil.copytree(tiny_data, tmp_path / tiny_data.name)
    monkeypatch.setenv("VITATOUCH_REAL_DATA", str(real))
    r = familiarity.run(quick=True, checkpoint=str(test_checkpoint), ks=(2,), data=tiny_data)
    assert set(r["sets"]) == {"taxim_gelsight", "digit", "billets_gsmini"}
    for s in r["sets"].values():
        assert 0 <= s["auroc"] <= 1 and 0 <= s["flagged"] <= 1 and s["n"] > 0
    assert r["sets"]["billets_gsmini"]["vision"]["auroc"] is not None
    done = [a for a in r["after_adapting_on_billets"] if "skipped" not in a]
    assert done and all(0 <= a["held_out_familiar"] <= 1 for a in done)
    assert r["judge_ms_p50"] > 0 and "| real set |" in r["markdown"]
    srt = r["sorting_new_objects"]  # the test preset ships no defect adapter: said, not counted
    assert srt.get("skipped") or srt["defective"] > 0, srt
    assert "Sorting the new objects" in r["markdown"]


def test_the_sorting_tally_counts_the_defective_parts_passed_and_whether_a_flag_warned():
    """Issue 54, 7b: a dented polypropylene part read "NORMAL 4%, pass" and was not flagged."""
    outcomes = [
        {"defective": True, "sort": familiarity.PASS, "familiar": True, "material": "polypropylene"},
        {"defective": True, "sort": "reject bin", "familiar": True, "material": "polypropylene"},
        {"defective": True, "sort": "hold for manual inspection", "familiar": False, "material": "oak"},
        {"defective": False, "sort": "reject bin", "familiar": True, "material": "oak"},
        {"defective": False, "sort": familiarity.PASS, "familiar": True, "material": "oak"},
    ]
    t = familiarity.tally_sorting(outcomes)
    assert (t["defective"], t["defective_passed"], t["defective_passed_unflagged"]) == (3, 1, 1)
    assert t["defective_passed_share"] == round(1 / 3, 4) and t["normal_rejected"] == 1
    assert (t["held"], t["held_unfamiliar"]) == (1, 1)
    assert t["misses_by_material"] == {"polypropylene": {"passed": 1, "of": 2}}
    assert familiarity.tally_sorting([])["defective_passed_share"] is None
