"""Poisson integration of gradient fields (DCT, Neumann boundaries)."""

from __future__ import annotations

import numpy as np
import pytest

from vitatouch.tactile.contact import ball_imprint
from vitatouch.tactile.poisson import integrate_gradients


def _integrate_like(z: np.ndarray) -> np.ndarray:
    """Integrate z's own finite-difference gradients; align the free constant (the mean)."""
    gy, gx = np.gradient(z)
    out = integrate_gradients(gx, gy)
    return out + (z.mean() - out.mean())


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


def test_recovers_a_gaussian_bump() -> None:
    h, w = 240, 320
    yy, xx = np.mgrid[0:h, 0:w]
    z = 0.4 * np.exp(-((xx - 150.0) ** 2 + (yy - 110.0) ** 2) / (2 * 25.0**2))
    out = _integrate_like(z)
    assert out.shape == (h, w) and out.dtype == np.float64
    assert _rmse(out, z) < 1e-4  # 0.025% of the bump's height
    assert abs(out.max() - 0.4) < 1e-3
    assert np.unravel_index(out.argmax(), out.shape) == (110, 150)


def test_recovers_a_ball_imprint_in_mm() -> None:
    mm_per_px = 0.0634
    z = ball_imprint((240, 320), (171.3, 97.8), 2.5, 0.5, mm_per_px).astype(np.float64)
    gy, gx = np.gradient(z)  # mm per pixel step
    out = integrate_gradients(gx, gy)
    out -= np.median(out[z == 0])  # the untouched gel at zero, as the reconstructor does
    assert _rmse(out, z) < 1e-3  # the rim's kink costs a little
    assert abs(out.max() - 0.5) < 0.01


def test_recovers_a_tilted_plane_exactly_on_an_odd_grid() -> None:
    h, w = 37, 53
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    z = 0.3 * xx - 0.7 * yy
    out = _integrate_like(z)
    assert np.allclose(out, z, atol=1e-9)


def test_output_has_zero_mean() -> None:
    rng = np.random.default_rng(0)
    gx, gy = rng.normal(size=(2, 30, 40))
    out = integrate_gradients(gx, gy)
    assert abs(out.mean()) < 1e-12


def test_zero_gradients_give_a_flat_surface() -> None:
    out = integrate_gradients(np.zeros((16, 24)), np.zeros((16, 24)))
    assert np.array_equal(out, np.zeros((16, 24)))


@pytest.mark.parametrize(
    ("gx_shape", "gy_shape"),
    [
        ((10, 12), (12, 10)),
        ((10, 12), (10, 13)),
        ((10,), (10,)),
        ((2, 10, 12), (2, 10, 12)),
    ],
    ids=["transposed", "one-column-more", "1-d", "3-d"],
)
def test_mismatched_or_non_2d_fields_raise(gx_shape: tuple, gy_shape: tuple) -> None:
    with pytest.raises(ValueError, match="gradient fields"):
        integrate_gradients(np.zeros(gx_shape), np.zeros(gy_shape))
