"""A real hardness development set from the PhysiCLeAR presses of clear-nus/octopi, for
``vitatouch bench real`` (issue 48).

The public repository carries no licence: it is read by path, for benchmarks and measurements
only, and nothing of it enters the project (this module writes the set to ``--out``, outside
the tree). Only the objects of its ``utils/constants.py`` ``TRAIN_OBJECTS`` are read; its
``VAL_OBJECTS`` and ``TEST_OBJECTS`` are a held-out test this project never reads, so their
videos are not even opened (a name is matched exactly, ``<object>_<n>.mov``: ``hairbrush_bristles``
is a test object, ``hairbrush_bristles_side`` a training one).

Labels: ``HARDNESS_RANK`` 0 is ``Soft`` and 2 ``Hard`` (1, "moderately hard", is left out),
``ROUGHNESS_RANK`` 0 ``Smooth`` and 2 ``Rough`` likewise. Each video is a hand-held GelSight Mini
press and release (no force recorded): it is written as the press clip, with its deepest frame
as the one-frame touch and its first frame (before contact) as the background. ``fold`` puts
the objects in ``--folds`` groups, each with soft and hard objects, for ``--split-by fold``: a
held-out fold is objects the adaptation never saw.

    python -m benchmarks.octopi --repo MIRROR --out DIR
    vitatouch bench real --data DIR --label-set hardness --split-by fold
"""

from __future__ import annotations

import argparse
import ast
import csv
import random
import subprocess
import sys
from pathlib import Path

HARDNESS = {0: "Soft", 2: "Hard"}
ROUGHNESS = {0: "Smooth", 2: "Rough"}


def _constants(repo: Path) -> dict:
    """The literal lists and dicts of the mirror's ``utils/constants.py``, read without
    running it."""
    source = _git(repo, "show", "HEAD:utils/constants.py").decode()
    out = {}
    for node in ast.parse(source).body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            try:
                out[node.targets[0].id] = ast.literal_eval(node.value)
            except ValueError:
                continue
    return out


def _git(repo: Path, *args: str) -> bytes:
    return subprocess.run(["git", "--git-dir", str(repo), *args], check=True, capture_output=True).stdout


def build(repo: str | Path, out: str | Path, *, folds: int = 6, seed: int = 0) -> dict:
    """Write the set (``manifest.csv``, ``presses.csv``, ``clips/``, ``frames/``,
    ``backgrounds/``) to ``out``."""
    import cv2
    import numpy as np

    from vitatouch.tactile.clip import press_span, read_clip

    repo, out = Path(repo), Path(out)
    if (repo / ".git").is_dir():
        repo = repo / ".git"
    c = _constants(repo)
    train = set(c["TRAIN_OBJECTS"])
    held_out = set(c.get("VAL_OBJECTS", ())) | set(c.get("TEST_OBJECTS", ()))
    hardness, roughness = c["HARDNESS_RANK"], c.get("ROUGHNESS_RANK", {})
    names = _git(repo, "ls-tree", "--name-only", "HEAD", "dataset/").decode().split()
    chosen = []
    for name in names:
        stem = Path(name).stem
        if not name.endswith(".mov") or "_" not in stem:
            continue
        obj, n = stem.rsplit("_", 1)
        obj = f"physiclear_{obj}"
        if not n.isdigit() or obj not in train or obj in held_out:
            continue  # a held-out object's video is never opened
        if hardness.get(obj) in HARDNESS:
            chosen.append((name, obj))
    for sub in ("clips", "frames", "backgrounds"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    # Folds of whole objects, each class spread over them.
    objects = sorted({o for _, o in chosen})
    rng = random.Random(seed)
    fold_of = {}
    for cls in HARDNESS:
        group = [o for o in objects if hardness[o] == cls]
        rng.shuffle(group)
        for i, o in enumerate(group):
            fold_of[o] = f"f{i % folds}"
    rows = []
    for name, obj in chosen:
        stem = Path(name).stem
        clip_path = out / "clips" / f"{stem}.mov"
        clip_path.write_bytes(_git(repo, "show", f"HEAD:{name}"))
        clip = read_clip(clip_path)  # the press: approach to the deepest frame
        start, deepest = press_span(clip.frames)
        cv2.imwrite(str(out / "frames" / f"{stem}.png"), cv2.cvtColor(clip.contact, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out / "backgrounds" / f"{stem}.png"), cv2.cvtColor(clip.frames[0], cv2.COLOR_RGB2BGR))
        rows.append(
            {
                "rgb": "",
                "tactile": f"frames/{stem}.png",
                "tactile_background": f"backgrounds/{stem}.png",
                "tactile_clip": f"clips/{stem}.mov",
                "part_id": obj.removeprefix("physiclear_"),
                "fold": fold_of[obj],
                "hardness": HARDNESS[hardness[obj]],
                "roughness": ROUGHNESS.get(roughness.get(obj), ""),
                "video": name,
                "frames": len(clip),
                "fps": clip.fps,
                "press_start": start,
                "deepest": deepest,
                "contact_change": round(
                    float(np.abs(clip.contact.astype(np.float32) - clip.frames[0]).mean()), 3
                ),
            }
        )
    # The import's columns in manifest.csv (each other column would be a label set); what was
    # read of each press beside it in presses.csv.
    columns = [
        "rgb",
        "tactile",
        "tactile_background",
        "tactile_clip",
        "part_id",
        "fold",
        "hardness",
        "roughness",
    ]
    with open(out / "manifest.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    with open(out / "presses.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=["tactile_clip", *[k for k in rows[0] if k not in columns]])
        w.writeheader()
        w.writerows({k: r[k] for k in w.fieldnames} for r in rows)
    counts = {cls: sum(r["hardness"] == cls for r in rows) for cls in HARDNESS.values()}
    parts = {cls: len({r["part_id"] for r in rows if r["hardness"] == cls}) for cls in HARDNESS.values()}
    return {"presses": len(rows), "by_class": counts, "objects_by_class": parts, "folds": folds}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repo", required=True, help="the clear-nus/octopi mirror (a git directory or a clone)")
    p.add_argument("--out", required=True, help="where to write the set (outside the project)")
    p.add_argument("--folds", type=int, default=6)
    args = p.parse_args(argv)
    print(build(args.repo, args.out, folds=args.folds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
