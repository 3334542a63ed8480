"""The ``tactile_frame`` head's feature: the touch difference read by the frozen encoder at the
sensor's own frame shape, the same in adaptation and at inspection."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from finetune.lora import encode_examples
from vitatouch.config import EncoderConfig
from vitatouch.encoders import ImageEncoder, frame_size, to_frame_tensor
from vitatouch.heads import HeadSet, LinearHead, touch_frame_features, touch_frame_pixels
from vitatouch.inference import Engine


@pytest.mark.parametrize(
    ("hw", "size", "expected"),
    [
        ((240, 320), 224, (320, 240)),  # a GelSight Mini frame: read as it is
        ((320, 240), 224, (240, 320)),  # a DIGIT frame, portrait: stays portrait
        ((2464, 3280), 224, (320, 240)),  # a full-resolution export: brought down, same aspect
        ((240, 320), 32, (48, 32)),  # the test preset's small encoder: in proportion
        ((10, 4000), 224, (320, 16)),  # a sliver: never under 16 px a side
    ],
)
def test_frame_size_keeps_the_frames_aspect(hw, size, expected):
    assert frame_size(*hw, image_size=size) == expected
    w, h = expected
    assert to_frame_tensor(np.zeros((*hw, 3), np.uint8), size).shape == (1, 3, h, w)


def _touch(hw: tuple[int, int], pressed: bool, shade: int = 120) -> tuple[np.ndarray, np.ndarray]:
    """A frame and its background: the gel's own shading (a gradient from ``shade``), and where
    ``pressed`` a bright groove across it."""
    ramp = np.linspace(0, 40, hw[1], dtype=np.float32)[None, :, None]
    background = np.broadcast_to(shade + ramp, (*hw, 3)).astype(np.uint8)
    frame = background.copy()
    if pressed:
        frame[hw[0] // 2 - 3 : hw[0] // 2 + 3, hw[1] // 4 : 3 * hw[1] // 4] = 230
    return frame, background


def test_touches_of_any_shape_batch_as_each_alone(test_model):
    touches = [_touch((240, 320), True), _touch((320, 240), True), _touch((240, 320), False)]
    batch = touch_frame_features(test_model, touches)
    assert batch.shape == (3, 2 * test_model.vision_encoder.out_dim)
    for i, touch in enumerate(touches):
        assert torch.allclose(batch[i], touch_frame_features(test_model, [touch])[0], atol=1e-5)
    # It reads the difference from the background: another gel's shading with nothing pressed
    # gives the same feature, a groove pressed in does not.
    other_gel = touch_frame_features(test_model, [_touch((240, 320), False, shade=60)])[0]
    assert torch.allclose(batch[2], other_gel, atol=1e-4)
    assert not torch.allclose(batch[0], batch[2], atol=1e-2)


def test_the_encoder_reads_the_frame_at_its_shape_and_a_square_only_encoder_its_square(test_model):
    frame, background = _touch((240, 320), True)
    # The test preset's 32 px encoder: the frame at 48x32, not squeezed into 32x32.
    assert touch_frame_pixels(test_model, frame, background).shape == (1, 3, 32, 48)
    # The convolutional encoders take any shape; a ViT (the paper preset's) only its square.
    assert ImageEncoder(EncoderConfig(kind="efficientnet_lite0", pretrained=False)).any_shape
    encoder = test_model.vision_encoder
    assert encoder.any_shape
    encoder.any_shape = False
    try:
        assert touch_frame_pixels(test_model, frame, background).shape == (1, 3, 32, 32)
        assert touch_frame_features(test_model, [(frame, background)]).shape == (1, 2 * encoder.out_dim)
    finally:
        encoder.any_shape = True


def test_inspection_reads_the_feature_the_adaptation_fitted_on(test_checkpoint):
    """An adapter whose fusion weighs ``tactile_frame``: the engine computes it for an inspected
    pair only when the adapter needs it, and it is what ``encode_examples`` gave the heads."""
    engine = Engine.load(test_checkpoint, default_adapter=False)
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)
    frame, background = _touch((320, 240), True)
    fitted = encode_examples(engine.model, [("p1", "Scratch", rgb, frame, background)])[0]
    assert "tactile_frame" in fitted.features

    ctx = engine.encode(rgb, frame, background=background)
    assert "tactile_frame" not in ctx.features  # not computed for an inspection that does not need it
    d = fitted.features["tactile_frame"].numel()
    head = LinearHead(torch.zeros(d), torch.ones(d), torch.randn(2, d), torch.zeros(2))
    engine.heads = HeadSet(["Normal", "Scratch"], {"tactile_frame": head}, {"tactile_frame": 1.0})
    try:
        assert engine.fusion_covers(ctx)
    finally:
        engine.heads = None
    assert torch.allclose(ctx.features["tactile_frame"], fitted.features["tactile_frame"], atol=1e-5)
    # A pair without touch has no such feature: the fusion does not cover it.
    engine.heads = HeadSet(["Normal", "Scratch"], {"tactile_frame": head}, {"tactile_frame": 1.0})
    try:
        assert not engine.fusion_covers(engine.encode(rgb, None))
        # No background given: both sides estimate it from the frame, the same way.
        estimated = encode_examples(engine.model, [("p2", "Scratch", rgb, frame)])[0]
        bare = engine.encode(rgb, frame)
        assert engine.fusion_covers(bare)
        assert torch.allclose(bare.features["tactile_frame"], estimated.features["tactile_frame"], atol=1e-5)
    finally:
        engine.heads = None
