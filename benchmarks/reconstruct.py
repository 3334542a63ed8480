"""Reconstruction: frames per second at sensor resolution on one core, and accuracy.

Speed: a calibrated Reconstructor on rendered 320x240 (GelSight Mini) and 240x320 (DIGIT) presses,
BLAS and OpenCV limited to one thread, median of repeated runs. Accuracy: a rendered ball of known
radius (height RMSE, fitted radius) and, where the shared real captures are present, the real
GelSight ball presses (calibrate on 35, reconstruct 14: dome centre and radius of curvature).
"""

from __future__ import annotations

import csv
import statistics
import time

import cv2
import numpy as np
from threadpoolctl import threadpool_limits

from vitatouch.imageio import load_rgb
from vitatouch.tactile import optics
from vitatouch.tactile.calibration import Circle, fit_calibration
from vitatouch.tactile.reconstruct import Reconstructor
from vitatouch.tactile.shapes import fit_sphere
from vitatouch.tactile.sim_units import rendered_ball_presses
from vitatouch.tactile.specs import DIGIT, GELSIGHT_MINI, SensorSpec


def _speed(spec: SensorSpec, repeats: int, epochs: int) -> dict:
    rng = np.random.default_rng(0)
    unit = optics.Optics() if spec.markers else optics.Optics().without_markers()
    bg = optics.render_background(spec, unit, rng=rng)
    presses = rendered_ball_presses(spec, unit, 8, 2.5, rng)
    cal = fit_calibration([(im, c) for im, c, _ in presses], bg, 2.5, spec.mm_per_px,
                          epochs=epochs)
    rec = Reconstructor(cal, bg)
    frames = [im for im, _, _ in presses]
    times = []
    with threadpool_limits(1):
        prev = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            rec(frames[0])  # warm-up: caches, allocator
            for i in range(repeats):
                t0 = time.perf_counter()
                rec(frames[i % len(frames)])
                times.append(time.perf_counter() - t0)
        finally:
            cv2.setNumThreads(prev)
    med = statistics.median(times)
    return {"sensor": spec.name, "frame": [spec.width, spec.height], "repeats": repeats,
            "median_ms": round(med * 1e3, 2), "p90_ms": round(float(np.percentile(times, 90)) * 1e3, 2),
            "fps_one_core": round(1 / med, 1),
            "frame_budget_ms": round(1e3 / spec.fps, 1)}


def _synthetic_accuracy(epochs: int) -> dict:
    spec = GELSIGHT_MINI
    rng = np.random.default_rng(1)
    unit = optics.Optics.random(rng)
    bg = optics.render_background(spec, unit, rng=rng)
    radius = 2.5
    train = rendered_ball_presses(spec, unit, 12, radius, rng)
    cal = fit_calibration([(im, c) for im, c, _ in train], bg, radius, spec.mm_per_px,
                          epochs=epochs)
    rec = Reconstructor(cal, bg)
    rmse, radii = [], []
    for im, c, height in rendered_ball_presses(spec, unit, 6, radius, rng):
        got = rec(im).height_mm
        rmse.append(float(np.sqrt(np.mean((got - height) ** 2))))
        radii.append(fit_sphere(got, spec.mm_per_px, (c.x, c.y), 0.7 * c.r).radius_mm)
    return {"ball_radius_mm": radius, "test_presses": len(rmse),
            "height_rmse_mm_median": round(statistics.median(rmse), 4),
            "fitted_radius_mm_median": round(statistics.median(radii), 3),
            "radius_error_pct_median": round(abs(statistics.median(radii) - radius) / radius * 100, 2)}


def _real_accuracy(epochs: int) -> dict | None:
    from benchmarks import real_data_dir

    root = real_data_dir()
    if root is None or not (root / "taxim_ball_presses" / "labels.csv").is_file():
        return None
    d = root / "taxim_ball_presses"
    with open(d / "labels.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    bg = load_rgb(d / "background_f0.png")
    circles = [Circle(float(r["center_x_px"]), float(r["center_y_px"]),
                      float(r["contact_radius_px"])) for r in rows]
    images = [load_rgb(d / r["png"]) for r in rows]
    mm_per_px, radius = 0.1245, 2.0
    cal = fit_calibration(list(zip(images[:35], circles[:35], strict=True)), bg, radius,
                          mm_per_px, epochs=epochs)
    rec = Reconstructor(cal, bg)
    centre_err, radii = [], []
    for im, c in zip(images[35:], circles[35:], strict=True):
        fit = fit_sphere(rec(im).height_mm, mm_per_px, (c.x, c.y), 0.7 * c.r)
        centre_err.append(float(np.hypot(fit.x_px - c.x, fit.y_px - c.y)))
        radii.append(fit.radius_mm)
    return {"source": "Taxim GelSight ball presses (real), 160x120, 0.1245 mm/px",
            "ball_radius_mm": radius, "train_presses": 35, "test_presses": len(radii),
            "centre_error_px_median": round(statistics.median(centre_err), 2),
            "centre_error_px_max": round(max(centre_err), 2),
            "radius_of_curvature_mm_median": round(statistics.median(radii), 3),
            "radius_of_curvature_mm_range": [round(min(radii), 3), round(max(radii), 3)]}


def run(*, quick: bool = False) -> dict:
    """All reconstruction figures."""
    repeats = 20 if quick else 200
    epochs = 30 if quick else 200
    return {
        "speed": [_speed(GELSIGHT_MINI, repeats, 10), _speed(DIGIT, repeats, 10)],
        "synthetic_ball": _synthetic_accuracy(epochs),
        "real_ball": _real_accuracy(epochs),
    }
