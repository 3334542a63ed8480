"""Contact mechanics of a gel pressed against an object, in millimetres.

The gel is modelled as an elastic layer (a Winkler foundation: local pressure proportional to local
compression) in series with the object's own surface layer. Where the object comes within ``delta``
of the gel, both compress; the gel takes the share ``k_obj / (k_gel + k_obj)`` of it. A hard object
(``k_obj >> k_gel``) leaves the full imprint; a soft one yields, so for the same force it is pressed
further in (a broader contact) while the gel itself is pressed less (a shallower imprint). The
elastomer cannot follow features finer than about its own thickness: the imprint is smoothed by a
Gaussian whose width scales with the gel thickness, and a soft object smooths its own relief too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from vitatouch.tactile.specs import SensorSpec

#: Foundation stiffness of a Shore 00-55 gel layer, N/mm^3 (pressure per mm of compression).
GEL_STIFFNESS = 0.2
#: Width of the elastomer's smoothing kernel as a fraction of its thickness.
GEL_SMOOTHING = 0.04


@dataclass(frozen=True)
class Press:
    """The result of one press.

    Attributes:
        deformation_mm: gel indentation (H, W), mm, >= 0; positive where the gel is pressed in.
        contact_mask: where object and gel touch.
        approach_mm: how far the object moved past first contact.
        force_n: contact force.
    """

    deformation_mm: np.ndarray
    contact_mask: np.ndarray
    approach_mm: float
    force_n: float


def press(
    surface_mm: np.ndarray,
    spec: SensorSpec,
    *,
    depth_mm: float | None = None,
    force_n: float | None = None,
    stiffness_ratio: float = 1e4,
) -> Press:
    """Press an object's surface into the gel, by depth or by force.

    Args:
        surface_mm: the object's surface (H, W) in mm, larger values closer to the gel; only its
            shape matters (it is referenced to its highest point). NaN marks "no object here"
            (beyond a part's edge).
        spec: the sensor (pixel size, gel thickness, bottoming-out depth).
        depth_mm: approach past first contact (depth control), or
        force_n: contact force to reach (force control, solved by bisection on the approach).
        stiffness_ratio: object / gel stiffness. ~1e4 for metals, ~30-300 for plastics and wood,
            below ~3 for rubbers, foams and fabrics.

    Returns:
        A :class:`Press`.
    """
    if (depth_mm is None) == (force_n is None):
        raise ValueError("press() needs exactly one of depth_mm or force_n")
    if stiffness_ratio <= 0:
        raise ValueError("stiffness_ratio must be positive")
    surface = np.asarray(surface_mm, dtype=np.float64)
    present = np.isfinite(surface)
    if not present.any():
        zero = np.zeros(surface.shape, np.float32)
        return Press(zero, zero.astype(bool), 0.0, 0.0)
    gap = np.where(present, np.nanmax(surface) - surface, np.inf)  # (H, W) mm

    # Gel and object compress in series: the gel takes share_gel of each local compression.
    share_gel = stiffness_ratio / (1.0 + stiffness_ratio)
    k_eff = GEL_STIFFNESS * share_gel  # springs in series
    px_area = spec.mm_per_px**2

    def force_at(delta: float) -> float:
        return float(k_eff * np.clip(delta - gap, 0, None).sum() * px_area)

    if depth_mm is not None:
        delta = float(depth_mm)
    else:
        lo, hi = 0.0, 1.0
        while force_at(hi) < force_n and hi < 1e3:
            hi *= 2
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if force_at(mid) < force_n else (lo, mid)
        delta = hi
    compression = np.clip(delta - gap, 0, None)  # (H, W) mm, shared by gel and object
    gel = compression * share_gel
    # The elastomer spreads each indentation over about its own thickness; a soft object (low
    # ratio) adds its own spreading, so its imprint is broader and rounder.
    sigma_mm = spec.gel_thickness_mm * GEL_SMOOTHING * (1.0 + 1.5 / (1.0 + stiffness_ratio))
    gel = ndimage.gaussian_filter(gel, sigma_mm / spec.mm_per_px, mode="nearest")
    gel = np.minimum(gel, spec.max_depth_mm)  # the gel bottoms out on its backing
    return Press(gel.astype(np.float32), compression > 0, delta, force_at(delta))


def sphere_surface(
    shape: tuple[int, int], center_px: tuple[float, float], radius_mm: float, mm_per_px: float
) -> np.ndarray:
    """Surface of a ball (mm, toward the gel) over an image grid; NaN outside its silhouette."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    rho2 = ((xx - center_px[0]) ** 2 + (yy - center_px[1]) ** 2) * mm_per_px**2
    return np.where(rho2 < radius_mm**2, np.sqrt(np.clip(radius_mm**2 - rho2, 0, None)), np.nan)


def ball_imprint(
    shape: tuple[int, int],
    center_px: tuple[float, float],
    radius_mm: float,
    depth_mm: float,
    mm_per_px: float,
) -> np.ndarray:
    """Exact indentation (mm) of a rigid ball pressed ``depth_mm`` into an ideal gel."""
    surf = sphere_surface(shape, center_px, radius_mm, mm_per_px)
    return np.nan_to_num(np.clip(surf - (radius_mm - depth_mm), 0, None)).astype(np.float32)
