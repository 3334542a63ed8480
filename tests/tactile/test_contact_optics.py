"""Contact mechanics (press), image formation (render_tactile) and sensor specifications."""

from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from vitatouch.tactile import contact, optics
from vitatouch.tactile.specs import (
    DIGIT,
    GELSIGHT_MINI,
    SENSORS,
    SensorSpec,
    custom_sensor,
    get_sensor,
)

SPEC = GELSIGHT_MINI
CENTRE = (160.0, 120.0)
RADIUS_MM = 2.5


def ball(centre: tuple[float, float] = CENTRE, radius_mm: float = RADIUS_MM) -> np.ndarray:
    return contact.sphere_surface(SPEC.shape, centre, radius_mm, SPEC.mm_per_px)


def contact_radius_px(depth_mm: float, radius_mm: float = RADIUS_MM) -> float:
    return float(np.sqrt(radius_mm**2 - (radius_mm - depth_mm) ** 2) / SPEC.mm_per_px)


# --------------------------------------------------------------------------------------------
# press()


@pytest.mark.parametrize("depth", [0.2, 0.45, 0.8])
def test_hard_ball_by_depth_reproduces_ball_imprint(depth: float) -> None:
    got = contact.press(ball(), SPEC, depth_mm=depth)
    exact = contact.ball_imprint(SPEC.shape, CENTRE, RADIUS_MM, depth, SPEC.mm_per_px)
    assert got.deformation_mm.shape == SPEC.shape
    assert got.deformation_mm.dtype == np.float32
    err = np.abs(got.deformation_mm - exact)
    # The elastomer's smoothing (sigma ~1.4 px) rounds the rim's kink and a hair off the apex.
    assert float(np.sqrt(np.mean(err**2))) < 0.003
    assert err.max() < 0.05 * depth + 0.01
    assert abs(float(got.deformation_mm.max()) - depth) < 0.01
    assert got.approach_mm == pytest.approx(depth)
    assert np.array_equal(got.contact_mask, exact > 0)
    assert (got.deformation_mm >= 0).all()
    assert got.force_n > 0


def test_deeper_press_needs_more_force() -> None:
    forces = [contact.press(ball(), SPEC, depth_mm=d).force_n for d in (0.1, 0.2, 0.4, 0.8)]
    assert all(a < b for a, b in itertools.pairwise(forces))


def test_force_control_reaches_the_force() -> None:
    got = contact.press(ball(), SPEC, force_n=2.0)
    assert got.force_n == pytest.approx(2.0, rel=1e-6)
    by_depth = contact.press(ball(), SPEC, depth_mm=got.approach_mm)
    assert np.allclose(by_depth.deformation_mm, got.deformation_mm)


def test_soft_object_same_force_shallower_and_broader() -> None:
    hard = contact.press(ball(), SPEC, force_n=2.0, stiffness_ratio=1e4)
    soft = contact.press(ball(), SPEC, force_n=2.0, stiffness_ratio=0.5)
    assert soft.force_n == pytest.approx(hard.force_n, rel=1e-6)
    # The soft ball yields: it is pushed further in, the gel itself is pressed less.
    assert soft.approach_mm > hard.approach_mm
    assert soft.deformation_mm.max() < 0.8 * hard.deformation_mm.max()
    assert soft.contact_mask.sum() > 1.2 * hard.contact_mask.sum()
    # The gel takes only its share (k_obj / (k_gel + k_obj) = 1/3) of the soft contact's squeeze.
    assert soft.deformation_mm.max() < soft.approach_mm / 3 + 1e-3


def test_no_object_regions_stay_zero() -> None:
    # A flat part covering the left half of the frame; NaN (nothing there) on the right.
    surf = np.full(SPEC.shape, np.nan)
    surf[:, :160] = 0.0
    got = contact.press(surf, SPEC, depth_mm=0.3)
    assert (got.deformation_mm[:, 170:] == 0).all()
    assert not got.contact_mask[:, 160:].any()
    assert np.allclose(got.deformation_mm[:, :150], 0.3, atol=1e-4)
    # A ball's silhouette: outside it (NaN) nothing.
    pressed = contact.press(ball(), SPEC, depth_mm=0.5)
    outside = ~np.isfinite(ball())
    assert (pressed.deformation_mm[outside] == 0).all()


def test_all_nan_surface_is_an_empty_press() -> None:
    got = contact.press(np.full(SPEC.shape, np.nan), SPEC, force_n=1.0)
    assert (got.deformation_mm == 0).all() and not got.contact_mask.any()
    assert got.force_n == 0.0


def test_gel_bottoms_out_at_max_depth() -> None:
    got = contact.press(ball(), SPEC, depth_mm=2.0)
    assert float(got.deformation_mm.max()) == pytest.approx(SPEC.max_depth_mm)
    assert (got.deformation_mm <= SPEC.max_depth_mm + 1e-6).all()
    # A large flat area of the dome sits at the backing.
    assert (got.deformation_mm >= SPEC.max_depth_mm - 1e-6).sum() > 100
    digit = contact.press(
        contact.sphere_surface(DIGIT.shape, (120, 160), 2.0, DIGIT.mm_per_px), DIGIT, depth_mm=1.9
    )
    assert float(digit.deformation_mm.max()) == pytest.approx(DIGIT.max_depth_mm)


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"depth_mm": 0.2, "force_n": 1.0}, {"depth_mm": 0.2, "stiffness_ratio": 0.0}],
    ids=["neither", "both", "zero-stiffness"],
)
def test_press_rejects_bad_arguments(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        contact.press(ball(), SPEC, **kwargs)


# --------------------------------------------------------------------------------------------
# render_tactile()


def test_flat_gel_renders_as_the_background() -> None:
    unit = optics.Optics.random(np.random.default_rng(5))
    flat = optics.render_tactile(np.zeros(SPEC.shape), SPEC, unit, rng=np.random.default_rng(3))
    bg = optics.render_background(SPEC, unit, rng=np.random.default_rng(3))
    assert flat.dtype == np.uint8 and flat.shape == (*SPEC.shape, 3)
    assert np.array_equal(flat, bg)
    # The noise is real: another seed gives another frame.
    other = optics.render_background(SPEC, unit, rng=np.random.default_rng(4))
    assert not np.array_equal(other, bg)


@pytest.mark.parametrize("spec", [GELSIGHT_MINI, DIGIT], ids=lambda s: s.name)
def test_render_output_type_and_shape(spec: SensorSpec) -> None:
    img = optics.render_tactile(np.zeros(spec.shape), spec)
    assert img.dtype == np.uint8
    assert img.shape == (spec.height, spec.width, 3)


def test_pressed_ball_changes_colours_only_near_the_contact() -> None:
    depth = 0.4
    unit = optics.Optics()
    height = contact.press(ball(), SPEC, depth_mm=depth).deformation_mm
    img = optics.render_tactile(height, SPEC, unit, rng=np.random.default_rng(3))
    bg = optics.render_background(SPEC, unit, rng=np.random.default_rng(3))
    change = np.abs(img.astype(int) - bg.astype(int)).max(axis=2)
    yy, xx = np.mgrid[0 : SPEC.height, 0 : SPEC.width]
    r = np.hypot(xx - CENTRE[0], yy - CENTRE[1])
    a = contact_radius_px(depth)
    assert change[r < a].mean() > 20  # the dome's slopes shade the three lights differently
    assert change[r > a + 10].max() <= 1  # same noise, same pixels away from the contact
    # The colour change runs around the dome: each light brightens its own side.
    ring = (r > 0.5 * a) & (r < 0.9 * a)
    assert (change[ring] > 5).mean() > 0.9


def test_render_rejects_a_heightmap_of_the_wrong_shape() -> None:
    with pytest.raises(ValueError, match="heightmap"):
        optics.render_tactile(np.zeros((SPEC.width, SPEC.height)), SPEC)


def test_markers_off_has_no_dark_dots() -> None:
    unit = optics.Optics()
    with_dots = optics.render_background(SPEC, unit, markers=True)
    without = optics.render_background(SPEC, unit, markers=False)
    no_grid = optics.render_background(SPEC, unit.without_markers())
    lo_dots = float(with_dots.mean(axis=2).min())
    lo_plain = float(without.mean(axis=2).min())
    assert lo_plain > lo_dots + 40
    assert float(no_grid.mean(axis=2).min()) > lo_dots + 40
    # Off the dots the two frames agree (the same noise).
    mask = optics.marker_mask(SPEC, unit)
    assert np.array_equal(with_dots[mask == 0], without[mask == 0])
    assert 0.01 < (mask > 0.5).mean() < 0.2


def test_render_is_reproducible_by_default() -> None:
    height = contact.press(ball(), SPEC, depth_mm=0.3).deformation_mm
    assert np.array_equal(optics.render_tactile(height, SPEC), optics.render_tactile(height, SPEC))


def test_optics_validation() -> None:
    with pytest.raises(ValueError, match="three lights"):
        optics.Optics(lights=optics.Optics().lights[:2])
    with pytest.raises(ValueError, match="noise_std"):
        optics.Optics(noise_std=-1)


# --------------------------------------------------------------------------------------------
# SensorSpec


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("width", 4),
        ("height", 0),
        ("mm_per_px", 0.0),
        ("mm_per_px", -0.05),
        ("crop_fraction", 0.5),
        ("gel_thickness_mm", 0.0),
        ("max_depth_mm", -1.0),
        ("name", ""),
    ],
)
def test_sensor_spec_validation_names_the_field(field: str, value: object) -> None:
    fields = {"name": "lab", "width": 64, "height": 48, "mm_per_px": 0.05, field: value}
    with pytest.raises(ValueError, match=field):
        SensorSpec(**fields)


def test_sensor_spec_properties() -> None:
    assert GELSIGHT_MINI.shape == (240, 320)
    assert DIGIT.shape == (320, 240)
    w_mm, h_mm = GELSIGHT_MINI.field_of_view_mm
    assert w_mm == pytest.approx(320 * 0.0634) and h_mm == pytest.approx(240 * 0.0634)
    assert custom_sensor(width=64, height=48, mm_per_px=0.1).name == "custom"


def test_get_sensor_by_name() -> None:
    assert get_sensor("gelsight_mini") is GELSIGHT_MINI
    assert get_sensor("digit") is DIGIT
    assert set(SENSORS) == {"gelsight_mini", "digit"}


def test_get_sensor_from_a_json_spec_file(tmp_path: Path) -> None:
    spec = dataclasses.replace(GELSIGHT_MINI, name="lab_gelsight", width=400, height=300, mm_per_px=0.05)
    path = tmp_path / "lab.json"
    path.write_text(json.dumps(spec.to_dict()))
    loaded = get_sensor(str(path))
    assert loaded == spec
    assert isinstance(loaded.device_names, tuple)
    # A minimal spec: defaults fill the rest.
    (tmp_path / "min.json").write_text(
        json.dumps({"name": "tiny", "width": 64, "height": 48, "mm_per_px": 0.1})
    )
    tiny = get_sensor(str(tmp_path / "min.json"))
    assert tiny.shape == (48, 64) and tiny.markers is True


def test_get_sensor_rejects_unknown_names_and_bad_files(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown sensor 'gelsight_maxi'"):
        get_sensor("gelsight_maxi")
    with pytest.raises(ValueError, match="unknown sensor"):
        get_sensor(str(tmp_path / "absent.json"))
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid"):
        get_sensor(str(tmp_path / "broken.json"))
    (tmp_path / "extra.json").write_text(
        json.dumps({"name": "x", "width": 64, "height": 48, "mm_per_px": 0.1, "colour": "red"})
    )
    with pytest.raises(ValueError, match="colour"):
        get_sensor(str(tmp_path / "extra.json"))
    (tmp_path / "narrow.json").write_text(
        json.dumps({"name": "x", "width": 2, "height": 48, "mm_per_px": 0.1})
    )
    with pytest.raises(ValueError, match="width"):
        get_sensor(str(tmp_path / "narrow.json"))


def test_markers_move_outward_where_the_gel_is_pressed() -> None:
    from vitatouch.tactile.contact import ball_imprint
    from vitatouch.tactile.optics import Optics, render_tactile
    from vitatouch.tactile.specs import GELSIGHT_MINI

    unit = Optics(noise_std=0.0, marker_darkness=0.9)
    flat = render_tactile(np.zeros(GELSIGHT_MINI.shape), GELSIGHT_MINI, unit)
    press = ball_imprint(GELSIGHT_MINI.shape, (160, 120), 3.0, 1.0, GELSIGHT_MINI.mm_per_px)
    pressed = render_tactile(press, GELSIGHT_MINI, unit)
    no_move = render_tactile(press, GELSIGHT_MINI, Optics(noise_std=0.0, marker_darkness=0.0))
    # Compare the dot pattern (darkening relative to the dot-free render) on the slope.
    ring = (slice(120 - 12, 120 + 12), slice(160 + 20, 160 + 34))
    before = flat[ring].mean(axis=2) < flat[ring].mean() - 20
    after = (pressed[ring].astype(float) / np.maximum(no_move[ring], 1)).mean(axis=2) < 0.5
    assert before.any() and after.any()
    assert (before != after).mean() > 0.05  # dots shifted by a visible fraction of a pitch
