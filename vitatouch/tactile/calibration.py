"""Calibration from ball presses, as the GelSight SDKs do it.

Press a ball of known radius into the gel at several places. In each frame the contact circle is
found (automatically, or given by hand); inside it the ball's geometry gives the true surface
gradients at every pixel, outside it the gel is flat. A small MLP learns the map from
(colour change from background, x, y) to the two gradients (5 -> 32 -> 32 -> 32 -> 2, L1 loss),
the model of the makers' current SDKs. It is stored as safetensors with its metadata.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vitatouch.errors import CalibrationError, ImageError
from vitatouch.files import atomic_path

FORMAT_VERSION = 1


@dataclass(frozen=True)
class Circle:
    """A contact circle in image pixels."""

    x: float
    y: float
    r: float


# --------------------------------------------------------------------------------------------
# Image preparation shared by calibration and reconstruction


def check_pair(image: np.ndarray, background: np.ndarray) -> None:
    """Raise :class:`ImageError` unless image and background are RGB frames of one size."""
    for what, arr in (("tactile image", image), ("background", background)):
        if arr.ndim != 3 or arr.shape[2] != 3:
            raise ImageError(f"{what} must be an RGB image, got an array of shape {arr.shape}")
    if image.shape != background.shape:
        raise ImageError(
            f"background is {background.shape[1]}x{background.shape[0]} but the tactile image is "
            f"{image.shape[1]}x{image.shape[0]}; capture both with the same sensor settings"
        )


def remove_markers(image: np.ndarray) -> np.ndarray:
    """Fill printed marker dots from their surroundings (normalised convolution), float32 RGB.

    Markers are small dark blobs; where pressed they move, so without this step they would read as
    colour change. Pixels much darker than a wide local average are treated as marker and
    re-estimated from the non-marker pixels around them.
    """
    img = np.ascontiguousarray(image, dtype=np.float32)
    dots = _marker_pixels(img)
    if not dots.any():
        return img
    dots = cv2.dilate(dots.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    # The local average of the non-marker pixels, computed only where it is used. OpenCV's box
    # filters and per-pixel transforms, not NumPy reductions over the channel axis, which cost
    # a millisecond each on a 320x240 frame (the live depth view runs this on every frame).
    marks = dots.astype(np.float32)
    keep = (~dots).astype(np.float32)
    masked = cv2.multiply(img, cv2.merge([keep, keep, keep]))  # the frame with its markers at 0
    den = np.maximum(cv2.blur(keep, (7, 7)), np.float32(1e-3))
    filled = cv2.divide(cv2.blur(masked, (7, 7)), cv2.merge([den, den, den]))
    return cv2.add(masked, cv2.multiply(filled, cv2.merge([marks, marks, marks])))


#: A per-pixel transform that sums the three colour channels (cv2.transform).
_CHANNEL_SUM = np.ones((1, 3), np.float32)


def _marker_pixels(img: np.ndarray) -> np.ndarray:
    # The channels' mean as NumPy's mean gives it (the sum, then divided by 3), so which pixels
    # are markers does not move with the speed-up.
    grey = cv2.transform(np.ascontiguousarray(img, dtype=np.float32), _CHANNEL_SUM)
    grey /= np.float32(3.0)
    return grey < cv2.blur(grey, (15, 15)) - 18.0


def has_markers(background: np.ndarray) -> bool:
    """Whether a sensor's flat-gel frame shows printed marker dots (GelSight Mini: yes; DIGIT:
    no). Decided once per background, so unmarked gels skip marker removal on every frame."""
    return bool(_marker_pixels(background.astype(np.float32)).mean() > 0.002)


def colour_difference(
    image: np.ndarray,
    background: np.ndarray,
    *,
    clean_background: np.ndarray | None = None,
    markers: bool = True,
) -> np.ndarray:
    """(image - background) / 255 after marker removal, float32 (H, W, 3).

    ``clean_background`` is ``remove_markers(background)`` when the caller already has it (a
    stream of frames against one background); ``markers=False`` skips the removal (a gel
    without dots).
    """
    if not markers:
        return (image.astype(np.float32) - background.astype(np.float32)) * np.float32(1 / 255.0)
    bg = remove_markers(background) if clean_background is None else clean_background
    return (remove_markers(image) - bg) * np.float32(1 / 255.0)


def contact_region(diff: np.ndarray, *, threshold: float | None = None) -> np.ndarray:
    """Where the gel is touched: colour distance above the noise, cleaned by morphology.

    Args:
        diff: output of :func:`colour_difference`.
        threshold: colour distance (0..1 units, L2 over channels) above which a pixel is contact;
            default: from the frame's own noise (median + 6 MAD), at least 0.06.

    Returns:
        bool mask (H, W), holes filled (a ball's flat top changes colour little).
    """
    diff = np.ascontiguousarray(diff, dtype=np.float32)
    dist = cv2.GaussianBlur(cv2.sqrt(cv2.transform(diff * diff, _CHANNEL_SUM)), (0, 0), 1.5)
    if threshold is None:
        # Noise level from a sparse sample: the contact is a minority of the frame, so the median
        # and MAD describe the untouched gel; a fraction of the pixels is plenty and much cheaper.
        sample = dist[::3, ::3].ravel()
        med = float(np.median(sample))
        mad = float(np.median(np.abs(sample - med))) + 1e-6
        threshold = max(med + 6 * 1.4826 * mad, 0.06)
    mask = (dist > threshold).astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, k)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    # Fill holes by drawing each blob's outer outline filled (several times faster than
    # scipy's binary_fill_holes on a 320x240 frame).
    outlines, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(mask, outlines, -1, 1, thickness=cv2.FILLED)
    return mask > 0


def detect_contact_circle(image: np.ndarray, background: np.ndarray, *, min_radius_px: float = 4.0) -> Circle:
    """Find a ball's contact circle: the largest contact blob, with a least-squares circle fit.

    Raises:
        CalibrationError: no blob large enough (nothing pressed, or the wrong background).
    """
    check_pair(image, background)
    diff = colour_difference(image, background)
    mask = contact_region(diff)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        raise CalibrationError("no contact found in the press image")
    # A ball's imprint can split in two: along one direction the lights barely change colour, so
    # a band across the dome may read as "no contact". Merge the large blobs next to the largest
    # one and take their convex hull.
    areas = [cv2.contourArea(c) for c in contours]
    best = contours[int(np.argmax(areas))]
    (bx, by), br = cv2.minEnclosingCircle(best)
    parts = [
        c
        for c, area in zip(contours, areas, strict=True)
        if area >= 0.2 * max(areas)
        and np.hypot(*(cv2.minEnclosingCircle(c)[0] - np.array([bx, by]))) < 2.5 * br
    ]
    hull = cv2.convexHull(np.concatenate(parts))
    filled = np.zeros(mask.shape, np.uint8)
    cv2.fillConvexPoly(filled, hull, 1)
    outline, _ = cv2.findContours(filled, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = max(outline, key=cv2.contourArea)[:, 0, :].astype(np.float64)
    if len(pts) < 8:
        raise CalibrationError("the contact region is too small to fit a circle")
    # Kasa fit: x^2 + y^2 + D x + E y + F = 0, linear least squares.
    a = np.column_stack([pts[:, 0], pts[:, 1], np.ones(len(pts))])
    b = -(pts[:, 0] ** 2 + pts[:, 1] ** 2)
    (d, e, f), *_ = np.linalg.lstsq(a, b, rcond=None)
    cx, cy = -d / 2, -e / 2
    r = float(np.sqrt(max(cx**2 + cy**2 - f, 0.0)))
    r = _refine_radius(np.linalg.norm(diff, axis=2), cx, cy, r)
    if r < min_radius_px:
        raise CalibrationError(f"the contact circle found is only {r:.1f} px across")
    return Circle(float(cx), float(cy), r)


def _refine_radius(dist: np.ndarray, cx: float, cy: float, r0: float) -> float:
    """Move the rim to where the radial colour-change profile falls to half its peak.

    The blob's outline lies outside the true contact: the elastomer spreads the indentation a
    little beyond the rim and the detection blurs it further. A ball's colour change peaks just
    inside the rim (the slope is steepest there) and falls off past it, so the half-peak crossing
    beyond the peak marks the rim. On rendered presses this lands within about a pixel of the
    true contact radius; on the shared real presses it is ~2 px larger than the hand labels.
    """
    h, w = dist.shape
    yy, xx = np.mgrid[0:h, 0:w]
    rr = np.hypot(xx - cx, yy - cy)
    step = 0.5
    bins = np.arange(0.3 * r0, 1.4 * r0 + step, step)
    idx = np.digitize(rr.ravel(), bins)
    sums = np.bincount(idx, weights=dist.ravel(), minlength=len(bins) + 1)[1 : len(bins)]
    counts = np.bincount(idx, minlength=len(bins) + 1)[1 : len(bins)]
    valid = counts > 0
    if valid.sum() < 4:
        return r0
    centres = (bins[:-1] + step / 2)[valid]
    profile = sums[valid] / counts[valid]
    peak = int(np.argmax(profile))
    floor = float(profile[-1])
    half = floor + 0.5 * (profile[peak] - floor)
    beyond = np.nonzero(profile[peak:] < half)[0]
    if not len(beyond):
        return r0
    j = peak + beyond[0]
    # Linear interpolation between the two bins around the crossing.
    p0, p1 = profile[j - 1], profile[j]
    t = (p0 - half) / (p0 - p1) if p0 != p1 else 0.0
    return float(centres[j - 1] + t * (centres[j] - centres[j - 1]))


# --------------------------------------------------------------------------------------------
# Ground truth of a ball press


def ball_gradients(
    shape: tuple[int, int], circle: Circle, ball_radius_mm: float, mm_per_px: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indentation (mm) and its gradients (mm/mm) of a ball pressed to a given contact circle.

    The indentation is ``sqrt(R^2 - rho^2) - sqrt(R^2 - a^2)`` inside the contact radius ``a``.
    A contact radius at or beyond the ball's radius is clipped just inside it (the slope would be
    infinite at the rim); training pixels are taken well inside the rim anyway.
    """
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    x = (xx - circle.x) * mm_per_px
    y = (yy - circle.y) * mm_per_px
    rho2 = x**2 + y**2
    big_r = ball_radius_mm
    a = min(circle.r * mm_per_px, 0.97 * big_r)
    inside = rho2 < a**2
    root = np.sqrt(np.clip(big_r**2 - rho2, (big_r**2 - a**2), None))
    depth = np.where(inside, root - np.sqrt(big_r**2 - a**2), 0.0)
    gx = np.where(inside, -x / root, 0.0)
    gy = np.where(inside, -y / root, 0.0)
    # Depth grows toward the centre, so its gradient points inward (negative where x > 0).
    return depth, gx, gy


# --------------------------------------------------------------------------------------------
# The model


def _features(diff: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    h, w = diff.shape[:2]
    u = xs.astype(np.float32) / max(w - 1, 1) * 2 - 1
    v = ys.astype(np.float32) / max(h - 1, 1) * 2 - 1
    return np.column_stack([diff[ys, xs], u, v]).astype(np.float32)


@dataclass
class Calibration:
    """A fitted colour-to-gradient model for one sensor unit.

    Attributes:
        shape: (H, W) of the frames it was fitted on.
        mm_per_px: pixel size on the gel.
        weights: MLP layers as ``w0, b0, w1, b1, ...`` (NumPy, float32).
        meta: how it was made (ball radius, presses used, fit error).
    """

    shape: tuple[int, int]
    mm_per_px: float
    weights: dict[str, np.ndarray]
    meta: dict = field(default_factory=dict)

    def _layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        n = len(self.weights) // 2
        return [(self.weights[f"w{i}"], self.weights[f"b{i}"]) for i in range(n)]

    def predict(self, feats: np.ndarray) -> np.ndarray:
        """Gradients (N, 2) = (dz/dx, dz/dy) in mm/mm for feature rows (N, 5)."""
        x = feats
        layers = self._layers()
        for i, (w, b) in enumerate(layers):
            x = x @ w + b
            if i < len(layers) - 1:
                np.maximum(x, 0, out=x)
        return x

    def gradients(self, diff: np.ndarray, where: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Gradient fields (H, W) from a colour difference; zero outside ``where``."""
        h, w = diff.shape[:2]
        if (h, w) != tuple(self.shape):
            raise CalibrationError(
                f"the image is {w}x{h} but this calibration was fitted on "
                f"{self.shape[1]}x{self.shape[0]} frames; resize it or recalibrate"
            )
        gx = np.zeros((h, w), np.float32)
        gy = np.zeros((h, w), np.float32)
        if where is None:
            ys, xs = np.mgrid[0:h, 0:w].reshape(2, -1)
        else:  # np.nonzero on a 2-D mask costs ten times the flat one
            ys, xs = np.divmod(np.flatnonzero(where), w)
        if len(ys):
            g = self.predict(_features(diff, ys, xs))
            gx[ys, xs] = g[:, 0]
            gy[ys, xs] = g[:, 1]
        return gx, gy

    def save(self, path: str | os.PathLike) -> None:
        """Write the calibration as a safetensors file (weights + JSON metadata), atomically."""
        from safetensors.numpy import save_file

        path = Path(path)
        meta = {
            "format": "vitatouch-calibration",
            "version": str(FORMAT_VERSION),
            "shape": json.dumps(list(self.shape)),
            "mm_per_px": repr(self.mm_per_px),
            "meta": json.dumps(self.meta),
        }
        try:
            weights = {k: np.ascontiguousarray(v) for k, v in self.weights.items()}
            with atomic_path(path) as tmp:
                save_file(weights, str(tmp), metadata=meta)
        except Exception as exc:  # safetensors reports I/O failures with its own error type
            raise CalibrationError(f"cannot write calibration {path} ({exc})") from None

    @classmethod
    def load(cls, path: str | os.PathLike) -> Calibration:
        """Read a calibration written by :meth:`save`.

        Raises:
            CalibrationError: missing, not a calibration, or damaged.
        """
        from safetensors import safe_open

        path = Path(path)
        if path.is_dir():
            raise CalibrationError(f"calibration {path} is a folder, not a file")
        if not path.is_file():
            raise CalibrationError(f"calibration {path} does not exist")
        try:
            with safe_open(str(path), framework="numpy") as f:
                meta = f.metadata() or {}
                weights = {k: f.get_tensor(k) for k in f.keys()}
        except Exception as exc:  # safetensors raises its own error types for damaged files
            raise CalibrationError(f"{path} is not a readable calibration file ({exc})") from None
        if meta.get("format") != "vitatouch-calibration":
            raise CalibrationError(f"{path} is a safetensors file but not a tactile calibration")
        try:
            return cls(
                tuple(json.loads(meta["shape"])),
                float(meta["mm_per_px"]),
                weights,
                json.loads(meta.get("meta", "{}")),
            )
        except (KeyError, ValueError, TypeError) as exc:
            raise CalibrationError(f"calibration {path} is damaged ({exc})") from None


def training_pixels(
    image: np.ndarray,
    background: np.ndarray,
    circle: Circle,
    ball_radius_mm: float,
    mm_per_px: float,
    *,
    shrink_px: float = 2.0,
    margin_px: float = 4.0,
    rng: np.random.Generator | None = None,
    n_flat: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Feature rows and target gradients from one ball press.

    Pixels well inside the contact circle (``shrink_px`` from the rim, where the labelled circle is
    least certain) carry the ball's gradients; pixels beyond ``margin_px`` outside it carry zero
    (flat gel), subsampled to as many as the contact pixels.
    """
    check_pair(image, background)
    rng = rng or np.random.default_rng(0)
    diff = colour_difference(image, background)
    h, w = diff.shape[:2]
    _, gx, gy = ball_gradients((h, w), circle, ball_radius_mm, mm_per_px)
    yy, xx = np.mgrid[0:h, 0:w]
    dist = np.hypot(xx - circle.x, yy - circle.y)
    # ball_gradients clips a contact radius at or past the ball's own radius; pixels beyond the
    # clipped radius have no valid target (they would read as flat), so leave them out too.
    r_valid = 0.97 * ball_radius_mm / mm_per_px
    inner = dist < min(circle.r - shrink_px, r_valid)
    outer = dist > circle.r + margin_px
    ys_in, xs_in = np.nonzero(inner)
    ys_out, xs_out = np.nonzero(outer)
    n_flat = len(ys_in) if n_flat is None else n_flat
    pick = rng.choice(len(ys_out), size=min(n_flat, len(ys_out)), replace=False)
    ys = np.concatenate([ys_in, ys_out[pick]])
    xs = np.concatenate([xs_in, xs_out[pick]])
    targets = np.column_stack([gx[ys, xs], gy[ys, xs]]).astype(np.float32)
    return _features(diff, ys, xs), targets


def fit_calibration(
    presses: list[tuple[np.ndarray, Circle]],
    background: np.ndarray,
    ball_radius_mm: float,
    mm_per_px: float,
    *,
    epochs: int = 200,
    hidden: int = 32,
    seed: int = 0,
    shrink_px: float = 2.0,
    progress: bool = False,
) -> Calibration:
    """Fit the colour-to-gradient MLP on ball presses.

    Args:
        presses: (image, contact circle) per press; images RGB uint8 like ``background``.
        background: the frame with nothing pressed.
        ball_radius_mm: radius of the ball used.
        mm_per_px: pixel size on the gel.
        epochs: passes over the training pixels (the SDKs use ~200).
        hidden: width of the three hidden layers.
        seed: for reproducible fits.
        shrink_px: margin inside each circle's rim left out of training.
        progress: print one line per 20 epochs.

    Returns:
        The fitted :class:`Calibration`; ``meta["train_l1"]`` holds its final L1 error.
    """
    import torch

    if len(presses) < 3:
        raise CalibrationError(f"calibration needs at least 3 ball presses, got {len(presses)}")
    if not (np.isfinite(ball_radius_mm) and ball_radius_mm > 0 and np.isfinite(mm_per_px) and mm_per_px > 0):
        raise CalibrationError("ball radius and mm per pixel must be positive numbers")
    if epochs < 1:
        raise CalibrationError(f"epochs must be at least 1, got {epochs}")
    h, w = background.shape[:2]
    for _, c in presses:
        if not (np.isfinite([c.x, c.y, c.r]).all() and c.r > 0 and 0 <= c.x < w and 0 <= c.y < h):
            raise CalibrationError(
                f"contact circle (x={c.x}, y={c.y}, r={c.r}) is not a circle inside the {w}x{h} frame"
            )
    rng = np.random.default_rng(seed)
    feats, targets = [], []
    for image, circle in presses:
        f, t = training_pixels(
            image, background, circle, ball_radius_mm, mm_per_px, shrink_px=shrink_px, rng=rng
        )
        feats.append(f)
        targets.append(t)
    x = torch.from_numpy(np.concatenate(feats))
    y = torch.from_numpy(np.concatenate(targets))
    # The MLP is tiny (5-32-32-32-2 on 1024-row batches): splitting its matmuls across threads
    # costs more in synchronisation than it gains (about 3x slower on two idle cores, 10x and
    # worse when the cores are busy with other work), so train on one thread.
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(seed)
        net = torch.nn.Sequential(
            torch.nn.Linear(5, hidden),
            torch.nn.ReLU(),
            torch.nn.Linear(hidden, hidden),
            torch.nn.ReLU(),
            torch.nn.Linear(hidden, hidden),
            torch.nn.ReLU(),
            torch.nn.Linear(hidden, 2),
        )
        opt = torch.optim.Adam(net.parameters(), lr=2e-3)
        batch = 1024
        steps_per_epoch = max(1, (len(x) + batch - 1) // batch)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs * steps_per_epoch)
        gen = torch.Generator().manual_seed(seed)
        loss = torch.tensor(0.0)
        for epoch in range(epochs):
            perm = torch.randperm(len(x), generator=gen)
            total = 0.0
            for i in range(steps_per_epoch):
                idx = perm[i * batch : (i + 1) * batch]
                loss = torch.nn.functional.l1_loss(net(x[idx]), y[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
                sched.step()
                total += float(loss.detach()) * len(idx)
            if progress and (epoch + 1) % 20 == 0:
                print(f"calibrate: epoch {epoch + 1}/{epochs}  L1 {total / len(x):.4f}", flush=True)
        with torch.no_grad():
            train_l1 = float(torch.nn.functional.l1_loss(net(x), y))
    finally:
        torch.set_num_threads(prev_threads)
    if not np.isfinite(train_l1):
        raise CalibrationError("the fit diverged (non-finite error); check the presses")
    weights = {}
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    for i, lin in enumerate(linears):
        weights[f"w{i}"] = lin.weight.detach().numpy().T.copy()
        weights[f"b{i}"] = lin.bias.detach().numpy().copy()
    meta = {
        "ball_radius_mm": ball_radius_mm,
        "presses": len(presses),
        "pixels": len(x),
        "epochs": epochs,
        "train_l1": train_l1,
        "model": f"mlp-5-{hidden}x3-2",
    }
    return Calibration(tuple(background.shape[:2]), float(mm_per_px), weights, meta)
