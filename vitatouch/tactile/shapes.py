"""Geometry checks on heightmaps: fitting a sphere to a reconstructed dome."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SphereFit:
    """A sphere fitted to a dome: centre in image pixels, radius in mm."""

    x_px: float
    y_px: float
    radius_mm: float
    rms_mm: float


def fit_sphere(
    height_mm: np.ndarray, mm_per_px: float, near_px: tuple[float, float], within_px: float
) -> SphereFit:
    """Fit a sphere to the part of a heightmap within ``within_px`` of the dome's apex.

    The apex is the depth-weighted centroid of the positive heights near ``near_px``; the fit is
    the algebraic least-squares sphere ``x^2 + y^2 + z^2 + Dx + Ey + Fz + G = 0`` in mm.
    """
    h, w = height_mm.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    z = np.asarray(height_mm, np.float64)
    around = np.hypot(xx - near_px[0], yy - near_px[1]) < 2 * within_px
    weight = np.clip(z, 0, None) * around
    if weight.sum() <= 0:
        raise ValueError("no positive heights near the given point")
    cx = float((weight * xx).sum() / weight.sum())
    cy = float((weight * yy).sum() / weight.sum())
    sel = np.hypot(xx - cx, yy - cy) < within_px
    x = (xx[sel] - cx) * mm_per_px
    y = (yy[sel] - cy) * mm_per_px
    zs = z[sel]
    a = np.column_stack([x, y, zs, np.ones_like(x)])
    b = -(x**2 + y**2 + zs**2)
    (d, e, f, g), *_ = np.linalg.lstsq(a, b, rcond=None)
    radius = float(np.sqrt(max(d**2 / 4 + e**2 / 4 + f**2 / 4 - g, 0.0)))
    centre = np.array([-d / 2, -e / 2, -f / 2])
    resid = np.sqrt((x - centre[0]) ** 2 + (y - centre[1]) ** 2 + (zs - centre[2]) ** 2) - radius
    return SphereFit(
        cx + centre[0] / mm_per_px, cy + centre[1] / mm_per_px, radius, float(np.sqrt(np.mean(resid**2)))
    )
