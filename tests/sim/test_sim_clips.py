"""VitaSim's press clips: the frames of each touch from first contact to its force."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from vitatouch.sim.objects import sample_object, sample_touch
from vitatouch.sim.render import render_press_clip, render_tactile_frame
from vitatouch.sim.writer import SimConfig, sensor_units, write_dataset
from vitatouch.tactile.clip import read_clip
from vitatouch.tactile.specs import get_sensor


def test_clips_leave_the_single_frame_data_unchanged(tmp_path: Path) -> None:
    cfg = SimConfig(objects=3, pairs_per_object=2, seed=5, workers=1, baselines=False)
    with_clips, without = tmp_path / "with", tmp_path / "without"
    write_dataset(with_clips, cfg, progress=False)
    write_dataset(without, replace(cfg, clips=False), progress=False)
    assert not (without / "tactile_clip").exists()
    for f in sorted((without / "tactile").iterdir()):
        assert f.read_bytes() == (with_clips / "tactile" / f.name).read_bytes()
    for f in sorted((without / "rgb").iterdir()):
        assert f.read_bytes() == (with_clips / "rgb" / f.name).read_bytes()
    rows = [json.loads(line) for line in (with_clips / "pairs.jsonl").read_text().splitlines()]
    for r in rows:
        clip = read_clip(with_clips / r["tactile_clip"])
        assert len(clip) == r["truth"]["clip_frames"] >= 1 and clip.fps == 25.0
        assert clip.forces == r["truth"]["clip_forces_n"] and clip.forces == sorted(clip.forces)
        assert abs(clip.forces[-1] - r["truth"]["force_n"]) < 0.05
        assert np.abs(clip.contact.astype(int) - np.asarray(_jpeg(with_clips / r["tactile"]), int)).max() <= 8


def _jpeg(path: Path) -> np.ndarray:
    from vitatouch.imageio import load_rgb

    return load_rgb(path)


def test_a_soft_part_gives_a_longer_press_that_deepens_less_a_frame() -> None:
    cfg = SimConfig()
    spec, units = get_sensor(cfg.sensor), sensor_units(cfg)
    rng = np.random.default_rng([0, 0])
    obj = sample_object(0, rng)
    touch = replace(sample_touch(obj, 0, rng, sensor_units=cfg.sensor_units), force_n=3.0)
    hard = replace(obj, stiffness=5000.0)
    soft = replace(obj, stiffness=0.8)
    unit = units[touch.sensor_unit]
    hard_frames, hard_forces, hard_press = render_press_clip(hard, touch, spec, unit, max_frames=64)
    soft_frames, soft_forces, soft_press = render_press_clip(soft, touch, spec, unit, max_frames=64)
    assert len(soft_frames) > len(hard_frames)
    # Each frame the sensor moves in by the same step; the hard part's imprint deepens by about
    # all of it, the soft one's by its share of the compression.
    assert hard_press.deformation_mm.max() > soft_press.deformation_mm.max()
    assert hard_forces == sorted(hard_forces) and soft_forces == sorted(soft_forces)
    # The last frame of the press is the touch's single frame.
    single, _ = render_tactile_frame(hard, touch, spec, unit)
    assert np.array_equal(hard_frames[-1], single)
    capped, _, _ = render_press_clip(soft, touch, spec, unit, max_frames=4)
    assert len(capped) == 4 and np.array_equal(capped[-1], soft_frames[-1])
