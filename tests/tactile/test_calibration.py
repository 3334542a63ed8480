"""Ball-press calibration and reconstruction: rendered presses, the real Taxim GelSight presses,
the calibration file, and the errors a user can meet."""

from __future__ import annotations

import csv
import statistics
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.realdata import TAXIM
from vitatouch.errors import CalibrationError, ImageError
from vitatouch.imageio import load_rgb
from vitatouch.tactile import optics
from vitatouch.tactile.calibration import (
    Calibration,
    Circle,
    ball_gradients,
    colour_difference,
    detect_contact_circle,
    fit_calibration,
)
from vitatouch.tactile.reconstruct import Reconstructor, reconstruct
from vitatouch.tactile.shapes import fit_sphere
from vitatouch.tactile.sim_units import rendered_ball_presses
from vitatouch.tactile.specs import GELSIGHT_MINI

SPEC = GELSIGHT_MINI
BALL_MM = 2.5
REAL = TAXIM
REAL_MM_PER_PX = 0.1245
REAL_BALL_MM = 2.0


# --------------------------------------------------------------------------------------------
# Rendered presses of a randomly drawn sensor unit


class Synthetic:
    def __init__(self) -> None:
        # Seed 1 spreads the 12 training presses over the frame, so the 4 test presses fall
        # inside the area the calibration has seen (x, y are model inputs: it does not
        # extrapolate to a corner it was never shown).
        rng = np.random.default_rng(1)
        self.unit = optics.Optics.random(rng)
        self.background = optics.render_background(SPEC, self.unit, rng=rng)
        self.train = rendered_ball_presses(SPEC, self.unit, 12, BALL_MM, rng)
        self.test = rendered_ball_presses(SPEC, self.unit, 4, BALL_MM, rng)
        self._cal: Calibration | None = None

    @property
    def calibration(self) -> Calibration:
        if self._cal is None:
            self._cal = fit_calibration(
                [(im, c) for im, c, _ in self.train], self.background, BALL_MM, SPEC.mm_per_px, epochs=100
            )
        return self._cal


@pytest.fixture(scope="module")
def synthetic() -> Synthetic:
    return Synthetic()


def test_detect_contact_circle_on_rendered_presses(synthetic: Synthetic) -> None:
    for image, truth, _ in synthetic.train + synthetic.test:
        found = detect_contact_circle(image, synthetic.background)
        assert np.hypot(found.x - truth.x, found.y - truth.y) < 1.5, (found, truth)
        assert abs(found.r - truth.r) < 0.1 * truth.r, (found, truth)


@pytest.mark.slow
def test_calibrate_then_reconstruct_unseen_presses(synthetic: Synthetic) -> None:
    cal = synthetic.calibration
    assert cal.shape == SPEC.shape
    assert cal.meta["presses"] == 12 and cal.meta["ball_radius_mm"] == BALL_MM
    assert cal.meta["train_l1"] < 0.1
    rec = Reconstructor(cal, synthetic.background)
    for image, circle, truth in synthetic.test:
        got = rec(image)
        assert got.height_mm.dtype == np.float32 and got.height_mm.shape == SPEC.shape
        rmse = float(np.sqrt(np.mean((got.height_mm - truth) ** 2)))
        assert rmse < 0.03, rmse
        assert got.max_depth_mm == pytest.approx(float(truth.max()), rel=0.15)
        # The deepest point is where the ball is, and the gel is pressed *in* there (positive).
        iy, ix = np.unravel_index(np.argmax(got.height_mm), got.height_mm.shape)
        assert np.hypot(ix - circle.x, iy - circle.y) < 0.3 * circle.r
        sphere = fit_sphere(got.height_mm, SPEC.mm_per_px, (circle.x, circle.y), 0.7 * circle.r)
        assert sphere.radius_mm == pytest.approx(BALL_MM, rel=0.05)
        assert np.hypot(sphere.x_px - circle.x, sphere.y_px - circle.y) < 1.5
        # Contact area within 30% of the ball's true contact disc.
        assert got.contact_area_mm2 == pytest.approx(np.pi * (circle.r * SPEC.mm_per_px) ** 2, rel=0.3)


def test_flat_frame_reconstructs_flat(synthetic: Synthetic) -> None:
    rng = np.random.default_rng(99)
    blank = optics.render_background(SPEC, synthetic.unit, rng=rng)  # fresh noise, no press
    got = reconstruct(blank, synthetic.background, synthetic.calibration)
    assert float(np.abs(got.height_mm).max()) < 0.02
    assert got.contact_area_mm2 < 0.5


# --------------------------------------------------------------------------------------------
# Real GelSight presses (Taxim's calibration pack)


@pytest.fixture(scope="module")
def real() -> tuple[np.ndarray, list[np.ndarray], list[Circle]]:
    with open(REAL / "labels.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 49
    background = load_rgb(REAL / "background_f0.png", what="background", allow_grey=False)
    images = [load_rgb(REAL / r["png"], allow_grey=False) for r in rows]
    circles = [
        Circle(float(r["center_x_px"]), float(r["center_y_px"]), float(r["contact_radius_px"])) for r in rows
    ]
    assert background.shape == (120, 160, 3)
    return background, images, circles


@pytest.mark.slow
def test_real_presses_calibrate_and_reconstruct(real) -> None:
    background, images, circles = real
    cal = fit_calibration(
        list(zip(images[:35], circles[:35], strict=True)), background, REAL_BALL_MM, REAL_MM_PER_PX, epochs=30
    )
    rec = Reconstructor(cal, background)
    radii = []
    for image, c in zip(images[35:], circles[35:], strict=True):
        height = rec(image).height_mm
        assert height.max() > 0.5  # pressed in: positive depth
        # Fit over most of the labelled contact disc: the hand-labelled centres sit ~1.5 px
        # below the domes' apexes on average, and a narrow fit (0.7 r) amplifies the labels'
        # scatter to ~4.5 px for some training seeds.
        sphere = fit_sphere(height, REAL_MM_PER_PX, (c.x, c.y), 0.9 * c.r)
        assert np.hypot(sphere.x_px - c.x, sphere.y_px - c.y) < 4.0, (c, sphere)
        assert sphere.radius_mm == pytest.approx(REAL_BALL_MM, rel=0.30), (c, sphere)
        radii.append(sphere.radius_mm)
    assert statistics.median(radii) == pytest.approx(REAL_BALL_MM, rel=0.20)


def test_detect_contact_circle_on_real_presses(real) -> None:
    background, images, circles = real
    errors = []
    for image, c in zip(images, circles, strict=True):
        found = detect_contact_circle(image, background)
        errors.append(float(np.hypot(found.x - c.x, found.y - c.y)))
        assert 0.6 * c.r < found.r < 1.5 * c.r
    assert statistics.median(errors) < 3.0
    assert max(errors) < 6.0


# --------------------------------------------------------------------------------------------
# The calibration file and the errors


def test_save_load_round_trip(synthetic: Synthetic, tmp_path: Path) -> None:
    cal = synthetic.calibration
    path = tmp_path / "unit.safetensors"
    cal.save(path)
    assert not (tmp_path / "unit.safetensors.tmp").exists()
    loaded = Calibration.load(path)
    assert loaded.shape == cal.shape
    assert loaded.mm_per_px == cal.mm_per_px
    assert loaded.meta == cal.meta
    assert set(loaded.weights) == set(cal.weights)
    image = synthetic.test[0][0]
    diff = colour_difference(image, synthetic.background)
    for a, b in zip(cal.gradients(diff), loaded.gradients(diff), strict=True):
        assert np.array_equal(a, b)
    assert np.array_equal(
        reconstruct(image, synthetic.background, cal).height_mm,
        reconstruct(image, synthetic.background, loaded).height_mm,
    )


def test_a_press_is_integrated_over_its_own_box_as_over_the_whole_frame(synthetic: Synthetic) -> None:
    # The live depth view's speed (issue 51, 4): the surface is solved over the contact's box and
    # a margin of flat gel, not the frame. It reads the same press as the whole-frame solve does,
    # and the gel outside the box is at rest (exactly zero).
    from vitatouch.tactile.calibration import contact_region
    from vitatouch.tactile.poisson import integrate_gradients

    cal = synthetic.calibration
    rec = Reconstructor(cal, synthetic.background)
    for image, _, truth in synthetic.test:
        got = rec(image)
        diff = colour_difference(image, synthetic.background)
        support = cv2.dilate(contact_region(diff).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        gx, gy = cal.gradients(diff, support)
        whole = integrate_gradients(gx * cal.mm_per_px, gy * cal.mm_per_px)
        whole -= np.median(whole[~support])
        x, y, w, h = cv2.boundingRect(support.astype(np.uint8))
        box = np.zeros(support.shape, bool)
        box[max(0, y - 17) : y + h + 17, max(0, x - 17) : x + w + 17] = True  # 16, and 1 to make it even
        assert w * h < 0.5 * support.size and (got.height_mm[~box] == 0).all()
        assert float(np.abs(got.height_mm - whole).max()) < 0.1 * float(truth.max())
        assert got.max_depth_mm == pytest.approx(float(whole.max()), rel=0.05)


def test_gradients_outside_the_support_are_zero(synthetic: Synthetic) -> None:
    diff = colour_difference(synthetic.test[0][0], synthetic.background)
    where = np.zeros(SPEC.shape, bool)
    where[100:110, 50:60] = True
    gx, gy = synthetic.calibration.gradients(diff, where)
    assert (gx[~where] == 0).all() and (gy[~where] == 0).all()
    full_x, full_y = synthetic.calibration.gradients(diff)
    assert np.allclose(gx[where], full_x[where], atol=1e-6)
    assert np.allclose(gy[where], full_y[where], atol=1e-6)


def test_load_rejects_files_that_are_not_calibrations(tmp_path: Path) -> None:
    from safetensors.numpy import save_file

    other = tmp_path / "model.safetensors"
    save_file({"weight": np.zeros((3, 3), np.float32)}, str(other), metadata={"format": "pt"})
    with pytest.raises(CalibrationError, match="not a tactile calibration"):
        Calibration.load(other)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(CalibrationError, match="not a readable calibration"):
        Calibration.load(junk)
    with pytest.raises(CalibrationError, match="does not exist"):
        Calibration.load(tmp_path / "absent.safetensors")
    with pytest.raises(CalibrationError, match="is a folder"):
        Calibration.load(tmp_path)


def test_frame_of_another_size_than_the_calibration(synthetic: Synthetic) -> None:
    cal = synthetic.calibration
    small = np.zeros((120, 160, 3), np.float32)
    with pytest.raises(CalibrationError, match="160x120"):
        cal.gradients(small)
    # A background of the wrong size is caught when the reconstructor is built.
    with pytest.raises(ImageError, match="calibration"):
        Reconstructor(cal, np.zeros((120, 160, 3), np.uint8))


def test_background_of_another_size_than_the_image(synthetic: Synthetic) -> None:
    rec = Reconstructor(synthetic.calibration, synthetic.background)
    with pytest.raises(ImageError, match="same sensor settings"):
        rec(synthetic.test[0][0][:200, :300])
    with pytest.raises(ImageError, match="RGB"):
        rec(synthetic.test[0][0][..., 0])
    with pytest.raises(ImageError):
        detect_contact_circle(synthetic.test[0][0], synthetic.background[:, :-1])


def test_fewer_than_three_presses(synthetic: Synthetic) -> None:
    two = [(im, c) for im, c, _ in synthetic.train[:2]]
    with pytest.raises(CalibrationError, match="at least 3"):
        fit_calibration(two, synthetic.background, BALL_MM, SPEC.mm_per_px, epochs=1)
    three = [(im, c) for im, c, _ in synthetic.train[:3]]
    with pytest.raises(CalibrationError, match="positive"):
        fit_calibration(three, synthetic.background, 0.0, SPEC.mm_per_px, epochs=1)


def test_blank_press_has_no_contact_circle(synthetic: Synthetic) -> None:
    bg = synthetic.background
    with pytest.raises(CalibrationError, match="no contact"):
        detect_contact_circle(bg.copy(), bg)
    # A second empty frame with its own sensor noise is just as blank.
    again = optics.render_background(SPEC, synthetic.unit, rng=np.random.default_rng(7))
    with pytest.raises(CalibrationError):
        detect_contact_circle(again, bg)


def test_ball_gradients_match_the_imprint() -> None:
    circle = Circle(100.0, 80.0, 25.0)
    depth, gx, gy = ball_gradients((160, 200), circle, BALL_MM, SPEC.mm_per_px)
    ny, nx = np.gradient(depth, SPEC.mm_per_px)
    inner = np.hypot(*np.mgrid[0:160, 0:200][::-1] - np.array([100, 80])[:, None, None]) < 22
    assert np.allclose(gx[inner], nx[inner], atol=0.02)
    assert np.allclose(gy[inner], ny[inner], atol=0.02)
    a_mm = 25 * SPEC.mm_per_px
    assert depth.max() == pytest.approx(BALL_MM - np.sqrt(BALL_MM**2 - a_mm**2), rel=1e-3)
    assert gx[80, 110] < 0 < gx[80, 90]  # depth grows toward the centre


def test_fit_leaves_torch_threads_as_they_were(synthetic: Synthetic) -> None:
    import torch

    before = torch.get_num_threads()
    three = [(im, c) for im, c, _ in synthetic.train[:3]]
    cal = fit_calibration(three, synthetic.background, BALL_MM, SPEC.mm_per_px, epochs=1)
    assert torch.get_num_threads() == before
    assert cal.meta["epochs"] == 1 and set(cal.weights) == {f"{k}{i}" for k in "wb" for i in range(4)}
