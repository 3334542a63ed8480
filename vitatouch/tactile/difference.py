"""What the model's tactile encoder sees: the press against the sensor's own flat gel.

A vision-based tactile frame is mostly the gel's illumination: an LED colour gradient, vignetting
and printed marker dots, different for every sensor unit. The contact (a texture, a scratch of a
tenth of a millimetre, a dent) is a small change on top of it. An ImageNet encoder fed the raw
frame spends its features on the gradient. Fed the difference from the flat-gel background
(markers filled in, amplified about a mid-grey), it sees the contact: on VitaSim, a linear probe
of frozen EfficientNet-Lite0 features on held-out objects reads hardness at 0.77 instead of 0.68
balanced accuracy, roughness at 0.78 instead of 0.75, material at 0.27 instead of 0.20 and defect
presence at 0.66 instead of 0.55.

The background is the frame the station captures with nothing pressed (the sensor panel's
*Capture background*, a dataset's ``tactile_background``). Without one it is estimated from the
frame itself (:func:`estimate_background`), which keeps fine contact detail but takes part of a
press wider than the estimate's window for background; training shows the model such estimates
too, so a pair uploaded without its background is still read sensibly.
"""

from __future__ import annotations

import cv2
import numpy as np

from vitatouch.tactile.calibration import colour_difference, remove_markers

#: Gain on the colour difference before it is centred on mid-grey: contact signals are a few
#: grey levels; three times that uses the encoder's input range without clipping a press.
GAIN = 3.0


#: Median grey levels by which a touch may differ from its background over the whole gel before
#: the background is taken for another sensor's or another set-up's. A frame at rest of the same
#: sensor differs by a few where nothing presses, most of the gel under any press: on 194 real
#: GelSight Mini presses (PhysiCLeAR) at most 5 from their own frames at rest and 18 from another
#: session's; a simulated GelSight Mini's frame at rest is 50 to 76 from real frames (measured
#: 2026-12-25, docs/tactile.md#the-background).
REST_MISMATCH = 25.0


def rest_mismatch(image: np.ndarray, background: np.ndarray) -> float:
    """The median over the frame of how far ``image`` is from ``background`` (grey levels, the
    mean over colours; the background resized to the image): a few for a frame at rest of the
    same sensor, tens for another sensor's (:data:`REST_MISMATCH`)."""
    if background.shape[:2] != image.shape[:2]:
        background = cv2.resize(background, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_AREA)
    change = np.abs(image.astype(np.float32) - background.astype(np.float32)).mean(axis=2)
    return float(np.median(change))


def estimate_background(image: np.ndarray) -> np.ndarray:
    """An estimate of the flat-gel frame (uint8 RGB, no marker dots) from a frame with a press.

    Only approximate: the flat gel's colour varies slowly across the frame (LED falloff,
    vignetting), so a wide median of the marker-free frame keeps that and drops a press that
    covers less than about half the window (1/8 of the frame's short side). A press wider than
    that, or a gentle slope across the whole frame, is partly taken for background, and the
    estimate has no marker dots, so pass it only with a marker-free frame
    (:func:`vitatouch.tactile.calibration.remove_markers`).
    """
    clean = remove_markers(image)
    h, w = clean.shape[:2]
    # A quarter-size frame makes a wide median affordable (medianBlur takes uint8 up to 255 px).
    small = cv2.resize(clean, (max(w // 4, 1), max(h // 4, 1)), interpolation=cv2.INTER_AREA)
    small = np.clip(np.rint(small), 0, 255).astype(np.uint8)
    k = min(max(min(small.shape[:2]) // 2, 3) | 1, 255)
    med = cv2.medianBlur(small, k).astype(np.float32)
    med = cv2.GaussianBlur(med, (0, 0), k / 4)
    full = cv2.resize(med, (w, h), interpolation=cv2.INTER_LINEAR)
    return np.clip(np.rint(full), 0, 255).astype(np.uint8)


def difference_image(
    frame: np.ndarray, background: np.ndarray | None = None, gain: float = GAIN
) -> np.ndarray:
    """The encoder's input: ``(frame - background) * gain + 128``, markers filled, uint8 RGB.

    Args:
        frame: the tactile frame (H, W, 3) uint8.
        background: the same sensor's frame with nothing pressed; resized to the frame if its
            size differs; ``None`` estimates it from the frame (:func:`estimate_background`).
    """
    if background is None:
        bg = estimate_background(frame).astype(np.float32)
    else:
        if background.shape[:2] != frame.shape[:2]:
            background = cv2.resize(
                background, (frame.shape[1], frame.shape[0]), interpolation=cv2.INTER_AREA
            )
        bg = remove_markers(background)
    diff = colour_difference(frame, background, clean_background=bg) * np.float32(255.0 * gain) + 128.0
    return np.clip(np.rint(diff), 0, 255).astype(np.uint8)
