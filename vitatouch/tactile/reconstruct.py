"""Tactile image + background -> gel heightmap in millimetres.

colour difference -> contact region -> gradients (calibrated MLP, only inside the contact region
and a small border, zero elsewhere as the SDKs do) -> Poisson integration (DCT) -> mm, with the
untouched gel at zero and positive values where the gel is pressed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vitatouch.tactile.calibration import (
    Calibration,
    check_pair,
    colour_difference,
    contact_region,
    has_markers,
    remove_markers,
)
from vitatouch.tactile.poisson import integrate_gradients


@dataclass(frozen=True)
class Reconstruction:
    """A reconstructed press.

    Attributes:
        height_mm: (H, W) float32, mm, positive where the gel is pressed in.
        contact_mask: (H, W) bool, where the object touches.
        gx: dz/dx (mm/mm) used for the integration.
        gy: dz/dy (mm/mm).
        mm_per_px: pixel size, for converting areas and plotting with a scale bar.
    """

    height_mm: np.ndarray
    contact_mask: np.ndarray
    gx: np.ndarray
    gy: np.ndarray
    mm_per_px: float

    @property
    def max_depth_mm(self) -> float:
        return float(self.height_mm.max()) if self.height_mm.size else 0.0

    @property
    def contact_area_mm2(self) -> float:
        return float(self.contact_mask.sum()) * self.mm_per_px**2


class Reconstructor:
    """Turns frames of one sensor unit into heightmaps; reuse it across a video stream.

    Args:
        calibration: the unit's fitted calibration.
        background: the unit's frame with nothing pressed (RGB uint8).
        threshold: contact threshold passed to :func:`contact_region` (default: automatic).
    """

    def __init__(
        self, calibration: Calibration, background: np.ndarray, *, threshold: float | None = None
    ) -> None:
        h, w = calibration.shape
        if background.shape[:2] != (h, w):
            from vitatouch.errors import ImageError

            raise ImageError(
                f"background is {background.shape[1]}x{background.shape[0]} but the calibration "
                f"was fitted on {w}x{h} frames"
            )
        self.calibration = calibration
        self.background = background
        self.threshold = threshold
        self._kernel = np.ones((7, 7), np.uint8)
        self._markers = has_markers(background)
        self._clean_background = remove_markers(background) if self._markers else background

    def __call__(self, image: np.ndarray) -> Reconstruction:
        """Reconstruct one frame (RGB uint8, same size as the background)."""
        check_pair(image, self.background)
        diff = colour_difference(
            image, self.background, clean_background=self._clean_background, markers=self._markers
        )  # (H, W, 3)
        contact = contact_region(diff, threshold=self.threshold)  # (H, W) bool
        support8 = cv2.dilate(contact.astype(np.uint8), self._kernel)
        support = support8 > 0
        gx, gy = self.calibration.gradients(diff, support)  # mm/mm
        p = self.calibration.mm_per_px
        height = np.zeros(support.shape, np.float32)
        x, y, w, h = cv2.boundingRect(support8)
        if w and h:
            # The gradients are zero outside the support, so the surface is integrated over the
            # support's box and a margin of flat gel around it (Neumann at the box's edge), not
            # the whole frame: a press's box is a fraction of the frame, and so is the cost.
            rows, cols = _span(y, h, support.shape[0]), _span(x, w, support.shape[1])
            box = integrate_gradients(gx[rows, cols] * p, gy[rows, cols] * p)  # mm, zero mean
            # The untouched gel at zero: the median height of the box outside the contact.
            outside = ~support[rows, cols]
            box -= np.median(box[outside]) if outside.any() else box.min()
            height[rows, cols] = box
        return Reconstruction(height, contact, gx, gy, p)


#: Flat gel kept around the support's box when integrating (pixels).
MARGIN_PX = 16


def _span(start: int, length: int, size: int) -> slice:
    """The support's extent along one axis with :data:`MARGIN_PX` each side, within the frame,
    and of even length where it can be (OpenCV's fast DCT takes even sizes only)."""
    lo, hi = max(0, start - MARGIN_PX), min(size, start + length + MARGIN_PX)
    if (hi - lo) % 2:
        if hi < size:
            hi += 1
        elif lo > 0:
            lo -= 1
    return slice(lo, hi)


def reconstruct(image: np.ndarray, background: np.ndarray, calibration: Calibration) -> Reconstruction:
    """One-off reconstruction; for streams build a :class:`Reconstructor` once."""
    return Reconstructor(calibration, background)(image)
