"""The README's status table is made from the result files, and fails here when it is not."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from benchmarks import status
from cli import main

REPO = Path(__file__).resolve().parent.parent


def test_the_readme_status_table_is_the_one_its_result_files_make():
    found = status.in_readme((REPO / "README.md").read_text(encoding="utf-8"))
    assert found is not None, "the README has lost its status markers"
    assert found == status.block(), "README's status is stale: run `vitatouch status --write`"


def _billets(root: Path, name: str, date: str, k5: float, k10: float) -> None:
    (root / "docs" / "results").mkdir(parents=True, exist_ok=True)
    figures = {
        "machine": {"date": date, "commit": "abc"},
        "real": {
            "data": "billets_gsmini_dev",
            "label_set": "roughness",
            "split_by": "billet",
            "summary": {"k5": {"adapted": k5}, "k10": {"adapted": k10}},
        },
    }
    (root / "docs" / "results" / name).write_text(json.dumps(figures))


def test_a_row_reads_the_newest_run_of_its_kind_and_judges_it_against_its_target(tmp_path):
    billets = next(p for p in status.PIECES if p.read is status._billets)
    _billets(tmp_path, "2026-01-02-billets.json", "2026-01-02T10:00:00+00:00", 0.97, 0.96)
    row = status.table(tmp_path, (billets,)).splitlines()[-1]
    assert "meets its target" in row and "0.970 at K=5, 0.960 at K=10" in row
    assert "(docs/results/2026-01-02-billets.json)" in row
    # A later run (by its own date, whatever its name) is the one shown, and it is judged.
    _billets(tmp_path, "2026-01-01-again.json", "2026-01-03T09:00:00+00:00", 0.97, 0.91)
    row = status.table(tmp_path, (billets,)).splitlines()[-1]
    assert "under its target" in row and "0.910 at K=10" in row and "2026-01-01-again.json" in row
    # Without any, the row says so; it does not keep a figure.
    shutil.rmtree(tmp_path / "docs")
    row = status.table(tmp_path, (billets,)).splitlines()[-1]
    assert "no result file under docs/results yet" in row and "K=10" not in row


def test_status_check_fails_on_a_readme_whose_table_was_edited_by_hand(tmp_path, capsys):
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\n{status.block()}\n\nmore\n", encoding="utf-8")
    assert main(["status", "--check", "--readme", str(readme)]) == 0
    readme.write_text(readme.read_text().replace("| works |", "| works well |", 1), encoding="utf-8")
    assert main(["status", "--check", "--readme", str(readme)]) == 1
    assert "vitatouch status --write" in capsys.readouterr().err
    assert main(["status", "--write", "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert status.in_readme(text) == status.block() and text.startswith("# x\n") and text.endswith("more\n")


def test_the_docs_figure_tables_are_the_ones_their_result_files_make():
    assert status.doc_pages(), "no page holds a generated figure table"
    stale = status.stale_pages()
    assert not stale, f"{stale}: a figure table is stale or edited by hand: run `vitatouch status --write`"


def test_a_docs_table_is_made_again_from_the_newest_run_of_its_kind(tmp_path):
    results = tmp_path / "docs" / "results"
    results.mkdir(parents=True)
    run = {
        "machine": {"date": "2026-01-02T10:00:00+00:00", "commit": "abcdef123", "cpu_count": 2},
        "reconstruct": {
            "speed": [
                {
                    "sensor": "gelsight_mini",
                    "frame": [320, 240],
                    "median_ms": 3.1,
                    "p90_ms": 4.0,
                    "fps_one_core": 322.6,
                    "frame_budget_ms": 40.0,
                },
            ]
        },
    }
    (results / "2026-01-02-reconstruct.json").write_text(json.dumps(run))
    page = tmp_path / "docs" / "bench.md"
    page.write_text("# x\n\n<!-- figures:reconstruct -->\n<!-- /figures:reconstruct -->\n\nafter\n")
    assert status.stale_pages(tmp_path) == [page]
    assert status.write_tables(tmp_path) == [page] and status.stale_pages(tmp_path) == []
    text = page.read_text()
    assert "| gelsight_mini | 320x240 | 3.1 ms | 4.0 ms | 323 | 40.0 ms |" in text
    assert "(results/2026-01-02-reconstruct.json) (commit abcdef1" in text and text.endswith("after\n")
    page.write_text(text.replace("3.1 ms", "2.0 ms"))  # typed over by hand
    assert status.stale_pages(tmp_path) == [page]


def _octopi(root: Path, name: str, date: str, touch: str, seed: int, adapted: float, **extra) -> None:
    (root / "docs" / "results").mkdir(parents=True, exist_ok=True)
    run = {
        "data": "octopi-train", "label_set": "hardness", "touch": touch, "split_by": "fold", "pairs": 194,
        "checkpoint": "ck.m1", "seed": seed, "settings": {"r": 16, "seed": seed},
        "summary": {"k10": {"adapted": adapted, "zero_shot_onboarded": 0.6}}, **extra,
    }  # fmt: skip
    figures = {"machine": {"date": date, "commit": "abc"}, "real": run}
    (root / "docs" / "results" / name).write_text(json.dumps(figures))


def test_the_real_hardness_row_is_the_mean_of_the_draws_of_one_measurement(tmp_path):
    """Each seed is a draw of the K examples; the row judges their mean, and a run of another
    model or with other settings is another measurement, not a draw of this one."""
    octopi = next(p for p in status.PIECES if p.read is status._octopi)
    _octopi(tmp_path, "f0.json", "2026-01-01T10:00:00+00:00", "frame", 0, 0.78)
    _octopi(tmp_path, "c0.json", "2026-01-01T10:00:00+00:00", "clip", 0, 0.78)
    row = status.table(tmp_path, (octopi,)).splitlines()[-1]
    assert "under its target" in row and "0.780 from the clip" in row and "draws" not in row
    _octopi(tmp_path, "c1.json", "2026-01-02T10:00:00+00:00", "clip", 1, 0.84)
    _octopi(tmp_path, "c2.json", "2026-01-03T10:00:00+00:00", "clip", 2, 0.81)
    _octopi(tmp_path, "f1.json", "2026-01-02T10:00:00+00:00", "frame", 1, 0.80)
    _octopi(tmp_path, "old.json", "2025-12-01T10:00:00+00:00", "clip", 3, 0.10, checkpoint="another")
    row = status.table(tmp_path, (octopi,)).splitlines()[-1]
    assert "meets its target" in row and "the mean of 2 and 3 draws" in row
    assert "0.790 from a frame, 0.810 from the clip" in row  # (0.78 + 0.84 + 0.81) / 3
    assert "[the draws' files](docs/benchmarks.md#k-means-k)" in row and "old.json" not in row
    assert "clip seed 2" in status._octopi(tmp_path).labels
    # the same seed measured again: the newer run is the draw
    _octopi(tmp_path, "c2b.json", "2026-01-04T10:00:00+00:00", "clip", 2, 0.72)
    assert [p.name for p, _ in status.real_draws(tmp_path, "octopi-train", "hardness", "clip")] == [
        "c0.json",
        "c1.json",
        "c2b.json",
    ]
