"""``vitatouch bench real`` on a small generated folder in the folder import format (the real
billets are read by the benchmark by path, never by a test)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.commandline import assert_refused_in_one_line, run_cli


def _folder(root: Path) -> Path:
    """Three lots of parts, Rough ones speckled and Smooth ones flat, in the folder format."""
    rng = np.random.default_rng(0)
    (root / "rgb").mkdir(parents=True)
    (root / "tac").mkdir()
    rows = []
    for lot in ("A", "B", "C"):
        for label in ("Rough", "Smooth"):
            for i in range(4):
                base = np.full((48, 64, 3), 120, np.uint8)
                noise = rng.integers(0, 120 if label == "Rough" else 8, (48, 64, 3)).astype(np.uint8)
                name = f"{lot}-{label}-{i}.png"
                Image.fromarray(base + noise).save(root / "rgb" / name)
                Image.fromarray(base + noise[::-1]).save(root / "tac" / name)
                rows.append({"rgb": f"rgb/{name}", "tactile": f"tac/{name}", "tactile_background": "",
                             "part_id": f"{lot}{label}", "lot": lot, "roughness": label})  # fmt: skip
    with open(root / "manifest.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return root


@pytest.mark.slow
def test_bench_real_holds_each_group_out_and_reports_every_row(tmp_path, test_checkpoint):
    from benchmarks.real import ROWS, run

    data = _folder(tmp_path / "lots")
    out = run(
        data=data, label_set="roughness", ks=(2,), split_by="lot", checkpoint=test_checkpoint, quick=True
    )
    assert out["groups"] == ["A", "B", "C"] and out["classes"] == ["Rough", "Smooth"]
    assert [f["held_out"] for f in out["folds"]] == ["A", "B", "C"]
    for fold in out["folds"]:
        assert fold["train_n"] == 4 and fold["test_n"] == 8  # all K a class train (issue 48)
        assert fold["cv_folds"] == 2 and 0.0 <= fold["adapted_cv"] <= 1.0  # and say what CV said
        for row in ROWS:
            assert fold[row] is None or 0.0 <= fold[row] <= 1.0
        assert set(fold["fusion"]) >= {"llm"} and "tactile_raw" in fold["components"]
        assert fold["probe_touch_frame"] is not None  # every pair has touch: the probe is fitted
    # The speckle is plain in the frozen features: the probes separate the lots' parts.
    assert out["summary"]["k2"]["probe_rgb"] >= 0.75
    assert out["summary"]["k2"]["folds"] == 3
    assert "| 2 |" in out["markdown"]


def test_bench_real_refuses_a_folder_it_cannot_split_in_one_line(tmp_path):
    data = _folder(tmp_path / "lots")
    out = tmp_path / "real.json"
    for args, words in (
        (["--data", str(data), "--label-set", "roughness", "--split-by", "shift"], "no column 'shift'"),
        (["--data", str(tmp_path / "none"), "--label-set", "roughness"], "is not a folder"),
        (
            ["--data", str(data), "--label-set", "roughness", "--split-by", "lot", "--k", "two"],
            "whole numbers",
        ),
    ):
        assert_refused_in_one_line(run_cli("bench", "real", "--json", str(out), *args), words)
    assert not out.exists()  # nothing written for a refused run
