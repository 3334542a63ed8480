"""Training and evaluation data: VitaSim-layout folders read into pairs, images into tensors.

A dataset folder holds ``annotations.jsonl`` (one instruction-answer pair per line, with the
images of its pair and its split), as ``vitatouch sim`` writes it; any dataset in that layout
works. Rows of one pair are grouped so a pair's images are encoded once for all its questions.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from vitatouch.encoders import normalise
from vitatouch.errors import VitaTouchError
from vitatouch.imageio import load_rgb
from vitatouch.prompts import TASKS

PROPERTY_TASKS = ("hardness", "roughness", "material")  # stages 1-2; defects are stage 3


@dataclass
class Question:
    task: str
    label_set: str
    instruction: str
    answer: str


@dataclass
class Pair:
    """One RGB + tactile capture and the questions asked about it."""

    pair_id: str
    object_id: str
    split: str
    rgb: Path | None
    tactile: Path | None
    questions: dict[str, Question] = field(default_factory=dict)
    tactile_background: Path | None = None  # the sensor's frame with nothing pressed
    # Every label the dataset gives the pair, by label set (``pairs.jsonl``: VitaSim's
    # "defect", "defect_presence", "defect_site"...), for judging an adapter on its own set.
    labels: dict[str, str] = field(default_factory=dict)
    # The press clip the tactile frame is the deepest frame of (a video or a frame folder).
    tactile_clip: Path | None = None


def load_pairs(data_dir: str | Path, *, splits: tuple[str, ...] | None = None) -> list[Pair]:
    """Read a dataset folder's ``annotations.jsonl`` into pairs (file order kept)."""
    root = Path(data_dir)
    path = root / "annotations.jsonl"
    if not path.is_file():
        raise VitaTouchError(f"{root} has no annotations.jsonl (make one with: vitatouch sim --out {root})")
    pairs: dict[str, Pair] = {}
    for n, row in _json_lines(path, "an annotation row"):
        try:
            pid, split, task = row["pair_id"], row["split"], row["task"]
            question = Question(task, row.get("label_set", task), row["instruction"], row["answer"])
        except (KeyError, TypeError) as exc:
            raise VitaTouchError(f"{path}:{n}: not an annotation row ({exc})") from None
        if task not in TASKS:
            raise VitaTouchError(f"{path}:{n}: unknown task {task!r}; known: {', '.join(TASKS)}")
        if splits is not None and split not in splits:
            continue
        pair = pairs.get(pid)
        if pair is None:
            rgb, tac = row.get("rgb") or None, row.get("tactile") or None
            bg = row.get("tactile_background") or None
            clip = row.get("tactile_clip") or None
            pair = pairs[pid] = Pair(
                pid,
                row.get("object_id", pid),
                split,
                root / rgb if rgb else None,
                root / tac if tac else None,
                tactile_background=root / bg if bg and tac else None,
                tactile_clip=root / clip if clip and tac else None,
            )
        pair.questions[task] = question
    if not pairs:
        wanted = f" in split(s) {', '.join(splits)}" if splits else ""
        raise VitaTouchError(f"{path} holds no annotations{wanted}")
    _read_pair_labels(root / "pairs.jsonl", pairs)
    return list(pairs.values())


def _read_pair_labels(path: Path, pairs: dict[str, Pair]) -> None:
    """The ``labels`` of each pair from ``pairs.jsonl`` where the dataset has one (optional)."""
    if not path.is_file():
        return
    for n, row in _json_lines(path, "a pair row"):
        try:
            pair = pairs.get(row["pair_id"])
            labels = row.get("labels") or {}
            if pair is not None:
                pair.labels = {str(k): str(v) for k, v in labels.items() if isinstance(v, str)}
        except (KeyError, TypeError, AttributeError) as exc:
            raise VitaTouchError(f"{path}:{n}: not a pair row ({exc})") from None


def _json_lines(path: Path, what: str):
    """``(line number, row)`` for each non-blank line of a JSON-lines file; a line that is not
    JSON raises :class:`VitaTouchError` naming the file, the line and ``what`` it should be."""
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                yield n, json.loads(line)
            except json.JSONDecodeError as exc:
                raise VitaTouchError(f"{path}:{n}: not {what} ({exc})") from None


def task_labels(pairs: list[Pair]) -> dict[str, list[str]]:
    """Closed-set tasks and their classes, in first-seen order (material is free-form)."""
    seen: dict[str, dict[str, None]] = {}
    for pair in pairs:
        for task, q in pair.questions.items():
            if task != "material":
                seen.setdefault(task, {})[q.answer] = None
    return {task: list(classes) for task, classes in seen.items()}


@torch.no_grad()
def encode_frozen(
    encoder, images: torch.Tensor, present: torch.Tensor, batch_size: int = 32, progress=None
) -> torch.Tensor:
    """Encoder tokens of resized uint8 images (from :func:`load_uint8`), (N, L, d) float16
    (cached once: a frozen encoder gives the same tokens every epoch); absent images are zeros."""
    out = []
    for start in range(0, len(images), batch_size):
        pixels = normalise(images[start : start + batch_size])
        pixels[~present[start : start + batch_size]] = 0.0
        out.append(encoder(pixels).to(torch.float16))
        if progress is not None:
            progress(len(pixels))
    return torch.cat(out)


@functools.lru_cache(maxsize=16)
def read_background(path: Path) -> np.ndarray:
    """A sensor unit's flat-gel background (read-only uint8 RGB), read once for the many pairs
    that share it."""
    image = load_rgb(path, what="tactile background")
    image.flags.writeable = False
    return image


def load_uint8(
    pairs: list[Pair], modality: str, size: int, *, prepare=None, own_background: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """Resized uint8 images (N, size, size, 3) of one modality and the (N,) presence mask.

    ``prepare(frame, background)`` turns a tactile frame into the encoder's input
    (:meth:`vitatouch.model.VitaTouch.tactile_input`), with the pair's own background, or with
    none (estimated from the frame) when ``own_background`` is False or the pair has none.
    """
    import cv2

    ims, mask = [], []
    for p in pairs:
        path = getattr(p, modality)
        if path is None:
            ims.append(np.zeros((size, size, 3), np.uint8))
            mask.append(False)
            continue
        image = load_rgb(path, what=modality)
        if modality == "tactile" and prepare is not None:
            bg_path = p.tactile_background if own_background else None
            image = prepare(image, read_background(bg_path) if bg_path is not None else None)
        ims.append(cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA))
        mask.append(True)
    return torch.from_numpy(np.stack(ims)), torch.tensor(mask)


def load_clip_uint8(
    pairs: list[Pair], size: int, frames: int, *, prepare, select, own_background: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The tactile input of a model that reads press clips: (N, F, size, size, 3) uint8 frames,
    their positions (N, F) in the press (0: the deepest), the frame mask (N, F) and the (N,)
    presence mask.

    A pair's clip gives the frames ``select(clip, background)`` picks and prepares
    (:meth:`vitatouch.model.VitaTouch.tactile_clip_input`); a pair with a frame and no clip is a
    clip of that one frame. Shorter clips are padded at the front, so the last slot is always
    the deepest frame."""
    import cv2

    from vitatouch.tactile.clip import read_clip

    out = np.zeros((len(pairs), frames, size, size, 3), np.uint8)
    positions = torch.zeros(len(pairs), frames, dtype=torch.long)
    frame_mask = torch.zeros(len(pairs), frames, dtype=torch.bool)
    present = torch.zeros(len(pairs), dtype=torch.bool)
    for n, p in enumerate(pairs):
        if p.tactile is None:
            continue
        bg_path = p.tactile_background if own_background else None
        background = read_background(bg_path) if bg_path is not None else None
        if p.tactile_clip is not None:
            ims, pos = select(read_clip(p.tactile_clip), background)
        else:
            ims, pos = [prepare(load_rgb(p.tactile, what="tactile"), background)], [0]
        k = len(ims)
        for j, im in enumerate(ims):
            out[n, frames - k + j] = cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA)
        positions[n, frames - k :] = torch.tensor(pos)
        frame_mask[n, frames - k :] = True
        present[n] = True
    return torch.from_numpy(out), positions, frame_mask, present
