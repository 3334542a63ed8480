"""Surface relief in millimetres: random roughness, manufactured and natural textures.

Every generator takes coordinate grids ``x, y`` in mm (already rotated into the object's frame)
and returns heights in mm, positive toward the sensor. Evaluated on the tactile grid
(~0.06 mm/px) they give the imprint; on the camera grid (~0.3 mm/px) the same functions drive the
object's appearance, so what is seen and what is felt come from one surface.
"""

from __future__ import annotations

import numpy as np

from vitatouch.sim.materials import TEXTURES


def spectral_noise(
    shape: tuple[int, int],
    mm_per_px: float,
    rms_mm: float,
    corr_mm: float,
    rng: np.random.Generator,
    *,
    hurst: float = 0.8,
    anisotropy: float = 1.0,
    angle: float = 0.0,
) -> np.ndarray:
    """Gaussian random roughness with a self-affine spectrum (RMS height, correlation length).

    The power spectrum is flat below ``1 / corr_mm`` and falls as ``q^-(2 + 2H)`` above it, the
    usual model of machined and natural surfaces; ``anisotropy`` > 1 stretches it along ``angle``
    (brushed or ground finishes).
    """
    h, w = shape
    qy = np.fft.fftfreq(h, d=mm_per_px)[:, None]
    qx = np.fft.rfftfreq(w, d=mm_per_px)[None, :]
    c, s = np.cos(angle), np.sin(angle)
    qa = qx * c + qy * s
    qb = -qx * s + qy * c
    q = np.sqrt((qa / anisotropy) ** 2 + (qb * anisotropy) ** 2)
    q0 = 1.0 / max(corr_mm, 1e-6)
    psd = (1 + (q / q0) ** 2) ** (-(1 + hurst))
    spectrum = (rng.normal(size=psd.shape) + 1j * rng.normal(size=psd.shape)) * np.sqrt(psd)
    field = np.fft.irfft2(spectrum, s=(h, w))
    std = field.std()
    return field * (rms_mm / std) if std > 0 else field


def _tri(t: np.ndarray) -> np.ndarray:
    """Triangle wave in 0..1 of period 1."""
    return 1 - 2 * np.abs(t - np.floor(t) - 0.5)


def _cells(
    x: np.ndarray, y: np.ndarray, pitch: float, rng: np.random.Generator, jitter: float = 0.8
) -> np.ndarray:
    """Distance (mm) to the nearest point of a jittered grid of points (a Worley pattern).

    Each grid cell's point comes from a hash of the cell's integer coordinates and one seed, so a
    tactile grid and a camera grid over the same object see the same points.
    """
    seed = int(rng.integers(1 << 30))
    gx = np.floor(x / pitch).astype(np.int64)
    gy = np.floor(y / pitch).astype(np.int64)
    x0, y0 = int(gx.min()) - 1, int(gy.min()) - 1
    cy, cx = np.mgrid[y0 : int(gy.max()) + 2, x0 : int(gx.max()) + 2]
    hsh = np.sin(cx * 127.1 + cy * 311.7 + seed) * 43758.5453
    ox = ((hsh - np.floor(hsh)) * jitter + (1 - jitter) / 2 + cx) * pitch
    hsh = np.sin(cx * 269.5 + cy * 183.3 + seed) * 24634.6345
    oy = ((hsh - np.floor(hsh)) * jitter + (1 - jitter) / 2 + cy) * pitch
    best2 = np.full(x.shape, np.inf)
    for dy in (-1, 0, 1):
        iy = gy + dy - y0
        for dx in (-1, 0, 1):
            ix = gx + dx - x0
            d2 = (x - ox[iy, ix]) ** 2 + (y - oy[iy, ix]) ** 2
            np.minimum(best2, d2, out=best2)
    return np.sqrt(best2)


def texture(
    kind: str, x: np.ndarray, y: np.ndarray, pitch: float, depth: float, rng: np.random.Generator
) -> np.ndarray:
    """Height (mm) of a texture over coordinate grids in mm.

    Args:
        kind: one of :data:`vitatouch.sim.materials.TEXTURES`.
        x: x coordinates (mm) in the object's frame.
        y: y coordinates (mm).
        pitch: period or feature size (mm).
        depth: peak-to-valley relief (mm).
        rng: seeds the texture's random parts (a fresh generator with the object's seed gives the
            same texture on every grid).
    """
    if kind not in TEXTURES:
        raise ValueError(f"unknown texture {kind!r}")
    if kind == "none" or depth <= 0:
        return np.zeros_like(x)
    p = pitch
    if kind == "brushed":
        # Fine parallel lines of random depth: a hash of the line index.
        idx = np.floor(y / p)
        hsh = np.sin(idx * 12.9898 + rng.uniform(0, 100)) * 43758.5453
        return depth * (hsh - np.floor(hsh)) * (1 - _tri(y / p) ** 4)
    if kind == "knurl":
        # Two sets of helical grooves at +-30 degrees leave pyramids.
        a = _tri((x * np.cos(0.52) + y * np.sin(0.52)) / p)
        b = _tri((x * np.cos(-0.52) + y * np.sin(-0.52)) / p)
        return depth * np.minimum(a, b)
    if kind == "diamond_plate":
        # Raised lozenges in a herringbone pattern on a flat plate.
        u, v = x / p, y / p
        row = np.floor(v)
        ang = np.where(row % 2 == 0, 0.6, -0.6)
        cu = (np.floor(u) + 0.5) - u
        cv = (row + 0.5) - v
        du = cu * np.cos(ang) + cv * np.sin(ang)
        dv = -cu * np.sin(ang) + cv * np.cos(ang)
        r = (du / 0.42) ** 2 + (dv / 0.09) ** 2
        return depth * np.clip(1 - r, 0, 1) ** 0.3
    if kind == "layers":
        # 3D-printing layer lines: rounded ridges.
        return depth * np.sin(np.pi * (y / p - np.floor(y / p))) ** 0.6
    if kind == "pebbled":
        d = _cells(x, y, p, rng)
        return depth * np.clip(1 - (d / (0.55 * p)) ** 2, 0, None)
    if kind == "dimpled":
        d = _cells(x, y, p, rng, jitter=0.3)
        return -depth * np.clip(1 - (d / (0.35 * p)) ** 2, 0, None)
    if kind == "ribbed":
        return depth * np.clip(np.cos(2 * np.pi * y / p) * 1.6, -1, 1) * 0.5
    if kind == "grain":
        # Wood: growth rings distorted by a smooth field, as streaks along x.
        warp = spectral_noise(x.shape, _grid_step(x), 3 * p, 8 * p, rng)
        return depth * _tri((y + warp) / p) ** 2
    if kind == "weave":
        # Plain weave: warp and weft threads passing over and under each other.
        u, v = x / p, y / p
        over = ((np.floor(u) + np.floor(v)) % 2) * 2 - 1
        warp = np.sin(np.pi * (u - np.floor(u))) ** 0.7
        weft = np.sin(np.pi * (v - np.floor(v))) ** 0.7
        return depth * 0.5 * (np.where(over > 0, warp, weft) + 0.3 * warp * weft)
    if kind == "porous":
        d = _cells(x, y, p, rng, jitter=1.0)
        return -depth * np.clip(1 - (d / (0.45 * p)), 0, None) ** 0.5
    if kind == "grit":
        d = _cells(x, y, p, rng, jitter=1.0)
        return depth * np.clip(1 - d / (0.5 * p), 0, None) ** 1.5
    if kind == "beads":
        d = _cells(x, y, p, rng, jitter=0.5)
        return depth * np.sqrt(np.clip(1 - (d / (0.62 * p)) ** 2, 0, None))
    if kind == "leather":
        d = _cells(x, y, p, rng, jitter=1.0)
        return depth * np.clip(d / (0.5 * p), 0, 1) ** 0.5
    if kind == "fibres":
        return spectral_noise(
            x.shape, _grid_step(x), depth / 6, p, rng, anisotropy=4.0, angle=rng.uniform(0, np.pi)
        )
    if kind == "cells":
        d = _cells(x, y, p, rng, jitter=1.0)
        return -depth * np.exp(-((d / (0.3 * p)) ** 2))
    raise AssertionError(kind)  # pragma: no cover - TEXTURES and this function list the same kinds


def _grid_step(x: np.ndarray) -> float:
    step = float(np.hypot(x[0, 1] - x[0, 0], x[1, 0] - x[0, 0])) if x.shape[1] > 1 else 0.1
    return step if step > 0 else 0.1
