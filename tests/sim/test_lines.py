"""VitaSim's inspection lines: one product a line, with its two defects at their sizes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vitatouch.sim.lines import LINES, DefectSize, ProductLine, get_line
from vitatouch.sim.objects import sample_object
from vitatouch.sim.writer import SimConfig, write_dataset

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name", sorted(LINES))
def test_a_lines_parts_are_its_product_with_its_two_defects_at_its_sizes(name):
    line = get_line(name)
    rng = np.random.default_rng(0)
    parts = [sample_object(i, rng, defect_rate=0.8, line=line) for i in range(60)]
    assert {p.material.name for p in parts} <= set(line.materials)
    assert {p.shape for p in parts} <= set(line.shapes)
    kinds = {p.defect.kind for p in parts if p.defect}
    assert kinds == set(line.defect_types)  # both defects, nothing else
    for p in parts:
        if p.defect:
            size = line.defects[p.defect.kind]
            assert size.length_mm[0] <= p.defect.length_mm <= size.length_mm[1]
            assert size.depth_mm[0] <= p.defect.depth_mm <= size.depth_mm[1]
        assert line.size_mm[0] <= p.size_mm[0] <= line.size_mm[1]
        assert np.isinf(p.curvature_mm) or line.curvature_mm[0] <= p.curvature_mm <= line.curvature_mm[1]
    assert len(LINES) >= 4


def test_a_line_must_be_made_of_catalogue_materials_and_two_defects():
    size = DefectSize((1.0, 2.0), (0.1, 0.2), (0.05, 0.1))
    with pytest.raises(ValueError, match="not in the catalogue"):
        ProductLine(
            "x", "x", ("unobtainium",), ("plate",), (40, 60), 0.0, (30, 90), {"dent": size, "pit": size}
        )
    with pytest.raises(ValueError, match="needs two of"):
        ProductLine("x", "x", ("cast iron",), ("plate",), (40, 60), 0.0, (30, 90), {"dent": size})
    with pytest.raises(ValueError, match="known: machined_aluminium"):
        get_line("teapots")


def test_a_line_set_has_the_papers_three_tasks_and_names_its_line(tmp_path):
    out = tmp_path / "tiles"
    write_dataset(
        out,
        SimConfig(objects=10, pairs_per_object=1, seed=2, line="ceramic_tile", defect_rate=0.8,
                  workers=1, baselines=False),
        progress=False,
    )  # fmt: skip
    rows = [json.loads(line) for line in (out / "pairs.jsonl").read_text().splitlines()]
    assert {r["line"] for r in rows} == {"ceramic_tile"}
    assert {r["labels"]["material_name"] for r in rows} <= {"glazed tile", "terracotta"}
    assert {r["labels"]["defect_presence"] for r in rows} <= {"Normal", "Defective"}
    assert {r["labels"]["defect"] for r in rows} <= {"Normal", "Crack", "Pit"}
    sites = {r["labels"]["defect_site"] for r in rows}
    assert sites <= {"Normal", "Crack, centre", "Crack, edge", "Pit, centre", "Pit, edge"}


def test_an_unknown_line_is_refused_in_one_line_before_anything_is_written(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "cli", "sim", "--out", str(tmp_path / "x"), "--line", "teapots"],
        cwd=REPO, capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "vitatouch sim: error: --line: unknown product line 'teapots'; known: " + ", ".join(LINES)
    ]
    assert not (tmp_path / "x").exists()


def test_a_line_is_split_by_material_and_defect_class_alike(tmp_path):
    # Split by material alone, this line's (seed 7) test split held 5 of the 11 glazed Normal
    # parts and 3 of the 17 terracotta ones; each (material, class) now spreads in the fractions.
    out = tmp_path / "tiles"
    write_dataset(
        out,
        SimConfig(objects=120, pairs_per_object=1, seed=7, line="ceramic_tile", defect_rate=0.8,
                  workers=1, baselines=False, clips=False),
        progress=False,
    )  # fmt: skip
    rows = [json.loads(line) for line in (out / "pairs.jsonl").read_text().splitlines()]
    strata: dict[tuple[str, str], list[str]] = {}
    for r in rows:
        strata.setdefault((r["labels"]["material_name"], r["labels"]["defect_site"]), []).append(r["split"])
    assert len(strata) == 10  # two materials x Normal and two defects at two sites
    for key, splits in strata.items():
        for split, share in zip(("train", "val", "test"), (0.7, 0.15, 0.15), strict=True):
            assert abs(splits.count(split) - share * len(splits)) < 2, (key, splits)
