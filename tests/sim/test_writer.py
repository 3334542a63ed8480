"""VitaSim end to end: rendering of touches and the dataset writer."""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vitatouch import prompts
from vitatouch.errors import VitaTouchError
from vitatouch.imageio import load_rgb
from vitatouch.sim.materials import MATERIALS
from vitatouch.sim.objects import sample_object, sample_touch
from vitatouch.sim.render import render_tactile_frame, render_view, tactile_surface
from vitatouch.sim.writer import SimConfig, assign_splits, write_dataset
from vitatouch.tactile import optics
from vitatouch.tactile.specs import GELSIGHT_MINI


def _object(name: str, seed: int = 0, **changes):
    obj = sample_object(0, np.random.default_rng(seed), defect_rate=0.0, materials=(MATERIALS[name],))
    return dataclasses.replace(obj, **changes)


def _touch(obj, seed: int = 0, **changes):
    touch = sample_touch(obj, 0, np.random.default_rng(seed), sensor_units=1)
    return dataclasses.replace(touch, **changes)


def test_edge_touch_has_no_surface_beyond_the_edge() -> None:
    obj = _object("glossy ABS", curvature_mm=float("inf"))
    centre = tactile_surface(obj, _touch(obj, site="centre"), GELSIGHT_MINI)
    edge = tactile_surface(obj, _touch(obj, site="edge", edge_distance_mm=3.0), GELSIGHT_MINI)
    assert np.isfinite(centre).all()
    assert 0.2 < np.isnan(edge).mean() < 0.8


def test_soft_material_leaves_a_shallower_broader_imprint() -> None:
    obj = _object("glossy ABS", curvature_mm=20.0)
    touch = _touch(obj, site="centre", force_n=5.0)
    unit = optics.Optics()
    _, hard = render_tactile_frame(obj, touch, GELSIGHT_MINI, unit)
    _, soft = render_tactile_frame(dataclasses.replace(obj, stiffness=0.3), touch, GELSIGHT_MINI, unit)
    assert soft.deformation_mm.max() < 0.8 * hard.deformation_mm.max()
    assert soft.contact_mask.sum() > 1.2 * hard.contact_mask.sum()


def test_a_dent_shows_in_the_tactile_frame() -> None:
    from vitatouch.sim.defects import sample_defect

    obj = _object("glossy ABS", curvature_mm=float("inf"))
    dent = dataclasses.replace(
        sample_defect("dent", "centre", np.random.default_rng(0)), depth_mm=0.2, length_mm=4.0
    )
    touch = _touch(obj, site="centre", offset_mm=(0.0, 0.0), force_n=8.0)
    unit = optics.Optics()
    clean, pr_clean = render_tactile_frame(obj, touch, GELSIGHT_MINI, unit)
    dented, pr_dent = render_tactile_frame(dataclasses.replace(obj, defect=dent), touch, GELSIGHT_MINI, unit)
    h, w = GELSIGHT_MINI.shape
    centre = (slice(h // 2 - 10, h // 2 + 10), slice(w // 2 - 10, w // 2 + 10))
    # The gel is not pressed into the dent: less deformation at the centre than around it.
    assert pr_dent.deformation_mm[centre].mean() < pr_clean.deformation_mm[centre].mean()
    # A flat press looks like the background; the dent's rim is where the colours change.
    around = (slice(h // 2 - 45, h // 2 + 45), slice(w // 2 - 45, w // 2 + 45))
    assert np.abs(dented.astype(int) - clean.astype(int))[around].mean() > 2


def test_a_defect_footprint_counts_what_the_gel_shows_of_it() -> None:
    from vitatouch.sim.defects import sample_defect
    from vitatouch.sim.render import defect_footprint

    dent = dataclasses.replace(
        sample_defect("dent", "centre", np.random.default_rng(0)), depth_mm=0.2, length_mm=4.0
    )
    unit = optics.Optics()

    def footprint(obj) -> int:
        touch = _touch(obj, site="centre", offset_mm=(0.0, 0.0), force_n=8.0)
        frame, _ = render_tactile_frame(obj, touch, GELSIGHT_MINI, unit)
        return defect_footprint(obj, touch, GELSIGHT_MINI, unit, frame)

    hard = _object("glossy ABS", curvature_mm=float("inf"))
    assert footprint(hard) == 0  # no defect, nothing to show
    assert footprint(dataclasses.replace(hard, defect=dataclasses.replace(dent, depth_mm=0.0))) == 0
    deep = footprint(dataclasses.replace(hard, defect=dent))
    # A 4 mm dent is a disc of about 3100 px at 0.063 mm/px; its rim and slopes are what shows.
    assert 100 < deep < GELSIGHT_MINI.shape[0] * GELSIGHT_MINI.shape[1] // 4
    shallow = footprint(dataclasses.replace(hard, defect=dataclasses.replace(dent, depth_mm=0.002)))
    assert shallow < deep // 10
    # The same dent in a foam: the foam gives under the gel and fills it, so touch cannot tell.
    foam = _object("memory foam", curvature_mm=float("inf"))
    assert footprint(dataclasses.replace(foam, defect=dent)) < deep // 10


def test_camera_view_is_an_rgb_frame_that_varies_with_lighting() -> None:
    obj = _object("polished copper")
    a = render_view(obj, _touch(obj, light_azimuth=0.3, glare=0.2))
    b = render_view(obj, _touch(obj, light_azimuth=2.5, glare=1.2))
    assert a.shape == (240, 320, 3) and a.dtype == np.uint8
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 3


def test_splits_are_by_object_and_cover_each_material() -> None:
    materials = [f"m{i % 5}" for i in range(40)]
    splits = assign_splits(materials, (0.7, 0.15, 0.15), seed=0)
    assert splits.count("train") == 28 and splits.count("val") + splits.count("test") == 12
    for m in set(materials):
        assert "train" in {s for s, mm in zip(splits, materials, strict=True) if mm == m}


def _tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("vitasim") / "ds"
    write_dataset(
        out,
        SimConfig(objects=10, pairs_per_object=2, seed=7, workers=1, heightmaps=True, baselines=False),
        progress=False,
    )
    return out


def test_dataset_layout(dataset: Path) -> None:
    for name in (
        "pairs.jsonl",
        "annotations.jsonl",
        "manifest.csv",
        "datasheet.json",
        "datasheet.md",
        "contact_sheet.png",
        "sensor.json",
    ):
        assert (dataset / name).is_file(), name
    assert not (dataset / ".vitasim").exists()
    pairs = [json.loads(line) for line in (dataset / "pairs.jsonl").read_text().splitlines()]
    assert len(pairs) == 20
    for p in pairs:
        rgb = load_rgb(dataset / p["rgb"])
        tac = load_rgb(dataset / p["tactile"])
        bg = load_rgb(dataset / p["tactile_background"])
        assert rgb.shape == (240, 320, 3) and tac.shape == bg.shape == (240, 320, 3)
        hm = np.load(dataset / "heightmaps" / f"{p['pair_id']}.npy")
        assert hm.shape == (240, 320) and hm.min() >= 0
        assert p["truth"]["max_depth_mm"] == pytest.approx(float(hm.max()), abs=1e-4)
        footprint = p["truth"]["defect_footprint_px"]
        assert footprint >= 0 and (footprint == 0 or p["labels"]["defect"] != "Normal")
    sheet = json.loads((dataset / "datasheet.json").read_text())
    defective = [p for p in pairs if p["labels"]["defect"] != "Normal"]
    vis = sheet["defect_visibility"]
    assert sum(v["touches"] for v in vis.values()) == len(defective)
    felt = sum(p["truth"]["defect_footprint_px"] > 0 for p in defective)
    assert sum(v["felt"] for v in vis.values()) == felt
    assert "Defects the tactile frame shows" in (dataset / "datasheet.md").read_text()
    # No object in two splits.
    split_of: dict[str, set[str]] = {}
    for p in pairs:
        split_of.setdefault(p["object_id"], set()).add(p["split"])
    assert all(len(s) == 1 for s in split_of.values())


def test_annotations_use_held_out_paraphrases_outside_train(dataset: Path) -> None:
    rows = [json.loads(line) for line in (dataset / "annotations.jsonl").read_text().splitlines()]
    assert len(rows) == 20 * len(prompts.TASKS)
    for r in rows:
        train_set = prompts.instructions(r["task"], held_out=False)
        held = prompts.instructions(r["task"], held_out=True)
        assert r["instruction"] in (train_set if r["split"] == "train" else held)
        if r["task"] == "material":
            assert len(r["answer"].split(", ")) == 5
        if r["task"] == "hardness":
            assert r["answer"] in {"Hard", "Soft"}
    assert not set(prompts.TRAIN_INSTRUCTIONS["hardness"]) & set(prompts.HELD_OUT_INSTRUCTIONS["hardness"])


def test_manifest_is_the_folder_import_format(dataset: Path) -> None:
    with open(dataset / "manifest.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 20
    assert list(rows[0])[:5] == ["rgb", "tactile", "tactile_background", "tactile_clip", "part_id"]
    for label_set in ("hardness", "roughness", "material", "defect"):
        assert label_set in rows[0]
    for r in rows:
        for col in ("rgb", "tactile", "tactile_background"):
            assert (dataset / r[col]).is_file()
        assert (dataset / r["tactile_clip"] / "clip.json").is_file()


def test_same_seed_same_files_whatever_the_workers(dataset: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    write_dataset(
        again,
        SimConfig(objects=10, pairs_per_object=2, seed=7, workers=2, heightmaps=True, baselines=False),
        progress=False,
    )
    assert _tree_digest(again) == _tree_digest(dataset)


def test_refuses_a_folder_that_is_not_a_dataset(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("keep me")
    with pytest.raises(VitaTouchError, match="not empty"):
        write_dataset(tmp_path, SimConfig(objects=1, pairs_per_object=1, baselines=False), progress=False)
    assert (tmp_path / "notes.txt").read_text() == "keep me"


def test_cli_sim(tmp_path: Path) -> None:
    out = tmp_path / "cli"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "cli",
            "sim",
            "--out",
            str(out),
            "--objects",
            "3",
            "--pairs-per-object",
            "1",
            "--workers",
            "1",
            "--no-baselines",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["pairs"] == 3 and summary["annotations"] == 12
    bad = subprocess.run(
        [sys.executable, "-m", "cli", "sim", "--out", str(out), "--objects", "0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "objects" in bad.stderr


def test_a_foreign_folder_with_a_datasheet_is_left_alone(tmp_path: Path) -> None:
    (tmp_path / "rgb").mkdir()
    (tmp_path / "rgb" / "precious.jpg").write_bytes(b"keep")
    (tmp_path / "datasheet.json").write_text('{"author": "someone else"}')
    with pytest.raises(VitaTouchError, match="not a VitaSim dataset"):
        write_dataset(tmp_path, SimConfig(objects=1, pairs_per_object=1, baselines=False), progress=False)
    assert (tmp_path / "rgb" / "precious.jpg").read_bytes() == b"keep"


def test_regenerating_replaces_a_dataset_whole(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    cfg = SimConfig(objects=2, pairs_per_object=1, workers=1, baselines=False)
    write_dataset(out, cfg, progress=False)
    write_dataset(out, dataclasses.replace(cfg, seed=5, pairs_per_object=2), progress=False)
    pairs = (out / "pairs.jsonl").read_text().splitlines()
    assert len(pairs) == 4 and len(list((out / "rgb").iterdir())) == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no partial or old folders


@pytest.mark.parametrize("field", [{"seed": -1}, {"workers": -2}, {"defect_rate": 1.5}])
def test_config_is_checked(field: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(field))):
        SimConfig(**field)
