"""Surface defects with a type and a location, carved into a surface in millimetres.

Types: scratch (a long shallow V-groove), dent (a smooth wide depression), crack (a narrow deep
jagged fissure with branches), burr (a raised sharp lip or flake), pit (a cluster of small deep
holes). Location: ``centre`` of the part face or its ``edge``. The 2-, 3- and 5-category settings
of the paper are label sets over these (presence; Normal/Scratch/Dent; Normal + Scratch/Dent at
centre/edge), and the other types make further classes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFECT_TYPES = ("scratch", "dent", "crack", "burr", "pit")
LOCATIONS = ("centre", "edge")


@dataclass(frozen=True)
class Defect:
    """One defect in the object's frame (mm): where it sits and how big it is.

    Attributes:
        kind: one of :data:`DEFECT_TYPES`.
        location: one of :data:`LOCATIONS`.
        length_mm: extent along its direction (scratch, crack, burr), or diameter (dent, pit area).
        width_mm: groove / ridge width, or pit radius.
        depth_mm: how deep (negative relief) or, for a burr, how high.
        angle: direction in the object's frame, radians.
        seed: for its random shape (crack path, pit positions).
    """

    kind: str
    location: str
    length_mm: float
    width_mm: float
    depth_mm: float
    angle: float
    seed: int

    @property
    def label(self) -> str:
        """Type label as operators write it: "Scratch"."""
        return self.kind.capitalize()

    @property
    def site_label(self) -> str:
        """Type and location: "Scratch, edge"."""
        return f"{self.label}, {self.location}"


def sample_defect(kind: str, location: str, rng: np.random.Generator, sizes=None) -> Defect:
    """A defect of the given type and location with plausible random dimensions, or within
    ``sizes`` (a product line's :class:`~vitatouch.sim.lines.DefectSize` for the type)."""
    if kind not in DEFECT_TYPES:
        raise ValueError(f"unknown defect type {kind!r}; known: {', '.join(DEFECT_TYPES)}")
    if location not in LOCATIONS:
        raise ValueError(f"unknown defect location {location!r}; known: {', '.join(LOCATIONS)}")
    u = rng.uniform
    dims = {
        "scratch": (u(6, 16), u(0.12, 0.3), u(0.03, 0.12)),
        "dent": (u(2.0, 5.0), 0.0, u(0.06, 0.25)),
        "crack": (u(4, 12), u(0.05, 0.12), u(0.12, 0.35)),
        "burr": (u(2.5, 7), u(0.2, 0.5), u(0.06, 0.2)),
        "pit": (u(1.5, 3.5), u(0.12, 0.3), u(0.1, 0.25)),
    }[kind]
    if sizes is not None:
        dims = tuple(u(*r) for r in (sizes.length_mm, sizes.width_mm, sizes.depth_mm))
    return Defect(kind, location, *dims, angle=float(u(0, np.pi)), seed=int(rng.integers(1 << 31)))


def _segment_distance(x, y, x0, y0, angle, half_len):
    """Distance to a segment through (x0, y0) along ``angle``, and the position along it."""
    c, s = np.cos(angle), np.sin(angle)
    t = (x - x0) * c + (y - y0) * s
    n = -(x - x0) * s + (y - y0) * c
    tc = np.clip(t, -half_len, half_len)
    return np.hypot(t - tc, n), t


def relief(defect: Defect, x: np.ndarray, y: np.ndarray, x0: float, y0: float) -> np.ndarray:
    """The defect's height change (mm) over coordinate grids, centred at (x0, y0) mm.

    Grooves and holes are negative (away from the sensor), burrs positive.
    """
    rng = np.random.default_rng(defect.seed)
    d = defect
    if d.kind == "scratch":
        dist, t = _segment_distance(x, y, x0, y0, d.angle, d.length_mm / 2)
        # Depth tapers toward the ends, as a tool drags in and lifts out.
        taper = np.clip(1 - (np.abs(t) / (d.length_mm / 2)) ** 4, 0, 1)
        return -d.depth_mm * taper * np.clip(1 - dist / (d.width_mm / 2), 0, None)
    if d.kind == "dent":
        r2 = ((x - x0) ** 2 + (y - y0) ** 2) / (d.length_mm / 2) ** 2
        return -d.depth_mm * np.exp(-2.5 * r2)
    if d.kind == "crack":
        out = np.zeros_like(x)
        # A random walk of short segments, with one branch.
        for branch in range(2):
            px, py = x0, y0
            ang = d.angle + (0 if branch == 0 else rng.uniform(0.6, 1.2) * rng.choice([-1, 1]))
            steps = 10 if branch == 0 else 5
            step = d.length_mm / 10
            for i in range(steps):
                ang += rng.normal(0, 0.45)
                nx, ny = px + step * np.cos(ang), py + step * np.sin(ang)
                dist, _ = _segment_distance(x, y, (px + nx) / 2, (py + ny) / 2, ang, step / 2)
                w = d.width_mm * (1 - 0.6 * i / steps) * (0.6 if branch else 1.0)
                out = np.minimum(out, -d.depth_mm * np.clip(1 - dist / (w / 2), 0, None) ** 0.5)
                px, py = nx, ny
            if branch == 0:
                x0, y0 = x0 + 0.4 * d.length_mm * np.cos(d.angle), y0 + 0.4 * d.length_mm * np.sin(d.angle)
        return out
    if d.kind == "burr":
        dist, t = _segment_distance(x, y, x0, y0, d.angle, d.length_mm / 2)
        ragged = 1 + 0.35 * np.sin(t * 7.3 + d.seed % 17) * np.sin(t * 3.1)
        return d.depth_mm * ragged * np.clip(1 - dist / d.width_mm, 0, None) ** 1.5
    if d.kind == "pit":
        out = np.zeros_like(x)
        for _ in range(int(rng.integers(2, 7))):
            px = x0 + rng.uniform(-0.5, 0.5) * d.length_mm
            py = y0 + rng.uniform(-0.5, 0.5) * d.length_mm
            rr = d.width_mm * rng.uniform(0.6, 1.3)
            dist = np.hypot(x - px, y - py)
            out = np.minimum(out, -d.depth_mm * np.sqrt(np.clip(1 - (dist / rr) ** 2, 0, None)))
        return out
    raise AssertionError(d.kind)  # pragma: no cover
