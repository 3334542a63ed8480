"""Reading how a part gives under the press: the force the rig measured, beside what touch shows.

Hardness is how a part gives under a growing force. A station's press moves the sensor in at a
steady speed and, where the rig has a load cell, records the contact force of every frame
(:attr:`vitatouch.tactile.clip.Clip.forces`). The gel and the part compress in series, so at the
same approach speed a soft part's force rises more slowly than a hard one's of the same contact:
the force's rate at the deepest frame is the pair's stiffness times the speed. How much contact
carries that force (a flat face, a curved one, an edge) is what the frames show, and the model's
tactile embedding holds it. The frames alone cannot tell a part's give from the gel's: the
imprint of a part a few times stiffer than the gel grows almost as fast as a rigid one's, within
the spread of approach speeds between cells (VitaSim's cork, neoprene and silicone sheet, 1.7 to
2.4 times the gel's stiffness, were read Hard on every touch by the shipped default).

:class:`PressReader` is a logistic model of a closed-set task (hardness) on the pair's tactile
shared-space embedding and :func:`press_features` of its clip, fitted on the training split
(:func:`fit_press_reader`); the checkpoint's fusion gives its log-probabilities a weight fitted
on validation (:func:`vitatouch.fitting.calibrate`, meta.json ``fusion.<task>.press``). A clip
without forces (a hand-held capture, a sensor without a load cell), a single frame, or a press
whose force never rises leaves the fusion as it was.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

#: Closed-set tasks the press reader answers: how a part gives is its hardness.
PRESS_TASKS = ("hardness",)
#: What :func:`press_features` returns, in order.
PRESS_FEATURES = (
    "log_force_n",
    "log_force_rate_n_per_s",
    "log_rate_first_over_last",
    "force_midway_share",
    "duration_s",
)
#: Suffix of a task's key in meta.json's ``calibration`` for its confidence map with the press
#: reader in (``hardness+press``); the task's own key stays the map of pairs without forces.
PRESS_KEY = "+press"
#: Frames at each end of the press a force's rate is fitted over (a least-squares slope).
RATE_FRAMES = 4
#: Smallest force (N) and rate (N/s) taken as a press: a rig reading noise reads no press.
MIN_FORCE_N = 0.05
MIN_RATE_N_S = 0.05


def _rate(forces: np.ndarray, fps: float) -> float:
    t = np.arange(len(forces), dtype=np.float64) / fps
    return float(np.polyfit(t, forces, 1)[0]) if len(forces) > 1 else 0.0


def press_features(clip) -> np.ndarray | None:
    """The press's mechanics from a clip's forces (:data:`PRESS_FEATURES`): the log of the
    deepest frame's force (N); the log of the force's rate there (N/s, the least-squares slope
    of the last :data:`RATE_FRAMES` frames), the stiffness of gel and part in series times the
    approach speed; the log of the rate over the first frames against the last (how the contact
    grows: a flat face presses at one stiffness, a curved one stiffens as its contact widens); the
    share of the final force reached midway through the clip; and the clip's duration (s).

    None when there is nothing to read: no clip, no forces or no frame rate recorded, fewer than
    two frames, or a force that never rises (non-finite values included)."""
    forces = getattr(clip, "forces", None)
    fps = getattr(clip, "fps", None)
    if clip is None or not forces or not fps or len(forces) < 2:
        return None
    f = np.asarray(forces, dtype=np.float64)
    if not np.isfinite(f).all() or not math.isfinite(float(fps)) or fps <= 0:
        return None
    fps = float(fps)
    n = len(f)
    last = _rate(f[-min(n, RATE_FRAMES) :], fps)
    first = _rate(f[: max(2, min(n - 1, RATE_FRAMES))], fps)
    if f[-1] < MIN_FORCE_N or last < MIN_RATE_N_S:
        return None
    return np.array(
        [
            math.log(f[-1]),
            math.log(last),
            math.log(max(first, 0.01 * last) / last),
            float(f[n // 2] / f[-1]),
            (n - 1) / fps,
        ],
        dtype=np.float64,
    )


@dataclass
class PressReader:
    """A logistic model of ``task``'s ``classes`` on [tactile embedding, press features],
    standardised by ``mean`` and ``scale``; ``coef`` (C, D) and ``intercept`` (C,) (a two-class
    fit is stored as its two rows, the second the first's negation). ``val`` records what it
    measured where it was fitted."""

    task: str
    classes: list[str]
    mean: list[float]
    scale: list[float]
    coef: list[list[float]]
    intercept: list[float]
    val: dict | None = None

    @property
    def dim(self) -> int:
        return len(self.mean)

    def log_probs(self, embedding: torch.Tensor, features: np.ndarray) -> torch.Tensor:
        """(C,) log-probabilities of the classes for one pair."""
        x = np.concatenate([embedding.detach().float().cpu().numpy().ravel(), np.asarray(features, float)])
        if x.shape[0] != self.dim:
            raise ValueError(f"press reader of {self.task} reads {self.dim} values, got {x.shape[0]}")
        z = (x - np.asarray(self.mean)) / np.asarray(self.scale)
        logits = np.asarray(self.coef) @ z + np.asarray(self.intercept)
        return torch.log_softmax(torch.tensor(logits, dtype=torch.float32), dim=0)

    def to_dict(self) -> dict:
        out = {
            "classes": list(self.classes),
            "features": ["tactile embedding", *PRESS_FEATURES],
            "mean": [round(float(v), 6) for v in self.mean],
            "scale": [round(float(v), 6) for v in self.scale],
            "coef": [[round(float(v), 6) for v in row] for row in self.coef],
            "intercept": [round(float(v), 6) for v in self.intercept],
        }
        if self.val is not None:
            out["val"] = self.val
        return out

    @classmethod
    def from_dict(cls, task: str, info: dict) -> PressReader | None:
        """The reader meta.json describes, or None where the entry is unusable (the fusion then
        answers without it, as for a clip without forces)."""
        try:
            reader = cls(
                task,
                [str(c) for c in info["classes"]],
                [float(v) for v in info["mean"]],
                [float(v) for v in info["scale"]],
                [[float(v) for v in row] for row in info["coef"]],
                [float(v) for v in info["intercept"]],
                info.get("val"),
            )
        except (KeyError, TypeError, ValueError):
            return None
        d, c = reader.dim, len(reader.classes)
        if (
            c < 2
            or len(reader.scale) != d
            or len(reader.coef) != c
            or any(len(r) != d for r in reader.coef)
            or len(reader.intercept) != c
        ):
            return None
        return reader


#: The reader's L2 strength (sklearn's C): the embedding has hundreds of dimensions and a
#: training split some thousands of pairs.
READER_C = 0.1


def fit_press_reader(
    task: str, classes: list[str], embeddings: np.ndarray, features: np.ndarray, answers: np.ndarray
) -> PressReader | None:
    """Fit the reader on training pairs: ``embeddings`` (N, d) their tactile shared-space
    embeddings, ``features`` (N, 5) :func:`press_features`, ``answers`` (N,) class indices.
    None where the pairs cannot fit one (fewer than 8, or a class missing)."""
    from vitatouch.fitting import fit_logistic

    answers = np.asarray(answers)
    if len(answers) < 8 or len(set(answers.tolist())) < len(classes):
        return None
    x = np.concatenate([np.asarray(embeddings, float), np.asarray(features, float)], axis=1)
    mean, scale, coef, intercept = fit_logistic(
        x, answers, len(classes), READER_C, dim_scaled=False, max_iter=5000, seed=None
    )
    return PressReader(task, list(classes), mean.tolist(), scale.tolist(), coef.tolist(), intercept.tolist())


# -- the imprint without a force: how much of the gel a press changes, and how that grows ------

#: Grey levels of change (from the background) above which a pixel is in contact: the imprint's
#: area at each of them is a feature (a hard part's imprint is sharp and deep, a soft part's
#: spreads faint: it gives where the gel would).
CONTACT_LEVELS = (3.0, 6.0, 12.0, 24.0)
#: What :func:`contact_features` returns, in order. Append only: an adapter fitted on an earlier,
#: shorter list reads the first of them (:data:`vitatouch.heads.PREFIX_FEATURES`), which keep
#: their meaning.
CONTACT_FEATURES = (
    "log_mean_change",
    "log_std_change",
    "log_p90_change",
    "log_p99_change",
    *(f"area_over_{int(v)}" for v in CONTACT_LEVELS),
    # How sharp the imprint is where the gel is in contact (issue 48): a rigid part's edges and
    # asperities print as steep walls of change, a soft part's as gentle slopes; the gradient and
    # the curvature of the change, as logs and as logs of their ratio to its level (the press's
    # depth, unknown without a force, cancels there).
    "log_edge",
    "log_edge_over_change",
    "log_curvature",
    "log_curvature_over_change",
    "log_edge_whole_frame",
    # Which way the change goes, by colour: a GelSight gel lit from its sides by red, green and
    # blue lights changes each colour by how its surface tilts towards that light, so the signed
    # mean and spread of each colour's change in contact tell a steep, pointed imprint from a
    # broad, flat one (grey levels / 10).
    *(f"{stat}_shift_{c}" for stat in ("mean", "spread") for c in "rgb"),
)
#: Side (px) the imprint's shape is measured at: a GelSight Mini's 320x240 frame at half size, so
#: an edge a few pixels wide keeps its slope.
_SHAPE_SIDE = 160
#: Grey levels of change that count as contact for the shape features (the second of the levels).
_SHAPE_LEVEL = CONTACT_LEVELS[1]
#: What :func:`imprint_growth_features` returns, in order.
GROWTH_FEATURES = (
    "log_frames_to_deepest",
    "change_at_quarter",
    "change_at_half",
    "change_at_three_quarters",
    "area_at_half_over_deepest",
    "log_peak_change",
)
#: Side (px) the change is measured at: cheap, and the imprint's scale is kept.
_SIDE = 96


def _signed_change(frame: np.ndarray, background: np.ndarray, side: int = _SIDE) -> np.ndarray:
    """The frame less the background (H, W, 3, grey levels) at ``side`` px on the long side."""
    import cv2

    h, w = frame.shape[:2]
    size = (side, max(1, round(side * h / w))) if w >= h else (max(1, round(side * w / h)), side)
    a = cv2.resize(frame, size, interpolation=cv2.INTER_AREA).astype(np.float32)
    b = cv2.resize(background, size, interpolation=cv2.INTER_AREA).astype(np.float32)
    return a - b


def _change(frame: np.ndarray, background: np.ndarray) -> np.ndarray:
    return np.abs(_signed_change(frame, background)).mean(axis=2)


def _shape_features(frame: np.ndarray, background: np.ndarray) -> list[float]:
    """The imprint's sharpness and its colours' shift (the shape part of
    :data:`CONTACT_FEATURES`), measured at :data:`_SHAPE_SIDE` px."""
    import cv2

    signed = _signed_change(frame, background, _SHAPE_SIDE)
    d = np.abs(signed).mean(axis=2)
    edge = np.hypot(cv2.Sobel(d, cv2.CV_32F, 1, 0), cv2.Sobel(d, cv2.CV_32F, 0, 1))
    curvature = np.abs(cv2.Laplacian(cv2.GaussianBlur(d, (3, 3), 0), cv2.CV_32F))
    contact = d > _SHAPE_LEVEL
    if contact.sum() < 5:  # a faint touch: its most changed twentieth stands for the contact
        contact = d >= np.percentile(d, 95)
    level = float(d[contact].mean()) + 1e-3
    e, k = float(edge[contact].mean()), float(curvature[contact].mean())
    shift = signed[contact]  # (n, 3)
    return [
        math.log1p(e),
        math.log((e + 1e-3) / level),
        math.log1p(k),
        math.log((k + 1e-3) / level),
        math.log1p(float(edge.mean())),
        *(shift.mean(axis=0) / 10).tolist(),
        *(shift.std(axis=0) / 10).tolist(),
    ]


def contact_features(frame: np.ndarray | None, background: np.ndarray | None) -> np.ndarray | None:
    """The imprint of a touch from its frame and the sensor's frame at rest
    (:data:`CONTACT_FEATURES`): the logs of the change's mean, spread, 90th and 99th percentiles
    (grey levels), the share of the frame changed by more than each of
    :data:`CONTACT_LEVELS`, and the shape of the imprint where it is in contact (its sharpness
    and its colours' shift, :func:`_shape_features`). How hard the part is shows in how deep and
    sharp its imprint is under a press (GelSight's classic hardness cue): a real hand-held press
    of a sponge changes a few grey levels over the whole window, of a ruler's edge tens in a
    line. Without a background one is estimated from the frame
    (:func:`vitatouch.tactile.difference.estimate_background`, as the model does), which takes
    part of a broad, soft imprint for the gel: give the sensor's frame at rest where there is
    one. None without a frame."""
    if frame is None:
        return None
    if background is None:
        from vitatouch.tactile.difference import estimate_background

        background = estimate_background(frame)
    d = _change(frame, background)
    p = np.percentile(d, (90, 99))
    return np.array(
        [
            math.log1p(float(d.mean())),
            math.log1p(float(d.std())),
            math.log1p(float(p[0])),
            math.log1p(float(p[1])),
            *(float((d > v).mean()) for v in CONTACT_LEVELS),
            *_shape_features(frame, background),
        ],
        dtype=np.float32,
    )


def imprint_growth_features(clip, background: np.ndarray | None = None) -> np.ndarray | None:
    """How the imprint grows over a press (:data:`GROWTH_FEATURES`), from its frames alone (no
    force: a hand-held press, a sensor without a load cell): the frames from first contact to
    the deepest (log), the change at a quarter, half and three quarters of that time as shares of
    the deepest's (a soft part's imprint fills in late, a hard one's early), the contact area
    midway over the deepest's, and the log of the deepest change. The approach speed is unknown,
    so time enters only as shares of the press. ``background``: the frame at rest, else the
    clip's first. None for a clip of fewer than three frames."""
    from vitatouch.tactile.clip import press_span

    if clip is None or len(clip) < 3:
        return None
    frames = clip.frames
    rest = background if background is not None else frames[0]
    start, deepest = press_span(frames)
    span = list(range(start, deepest + 1))
    changes = [_change(frames[i], rest) for i in span]
    level = np.array([float(c.mean()) for c in changes])
    peak = max(float(level[-1]), 1e-3)

    def at(share: float) -> float:
        return float(np.interp(share * (len(level) - 1), np.arange(len(level)), level)) / peak

    area = [(c > CONTACT_LEVELS[1]).mean() for c in changes]
    mid = float(area[len(area) // 2])
    return np.array(
        [
            math.log(len(span)),
            at(0.25),
            at(0.5),
            at(0.75),
            mid / max(float(area[-1]), 1e-3),
            math.log1p(peak),
        ],
        dtype=np.float32,
    )
