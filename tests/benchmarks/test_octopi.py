"""``python -m benchmarks.octopi`` on a small stand-in for the clear-nus/octopi repository (the
real one is read by path for measurements only, never by a test): only training objects are
read, a held-out object's video is never opened, ranks become the station's classes."""

from __future__ import annotations

import csv
import subprocess

import cv2
import numpy as np

CONSTANTS = """
TRAIN_OBJECTS = ['physiclear_sponge_soft', 'physiclear_wood_ruler', 'physiclear_hairbrush_bristles_side',
                 'physiclear_tennis_ball']
VAL_OBJECTS = ['physiclear_lemon']
TEST_OBJECTS = ['physiclear_hairbrush_bristles']
HARDNESS_RANK = {'physiclear_sponge_soft': 0, 'physiclear_wood_ruler': 2, 'physiclear_tennis_ball': 1,
                 'physiclear_hairbrush_bristles_side': 2, 'physiclear_hairbrush_bristles': 2,
                 'physiclear_lemon': 1}
ROUGHNESS_RANK = {'physiclear_sponge_soft': 2, 'physiclear_wood_ruler': 0}
"""


def _press_release(path, seed: int) -> None:
    """A gel at rest, pressed deeper for six frames and let go: as a hand-held video."""
    rng = np.random.default_rng(seed)
    rest = np.full((60, 80, 3), 110, np.uint8)
    frames = []
    for depth in (0, 0, 0, 10, 20, 30, 40, 50, 60, 40, 20, 0, 0):
        f = rest.astype(int) + rng.integers(0, 3, rest.shape)
        f[20:40, 30:50] += depth
        frames.append(np.clip(f, 0, 255).astype(np.uint8))
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (80, 60))
    for f in frames:
        w.write(f)
    w.release()


def test_the_dev_set_reads_training_objects_only_and_each_press_to_its_deepest_frame(tmp_path):
    from benchmarks.octopi import build

    repo = tmp_path / "octopi"
    (repo / "utils").mkdir(parents=True)
    (repo / "dataset").mkdir()
    (repo / "utils" / "constants.py").write_text(CONSTANTS)
    for n, name in enumerate(("sponge_soft_0", "sponge_soft_1", "wood_ruler_0", "hairbrush_bristles_side_0",
                              "tennis_ball_0", "lemon_0")):  # fmt: skip
        _press_release(repo / "dataset" / f"{name}.mov", n)
    # The held-out test object's file is not a video at all: opening it would fail the build.
    (repo / "dataset" / "hairbrush_bristles_0.mov").write_bytes(b"not a video: a held-out object")
    git = ["git", "-C", str(repo), "-c", "user.email=t@t", "-c", "user.name=t"]
    subprocess.run([*git, "init", "-q"], check=True)
    subprocess.run([*git, "add", "-A"], check=True)
    subprocess.run([*git, "commit", "-q", "-m", "stand-in"], check=True)

    out = tmp_path / "set"
    summary = build(repo, out, folds=2)
    assert summary["by_class"] == {"Soft": 2, "Hard": 2}  # tennis ball (rank 1) and lemon (val) out
    rows = list(csv.DictReader(open(out / "manifest.csv", encoding="utf-8")))
    assert {r["part_id"] for r in rows} == {"sponge_soft", "wood_ruler", "hairbrush_bristles_side"}
    assert {r["part_id"]: r["hardness"] for r in rows}["wood_ruler"] == "Hard"
    assert {r["part_id"]: r["roughness"] for r in rows} == {"sponge_soft": "Rough", "wood_ruler": "Smooth",
                                                            "hairbrush_bristles_side": ""}  # fmt: skip
    # Each press is cut at its deepest frame: its frame is the deepest, its background at rest.
    presses = list(csv.DictReader(open(out / "presses.csv", encoding="utf-8")))
    cut = [int(p["deepest"]) in (7, 8) and int(p["frames"]) == int(p["deepest"]) + 1 for p in presses]
    assert all(cut), presses
    frame = cv2.imread(str(out / rows[0]["tactile"])).astype(int)
    rest = cv2.imread(str(out / rows[0]["tactile_background"])).astype(int)
    assert np.abs(frame - rest)[20:40, 30:50].mean() > 40
