"""Image formation in a vision-based tactile sensor: gel heightmap (mm) -> tactile RGB image.

The camera looks at the back of a coated elastomer lit from its rim by three coloured LEDs at
different azimuths (GelSight's photometric-stereo design; TACTO's renderer uses R, G, B lights
120 degrees apart). Each pixel's colour is the flat-gel background colour there, modulated by how
much the local surface normal turns toward or away from each light (Lambertian), plus a little
specular sheen, printed marker dots, lens vignetting and sensor noise (TACTO: std ~7 of 255).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from vitatouch.tactile.specs import SensorSpec


@dataclass(frozen=True)
class Light:
    """One LED: direction (degrees) and colour (linear RGB gains, 0..1)."""

    azimuth_deg: float
    elevation_deg: float
    colour: tuple[float, float, float]

    def direction(self) -> np.ndarray:
        az, el = np.deg2rad(self.azimuth_deg), np.deg2rad(self.elevation_deg)
        return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def _default_lights() -> tuple[Light, ...]:
    # Colour cross-talk: real LEDs and the camera's Bayer filter overlap a little.
    return (
        Light(0.0, 30.0, (0.85, 0.10, 0.05)),
        Light(120.0, 30.0, (0.08, 0.85, 0.07)),
        Light(240.0, 30.0, (0.05, 0.10, 0.85)),
    )


@dataclass(frozen=True)
class Optics:
    """What one sensor unit's optics do to light. Units of colour: 0..255.

    Attributes:
        lights: the LEDs.
        background_rgb: mean colour of the flat gel.
        rim_falloff: how much brighter each LED makes its own side of the frame (0 = uniform).
        vignetting: darkening at the frame corners (fraction).
        specular: strength of the coating's sheen.
        shininess: Blinn-Phong exponent of the sheen.
        gain: contrast of the shading (how strongly slopes change colour).
        noise_std: per-pixel sensor noise, in 0..255 units.
        marker_spacing_mm: pitch of the printed dot grid (0 = no markers).
        marker_radius_mm: dot radius.
        marker_darkness: how dark a dot is (fraction of light absorbed).
    """

    lights: tuple[Light, ...] = field(default_factory=_default_lights)
    background_rgb: tuple[float, float, float] = (150.0, 145.0, 160.0)
    rim_falloff: float = 0.18
    vignetting: float = 0.12
    specular: float = 0.08
    shininess: float = 12.0
    gain: float = 1.0
    noise_std: float = 3.0
    marker_spacing_mm: float = 1.1
    marker_radius_mm: float = 0.16
    marker_darkness: float = 0.55

    def __post_init__(self) -> None:
        if len(self.lights) < 3:
            raise ValueError("Optics.lights needs at least three lights to encode two gradients")
        if self.noise_std < 0:
            raise ValueError("Optics.noise_std must be >= 0")

    @classmethod
    def random(cls, rng: np.random.Generator, *, markers: bool = True) -> Optics:
        """A plausible sensor unit: LED positions, gel tint and camera noise vary unit to unit."""
        rot = rng.uniform(0, 360)
        lights = tuple(
            Light(rot + 120 * i + rng.normal(0, 6), rng.uniform(24, 38), lt.colour)
            for i, lt in enumerate(_default_lights())
        )
        base = np.array([150.0, 145.0, 160.0]) + rng.normal(0, 14, 3)
        return cls(
            lights=lights,
            background_rgb=tuple(np.clip(base, 90, 200)),
            rim_falloff=rng.uniform(0.08, 0.3),
            vignetting=rng.uniform(0.05, 0.2),
            specular=rng.uniform(0.03, 0.12),
            gain=rng.uniform(0.7, 1.3),
            noise_std=rng.uniform(1.5, 5.0),
            marker_spacing_mm=rng.uniform(0.9, 1.4) if markers else 0.0,
            marker_darkness=rng.uniform(0.4, 0.7),
        )

    def without_markers(self) -> Optics:
        return replace(self, marker_spacing_mm=0.0)


def background_field(spec: SensorSpec, optics: Optics) -> np.ndarray:
    """Noise-free colour of the flat gel (H, W, 3), float in 0..255: LED falloff and vignetting."""
    h, w = spec.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    u = (xx - (w - 1) / 2) / (max(h, w) / 2)
    v = (yy - (h - 1) / 2) / (max(h, w) / 2)
    field_ = np.empty((h, w, 3))
    base = np.asarray(optics.background_rgb)
    for c in range(3):
        # Each channel is lit mostly by one LED: brighter on that LED's side of the frame.
        lt = max(optics.lights, key=lambda lt, c=c: lt.colour[c])
        d = lt.direction()
        side = (u * d[0] + v * d[1]) / max(np.hypot(d[0], d[1]), 1e-9)
        field_[..., c] = base[c] * (1 + optics.rim_falloff * side)
    field_ *= (1 - optics.vignetting * (u**2 + v**2))[..., None]
    return field_


def surface_normals(height_mm: np.ndarray, mm_per_px: float) -> np.ndarray:
    """Unit normals (H, W, 3) of the gel surface seen from the camera (z toward the camera)."""
    gy, gx = np.gradient(np.asarray(height_mm, dtype=np.float64), mm_per_px)
    n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def marker_mask(spec: SensorSpec, optics: Optics, offset_px: tuple[float, float] = (0, 0)) -> np.ndarray:
    """Soft-edged mask (H, W) in 0..1 of the printed marker dots."""
    h, w = spec.shape
    if optics.marker_spacing_mm <= 0:
        return np.zeros((h, w))
    pitch = optics.marker_spacing_mm / spec.mm_per_px
    radius = optics.marker_radius_mm / spec.mm_per_px
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    dx = (xx - offset_px[0] - w / 2) % pitch - pitch / 2
    dy = (yy - offset_px[1] - h / 2) % pitch - pitch / 2
    r = np.hypot(dx, dy)
    return np.clip(radius + 0.5 - r, 0, 1)


def shade(normals: np.ndarray, optics: Optics) -> np.ndarray:
    """Relative brightness per channel (H, W, 3): 1 where the gel is flat."""
    flat = np.array([0.0, 0.0, 1.0])  # also the view direction: the camera looks down z
    out = np.zeros((*normals.shape[:2], 3))
    ref = np.zeros(3)
    for lt in optics.lights:
        d = lt.direction()
        col = np.asarray(lt.colour)
        half = (d + flat) / np.linalg.norm(d + flat)
        lam = np.clip(normals @ d, 0, None)
        spec = optics.specular * np.clip(normals @ half, 0, None) ** optics.shininess
        lam0 = max(float(flat @ d), 1e-6)
        spec0 = optics.specular * float(flat @ half) ** optics.shininess
        # Contrast gain around the flat value: the coating and camera curve steepen the response.
        rel = 1 + optics.gain * (lam - lam0) / lam0 + (spec - spec0)
        out += rel[..., None] * col
        ref += col
    return out / ref


#: Lateral marker motion per unit of depth x slope (the gel's surface stretch).
_MARKER_STRETCH = 0.5


def render_tactile(
    height_mm: np.ndarray,
    spec: SensorSpec,
    optics: Optics | None = None,
    *,
    rng: np.random.Generator | None = None,
    noise: bool = True,
    markers: bool = True,
) -> np.ndarray:
    """Render the image a tactile sensor sees for a given gel indentation.

    Args:
        height_mm: gel indentation (H, W) matching ``spec.shape``, mm, positive where pressed in.
        spec: the sensor.
        optics: the sensor unit's optics (default: a nominal GelSight-like unit).
        rng: source of sensor noise (default: a fixed seed, so renders are reproducible).
        noise: add sensor noise.
        markers: print the marker dots (if the optics have them).

    Returns:
        ``uint8`` RGB image (H, W, 3).
    """
    optics = optics or Optics()
    height = np.asarray(height_mm, dtype=np.float64)
    if height.shape != spec.shape:
        raise ValueError(f"heightmap is {height.shape}, sensor {spec.name} frames are {spec.shape}")
    rng = rng or np.random.default_rng(0)
    img = background_field(spec, optics) * shade(surface_normals(height, spec.mm_per_px), optics)
    if markers and optics.marker_spacing_mm > 0:
        # Dots are printed on the gel: where it is pressed in, the surface stretches and they
        # move outward, down the slope, by roughly depth x slope x Poisson-like factor.
        gy, gx = np.gradient(height, spec.mm_per_px)  # slopes, mm/mm
        mask = marker_mask(spec, optics)
        stretch = _MARKER_STRETCH * height / spec.mm_per_px  # px
        dx, dy = -gx * stretch, -gy * stretch  # px, away from the deepest point
        if max(np.abs(dx).max(), np.abs(dy).max()) > 0.05:
            mask = _advect(mask, dx, dy)
        img *= (1 - optics.marker_darkness * mask)[..., None]
    if noise and optics.noise_std > 0:
        img += rng.normal(0, optics.noise_std, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_background(
    spec: SensorSpec,
    optics: Optics | None = None,
    *,
    rng: np.random.Generator | None = None,
    noise: bool = True,
    markers: bool = True,
) -> np.ndarray:
    """The frame the sensor shows with nothing pressed (what ``capture background`` grabs)."""
    return render_tactile(np.zeros(spec.shape), spec, optics, rng=rng, noise=noise, markers=markers)


def _advect(mask: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    import cv2

    h, w = mask.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    return cv2.remap(
        mask.astype(np.float32),
        xx - dx.astype(np.float32),
        yy - dy.astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    )
