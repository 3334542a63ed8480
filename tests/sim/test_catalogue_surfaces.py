"""The materials catalogue, surface textures and defects."""

from __future__ import annotations

import numpy as np
import pytest

from vitatouch.sim.defects import DEFECT_TYPES, LOCATIONS, relief, sample_defect
from vitatouch.sim.materials import CATALOGUE, HARDNESS, ROUGHNESS, TEXTURES, VOCABULARY
from vitatouch.sim.surfaces import spectral_noise, texture


def test_catalogue_covers_the_schema() -> None:
    assert len(CATALOGUE) >= 30
    assert len({m.name for m in CATALOGUE}) == len(CATALOGUE)
    assert {m.hardness for m in CATALOGUE} == set(HARDNESS)
    assert {m.roughness for m in CATALOGUE} == set(ROUGHNESS)
    categories = {m.category for m in CATALOGUE}
    for needed in (
        "metal",
        "plastic",
        "rubber",
        "foam",
        "wood",
        "fabric",
        "ceramic",
        "glass",
        "paper",
        "abrasive",
    ):
        assert needed in categories
    for m in CATALOGUE:
        assert len(set(m.descriptors)) == 5 and set(m.descriptors) <= set(VOCABULARY)


def test_colour_alone_does_not_name_the_hardness() -> None:
    # Dark parts exist among both hard and soft materials, as on a real line.
    def dark(m):
        return any(sum(c) < 200 for c in m.colours)

    assert any(dark(m) for m in CATALOGUE if m.hardness == "Hard")
    assert any(dark(m) for m in CATALOGUE if m.hardness == "Soft")


def test_material_validation_names_the_problem() -> None:
    from dataclasses import replace

    with pytest.raises(ValueError, match="vocabulary"):
        replace(CATALOGUE[0], descriptors=("metallic", "polished", "shiny!", "cold", "hard"))
    with pytest.raises(ValueError, match="hardness"):
        replace(CATALOGUE[0], hardness="Medium")


@pytest.mark.parametrize("kind", [t for t in TEXTURES if t != "none"])
def test_every_texture_has_relief_of_its_depth(kind: str) -> None:
    yy, xx = np.mgrid[0:120, 0:160] * 0.06
    h = texture(kind, xx, yy, pitch=0.8, depth=0.1, rng=np.random.default_rng(3))
    assert h.shape == xx.shape and np.isfinite(h).all()
    span = float(h.max() - h.min())
    assert 0.02 < span < 0.25, span
    again = texture(kind, xx, yy, pitch=0.8, depth=0.1, rng=np.random.default_rng(3))
    np.testing.assert_array_equal(h, again)


def test_texture_is_the_same_surface_on_two_grids() -> None:
    # The camera and the tactile sensor must see one object: sample a pebbled texture on a fine
    # grid and on a coarse grid over the same area; the coarse samples agree with the fine ones.
    fine_y, fine_x = np.mgrid[0:200, 0:200] * 0.05
    coarse_y, coarse_x = fine_y[::5, ::5], fine_x[::5, ::5]
    fine = texture("pebbled", fine_x, fine_y, 1.0, 0.1, np.random.default_rng(9))
    coarse = texture("pebbled", coarse_x, coarse_y, 1.0, 0.1, np.random.default_rng(9))
    np.testing.assert_allclose(fine[::5, ::5], coarse, atol=1e-12)


def test_unknown_texture_is_refused() -> None:
    x = np.zeros((4, 4))
    with pytest.raises(ValueError, match="unknown texture"):
        texture("velvet", x, x, 1.0, 0.1, np.random.default_rng(0))


def test_spectral_noise_has_the_requested_rms() -> None:
    h = spectral_noise((128, 128), 0.06, 0.01, 0.2, np.random.default_rng(0))
    assert h.std() == pytest.approx(0.01, rel=1e-6)
    # Longer correlation length: smoother surface (smaller slopes at the same RMS).
    smooth = spectral_noise((128, 128), 0.06, 0.01, 1.0, np.random.default_rng(0))
    assert np.abs(np.diff(smooth, axis=1)).mean() < np.abs(np.diff(h, axis=1)).mean()


@pytest.mark.parametrize("kind", DEFECT_TYPES)
@pytest.mark.parametrize("location", LOCATIONS)
def test_defects_carve_the_surface(kind: str, location: str) -> None:
    d = sample_defect(kind, location, np.random.default_rng(1))
    assert d.label == kind.capitalize() and d.site_label.endswith(location)
    yy, xx = (np.mgrid[0:240, 0:320] - [[[120]], [[160]]]) * 0.0634
    r = relief(d, xx, yy, 0.0, 0.0)
    assert np.isfinite(r).all()
    if kind == "burr":
        assert r.max() > 0.5 * d.depth_mm and r.min() >= 0
    else:
        assert r.min() < -0.3 * d.depth_mm and r.max() <= 0
    # Confined near its centre: the far corner of a 20 mm frame is untouched.
    assert np.abs(r[:20, :20]).max() < 1e-6 or kind in {"scratch", "crack"}


def test_unknown_defect_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown defect type"):
        sample_defect("bubble", "centre", np.random.default_rng(0))
    with pytest.raises(ValueError, match="unknown defect location"):
        sample_defect("dent", "corner", np.random.default_rng(0))
