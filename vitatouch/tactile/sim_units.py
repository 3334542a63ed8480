"""The shipped calibrations of VitaSim's simulated GelSight Mini units, and how they are made.

``checkpoints/tactile/gelsight_mini_sim/unit{0..3}.safetensors`` are the calibrations of the four
simulated GelSight Mini units that ``vitatouch sim`` draws with its default seed (the sample
data). One calibration cannot serve them all: the simulator turns each unit's LED ring by a random
angle (here -62 to +51 degrees), which changes which slope a colour means, and a calibration of one
unit reads another's presses at 10-50 % of their depth. Each file records a thumbnail of its unit's
flat-gel background, and :func:`default_calibration` picks the unit whose background is nearest.
They were made with::

    vitatouch calibrate-sim --out checkpoints/tactile/gelsight_mini_sim

(sim seed 0, 12 rendered presses of a 2.5 mm ball per unit, JPEG-compressed as ``vitatouch sim``
writes its frames, 200 epochs, fit seed = unit index; about 25 s per unit on one core.)
"""

from __future__ import annotations

import functools
import io
import math
import os
from pathlib import Path

import cv2
import numpy as np

from vitatouch.errors import CalibrationError
from vitatouch.tactile import contact, optics
from vitatouch.tactile.calibration import Calibration, Circle, remove_markers
from vitatouch.tactile.specs import SensorSpec

#: The shipped calibrations of the simulated GelSight Mini units (see the module's text).
DEFAULT_CALIBRATION_DIR = (
    Path(__file__).resolve().parents[2] / "checkpoints" / "tactile" / "gelsight_mini_sim"
)

#: Mean absolute difference (0..255) between background thumbnails beyond which a background is
#: taken to be from a sensor the shipped calibrations do not describe. Within a simulated unit the
#: distance stays below ~5 (also for backgrounds estimated from a frame), between units above ~11.
UNIT_MATCH_DISTANCE = 8.0
_THUMB_SIZE = (8, 6)  # (width, height) of the background thumbnail stored in a calibration


def default_calibration(
    background: np.ndarray | None = None, *, folder: str | os.PathLike = DEFAULT_CALIBRATION_DIR
) -> Calibration:
    """The shipped calibration of the simulated GelSight Mini unit nearest to ``background``.

    Args:
        background: the sensor's flat-gel frame (RGB); ``None`` gives the first unit.
        folder: a folder of calibrations made by :func:`fit_sim_calibrations`.

    Raises:
        CalibrationError: the folder holds no readable calibration.
    """
    return nearest_calibration(background, Path(folder))[0]


def nearest_calibration(background: np.ndarray | None, folder: Path) -> tuple[Calibration, float]:
    """The calibration in ``folder`` whose unit's background thumbnail is nearest to
    ``background`` (the first for None), and that distance (mean absolute, 0..255)."""
    cals = _load_calibrations(str(folder))
    if background is None:
        return cals[0], 0.0
    thumb = _thumbnail(background)
    best, best_d = cals[0], math.inf
    for cal in cals:
        ref = cal.meta.get("reference_background")
        if ref is None:
            continue
        d = float(np.abs(thumb - np.asarray(ref, np.float32)).mean())
        if d < best_d:
            best, best_d = cal, d
    return best, best_d


@functools.lru_cache(maxsize=4)
def _load_calibrations(folder: str) -> tuple[Calibration, ...]:
    # Cached per folder: a handful of KB each, read once per process instead of once per frame.
    paths = sorted(Path(folder).glob("*.safetensors"))
    if not paths:
        raise CalibrationError(f"no calibration files in {folder}")
    return tuple(Calibration.load(p) for p in paths)


def _thumbnail(background: np.ndarray) -> np.ndarray:
    """(6, 8, 3) float32 of the marker-free background: its coarse shading, which tells units apart."""
    return cv2.resize(remove_markers(background), _THUMB_SIZE, interpolation=cv2.INTER_AREA).astype(
        np.float32
    )


def rendered_ball_presses(
    spec: SensorSpec, unit: optics.Optics, n: int, radius_mm: float, rng: np.random.Generator
) -> list[tuple[np.ndarray, Circle, np.ndarray]]:
    """Ball presses at random places and depths, rendered with ``unit``'s optics: (image, true
    contact circle, true height). What the shipped calibrations were fitted on, and what
    ``bench reconstruct`` measures against."""
    h, w = spec.shape
    out = []
    for _ in range(n):
        c = (rng.uniform(0.2 * w, 0.8 * w), rng.uniform(0.2 * h, 0.8 * h))
        depth = rng.uniform(0.25, 0.75) * radius_mm * 0.5
        surf = contact.sphere_surface(spec.shape, c, radius_mm, spec.mm_per_px)
        height = contact.press(surf, spec, depth_mm=depth).deformation_mm
        a = np.sqrt(radius_mm**2 - (radius_mm - depth) ** 2) / spec.mm_per_px
        out.append((optics.render_tactile(height, spec, unit, rng=rng), Circle(*c, a), height))
    return out


def fit_sim_calibrations(
    out_dir: str | os.PathLike,
    *,
    sim_seed: int = 0,
    presses: int = 12,
    ball_radius_mm: float = 2.5,
    epochs: int = 200,
    progress: bool = False,
) -> list[Path]:
    """Fit and write one calibration per sensor unit of ``vitatouch sim --seed sim_seed``.

    Each unit's presses are rendered with that unit's optics at random places and depths (as
    ``benchmarks/reconstruct.py`` does), JPEG-compressed as the simulator saves its frames, and fitted
    against the unit's background as ``vitatouch sim`` renders it. The thumbnail of that background
    goes into the calibration's metadata so :func:`default_calibration` can pick the unit.
    """
    from PIL import Image

    from vitatouch.sim.writer import SimConfig, sensor_units
    from vitatouch.tactile.calibration import fit_calibration
    from vitatouch.tactile.specs import get_sensor

    cfg = SimConfig(seed=sim_seed)
    spec = get_sensor(cfg.sensor)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    def as_saved(img: np.ndarray) -> np.ndarray:
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="JPEG", quality=95, subsampling=0)  # as save_rgb
        return np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))

    written = []
    for k, unit in enumerate(sensor_units(cfg)):
        # The same generator as vitatouch.sim.writer.write_dataset uses for background_unit{k}.png.
        bg = optics.render_background(spec, unit, rng=np.random.default_rng([sim_seed, 3_000_017, k]))
        rng = np.random.default_rng([sim_seed, 5_000_011, k])
        shots = [
            (as_saved(im), circle)
            for im, circle, _ in rendered_ball_presses(spec, unit, presses, ball_radius_mm, rng)
        ]
        cal = fit_calibration(
            shots, bg, ball_radius_mm, spec.mm_per_px, epochs=epochs, seed=k, progress=progress
        )
        cal.meta.update(
            {
                "name": f"simulated GelSight Mini unit {k}",
                "sensor": spec.name,
                "sim_seed": sim_seed,
                "sim_unit": k,
                "reference_background": np.round(_thumbnail(bg), 1).tolist(),
            }
        )
        path = out / f"unit{k}.safetensors"
        cal.save(path)
        written.append(path)
        if progress:
            print(f"unit {k}: L1 {cal.meta['train_l1']:.4f} -> {path}", flush=True)
    _load_calibrations.cache_clear()
    return written
