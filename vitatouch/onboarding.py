"""Onboarding a new tactile sensor from the captures a station already holds, unlabelled.

The shipped model learnt its closed-set answers on VitaSim's gel. A real sensor's imprints have
another depth, colour and contrast, and the model's class scores shift with them: on the real
GelSight Mini presses of PhysiCLeAR the shipped model read nearly every hard object soft, where
the order of its scores still held some of the truth (hard presses scored harder on the whole).
Onboarding measures that shift on the sensor's own captures, without a label: for each closed
task, each class's log-probability relative to the classes' mean, over the captures, and takes
its median as the sensor's offset. Adding the offsets back puts the median capture on the
model's decision boundary, so the model's ranking of the captures decides, not the offset the
sensor gave it. The checkpoint's zero-shot answers, and an adaptation's "before", use it
(:meth:`vitatouch.inference.Engine.class_scores`); an adapter's own fusion does not.

What it assumes (say it to whoever onboards): the captures hold each class of a task in some
number (a bench that touched only hard parts would be told half of them are soft), they come
from the one sensor the station now uses (the offsets are the station's, not a part's), and the
model's ranking carries more truth than chance (onboarding moves the boundary, it teaches no
distinction). Twenty captures or more; a new sensor or gel is onboarded again.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from vitatouch.errors import VitaTouchError
from vitatouch.files import atomic_write

#: Fewest captures with a touch that onboarding fits on.
MIN_CAPTURES = 20
#: The file in a station's data dir (one per base model: its ``id`` in the name).
ONBOARDING_DIR = "onboarding"


@dataclass
class Onboarding:
    """A sensor's offsets of the base model's closed-set log-probabilities, per task and class."""

    checkpoint: str
    offsets: dict[str, dict[str, float]]
    captures: int
    fitted_at: str = ""
    shares: dict[str, dict[str, float]] = field(default_factory=dict)  # answers before, per class

    def adjust(self, task: str, classes: Sequence[str], probs: torch.Tensor) -> torch.Tensor:
        """``probs`` (C,) of ``classes`` with the sensor's offsets added to their logs (unchanged
        for a task or a class set it was not fitted on)."""
        off = self.offsets.get(task)
        if not off or set(classes) != set(off):
            return probs
        shift = torch.tensor([off[c] for c in classes], dtype=probs.dtype)
        return torch.softmax(torch.log(probs.clamp_min(1e-12)) + shift, dim=-1)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def save(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        return atomic_write(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike) -> Onboarding:
        try:
            info = json.loads(Path(path).read_text())
            offsets = {
                str(t): {str(c): float(v) for c, v in per.items()} for t, per in info["offsets"].items()
            }
            captures = int(info.get("captures") or 0)
            shares = dict(info.get("shares") or {})
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise VitaTouchError(f"{path}: not a sensor onboarding file ({exc})") from None
        if not all(math.isfinite(v) for per in offsets.values() for v in per.values()):
            raise VitaTouchError(f"{path}: the onboarding offsets are not finite")
        return cls(str(info.get("checkpoint")), offsets, captures, str(info.get("fitted_at", "")), shares)


def onboarding_path(data_dir: str | os.PathLike, checkpoint_id: str) -> Path:
    """Where a station keeps the onboarding of its sensor for one base model."""
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in checkpoint_id)
    return Path(data_dir) / ONBOARDING_DIR / f"{safe}.json"


def fit_onboarding(engine, contexts: Sequence, *, min_captures: int = MIN_CAPTURES) -> Onboarding:
    """The offsets from encoded captures (``PairContext`` of pairs with a touch), for every
    closed task of ``engine``'s base model, scored as chat scores them without an adapter.

    Raises:
        VitaTouchError: an adapter is active on ``engine``, or fewer than ``min_captures``
            captures with a touch.
    """
    from vitatouch import prompts

    if engine.adapter_id is not None:
        raise VitaTouchError("onboarding measures the base model: deactivate the adapter first")
    touched = [c for c in contexts if "tactile" in c.modalities]
    if len(touched) < min_captures:
        raise VitaTouchError(
            f"onboarding needs at least {min_captures} captures with a touch from the sensor; "
            f"the station holds {len(touched)}: press more parts (labelled or not) first"
        )
    offsets, shares = {}, {}
    saved, engine.onboarding = engine.onboarding, None  # the model's own scores
    try:
        for task, classes in engine.tasks.items():
            if task not in prompts.TASKS:
                continue
            question = prompts.instructions(task, held_out=True)[0]
            logs = []
            for ctx in touched:
                probs, _ = engine.class_scores(ctx, task, question, classes)
                logs.append(torch.log(probs.clamp_min(1e-12)))
            stacked = torch.stack(logs)  # (N, C)
            centred = stacked - stacked.mean(dim=1, keepdim=True)
            median = centred.median(dim=0).values
            offsets[task] = {c: round(float(-median[j]), 5) for j, c in enumerate(classes)}
            top = stacked.argmax(dim=1)
            shares[task] = {c: round(float((top == j).float().mean()), 4) for j, c in enumerate(classes)}
    finally:
        engine.onboarding = saved
    return Onboarding(
        engine.revision,
        offsets,
        len(touched),
        dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        shares,
    )
