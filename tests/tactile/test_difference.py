"""The tactile encoder's input: a press against its sensor's flat gel, on real GelSight frames."""

import csv
import json

import numpy as np
import pytest

from tests.realdata import TAXIM
from vitatouch.config import EncoderConfig, VitaTouchConfig, preset
from vitatouch.data import load_pairs, load_uint8
from vitatouch.imageio import load_rgb
from vitatouch.tactile.difference import difference_image, estimate_background

REAL = TAXIM


def _presses():
    with open(REAL / "labels.csv", newline="") as f:
        return list(csv.DictReader(f))


def _contrast(diff: np.ndarray, row: dict) -> float:
    """Mean deviation from mid-grey inside the labelled contact over that outside it."""
    h, w = diff.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    r = float(row["contact_radius_px"])
    d = np.hypot(xx - float(row["center_x_px"]), yy - float(row["center_y_px"]))
    dev = np.abs(diff.astype(np.float32) - 128).mean(axis=2)
    return float(dev[d < r].mean() / (dev[d > 2 * r].mean() + 1e-3))


@pytest.mark.parametrize("row", _presses()[:4], ids=lambda r: r["png"])
def test_a_real_press_stands_out_of_the_flat_gel(row):
    frame = load_rgb(REAL / row["png"])
    background = load_rgb(REAL / "background_f0.png")
    diff = difference_image(frame, background)
    assert diff.shape == frame.shape and diff.dtype == np.uint8
    # Against the real background the press is several times the gel's residual (measured: 4.9
    # to 7.6 on these frames); the raw frame about its mean has no such contrast (1.9 to 2.3:
    # its LED gradient is everywhere).
    assert _contrast(diff, row) > 4.0
    raw = np.clip(frame.astype(np.float32) - frame.mean(axis=(0, 1)) + 128, 0, 255).astype(np.uint8)
    assert _contrast(raw, row) < 3.0
    # The capture's lighting drifts a little from its background's: a few grey levels at gain 3.
    assert abs(float(np.median(diff)) - 128) < 12
    # Without a background, the estimate from the frame still shows the press (5.3 to 6.3).
    assert _contrast(difference_image(frame, None), row) > 4.0


def test_the_flat_gel_against_itself_is_mid_grey_at_any_size():
    background = load_rgb(REAL / "background_f0.png")
    flat = difference_image(background, background)
    assert np.abs(flat.astype(int) - 128).max() <= 1
    # A background captured at another resolution is resized to the frame.
    small = background[::2, ::2]
    assert abs(float(np.median(difference_image(background, small))) - 128) < 3
    est = estimate_background(background)
    assert est.shape == background.shape and est.dtype == np.uint8


def test_the_input_is_part_of_the_config():
    assert preset("default").tactile.input == "difference"
    assert preset("default").vision.input == "image"
    with pytest.raises(ValueError, match="input must be one of"):
        EncoderConfig(input="edges")
    with pytest.raises(ValueError, match=r"vision\.input must be 'image'"):
        VitaTouchConfig(vision=EncoderConfig(input="difference"))
    # A config.json written before the field existed reads as the raw frame.
    old = VitaTouchConfig().to_dict()
    del old["tactile"]["input"]
    assert VitaTouchConfig.from_dict(old).tactile.input == "image"


def test_the_model_prepares_touch_as_its_config_says(test_model):
    frame = load_rgb(REAL / "press_00.png")
    background = load_rgb(REAL / "background_f0.png")
    assert test_model.cfg.tactile.input == "difference"
    assert np.array_equal(test_model.tactile_input(frame, background), difference_image(frame, background))
    raw = type(test_model).tactile_input.__get__(_Raw())
    assert raw(frame, background) is frame


class _Raw:
    class cfg:
        tactile = EncoderConfig(kind="tiny_cnn", pretrained=False, image_size=32)


def test_datasets_carry_each_pair_s_background(tiny_data):
    pairs = load_pairs(tiny_data)
    rows = [json.loads(line) for line in open(tiny_data / "annotations.jsonl")]
    assert all(p.tactile_background is not None and p.tactile_background.is_file() for p in pairs)
    assert {str(p.tactile_background.relative_to(tiny_data)) for p in pairs} == {
        r["tactile_background"] for r in rows
    }
    pair = pairs[0]
    frame = load_rgb(pair.tactile)
    bg = load_rgb(pair.tactile_background)
    seen = []

    def prepare(f, b):
        seen.append(b is not None)
        return difference_image(f, b)

    own, present = load_uint8([pair], "tactile", 32, prepare=prepare)
    est, _ = load_uint8([pair], "tactile", 32, prepare=prepare, own_background=False)
    assert seen == [True, False] and bool(present[0])
    import cv2

    want = cv2.resize(difference_image(frame, bg), (32, 32), interpolation=cv2.INTER_AREA)
    assert np.array_equal(own[0].numpy(), want)
    assert not np.array_equal(own[0].numpy(), est[0].numpy())
