"""Frame capture from vision-based tactile sensors (GelSight Mini, DIGIT) and from recordings.

The sensors are UVC webcams; as in the makers' SDKs they are found by V4L2 name, read through
OpenCV and cropped, resized and transposed to the sensor's working frame. A video file or a folder
of images plays through the same :class:`TactileSource`, so callers cannot tell them from a sensor.
:func:`record_press` records one press from any of them as a clip (first contact to deepest).
"""

from __future__ import annotations

import itertools
import os
import re
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vitatouch.errors import SensorError
from vitatouch.imageio import IMAGE_SUFFIXES, load_rgb
from vitatouch.tactile.clip import Clip
from vitatouch.tactile.specs import SensorSpec

#: Where Linux lists V4L2 devices: one ``videoN`` folder each, holding a ``name`` file.
SYSFS_VIDEO = "/sys/class/video4linux"

_LINUX = sys.platform.startswith("linux")
# A missing "press.avi" is reported as a missing file, not as a device name that matched nothing.
_FILE_LIKE = re.compile(r"\.[A-Za-z][A-Za-z0-9]{1,4}$")


@dataclass(frozen=True)
class VideoDevice:
    """One V4L2 video node: ``index`` N of ``path`` /dev/videoN, and the driver's ``name``."""

    index: int
    path: str
    name: str


def list_video_devices(sysfs_root: str | os.PathLike = SYSFS_VIDEO) -> list[VideoDevice]:
    """The V4L2 video devices, sorted by index; empty where the folder is missing (not Linux)."""
    root = Path(sysfs_root)
    devices = []
    for entry in root.iterdir() if root.is_dir() else ():
        if m := re.fullmatch(r"video(\d+)", entry.name):
            try:
                name = (entry / "name").read_text(errors="replace").strip()
            except OSError:
                continue  # unplugged while we listed it
            devices.append(VideoDevice(int(m[1]), f"/dev/video{int(m[1])}", name))
    return sorted(devices, key=lambda d: d.index)


def find_device(name_substring: str, devices: list[VideoDevice] | None = None) -> VideoDevice:
    """The lowest-numbered device whose name contains ``name_substring``, ignoring case.

    Lowest first, as the SDKs do: of a GelSight Mini's two like-named nodes the first streams.

    Raises:
        SensorError: nothing matches (or the name is blank); the message lists the devices found.
    """
    devices = list_video_devices() if devices is None else sorted(devices, key=lambda d: d.index)
    wanted = name_substring.strip().casefold()
    match = next((d for d in devices if wanted and wanted in d.name.casefold()), None)
    if match is None:
        found = "; ".join(f"{d.path} ({d.name})" for d in devices) or "none"
        raise SensorError(f"no video device named like {name_substring!r}; found: {found}")
    return match


def _check_frame(frame: np.ndarray) -> None:
    if not (
        isinstance(frame, np.ndarray)
        and frame.dtype == np.uint8
        and frame.ndim == 3
        and frame.shape[2] == 3
        and frame.size
    ):
        got = f"{frame.dtype} {frame.shape}" if isinstance(frame, np.ndarray) else type(frame)
        raise SensorError(f"sensor frame is {got}; expected uint8 of (height, width, 3)")


def preprocess_frame(frame_bgr: np.ndarray, spec: SensorSpec) -> np.ndarray:
    """Turn a raw BGR frame, as OpenCV reads it, into the sensor's RGB frame of ``spec.shape``.

    Transposes (DIGIT), cuts ``spec.crop_fraction`` from each border (GelSight Mini: 1/7, the dark
    rim of the gel) and resizes to (``spec.width``, ``spec.height``).

    Raises:
        SensorError: the frame is not 8-bit with three channels.
    """
    _check_frame(frame_bgr)
    # DIGIT's own SDK turns its landscape frames to portrait by transposing and then flipping
    # vertically (a rotation); doing the same keeps our frames aligned with data it recorded.
    img = frame_bgr
    if spec.transpose:
        img = cv2.flip(cv2.transpose(frame_bgr), 0)
    h, w = img.shape[:2]
    # int() as the SDK does; the epsilon keeps 490 * (1/7) from landing on 69.999...
    dy, dx = int(h * spec.crop_fraction + 1e-6), int(w * spec.crop_fraction + 1e-6)
    img = np.ascontiguousarray(img[dy : h - dy, dx : w - dx])
    if img.shape[:2] != spec.shape:
        # INTER_AREA averages the pixels it merges: the least aliasing when shrinking.
        img = cv2.resize(img, (spec.width, spec.height), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def average_frames(read: Callable[[], np.ndarray], n_frames: int = 10) -> np.ndarray:
    """The rounded mean of ``n_frames`` frames from ``read`` (a background: the untouched gel)."""
    if n_frames < 1:
        raise ValueError(f"n_frames must be at least 1, got {n_frames}")
    total = read().astype(np.float64)
    for _ in range(n_frames - 1):
        total += read()
    return np.clip(np.rint(total / n_frames), 0, 255).astype(np.uint8)


class TactileSource:
    """RGB frames of ``spec.shape`` from a sensor, video file or image folder (see open_source).

    Attributes:
        spec: the sensor the frames are shaped for.
        describe: where the frames come from, for messages ("video device /dev/video0 (DIGIT)").
    """

    def __init__(
        self,
        grab: Callable[[], np.ndarray | None],
        release: Callable[[], None],
        spec: SensorSpec,
        describe: str,
        *,
        preprocess: bool = True,
    ) -> None:
        # grab: the next raw BGR frame, None at the end; release: frees the device or file.
        self.spec, self.describe = spec, describe
        self._grab, self._release, self._preprocess = grab, release, preprocess
        self._closed = False

    def _next(self) -> np.ndarray | None:
        if self._closed:
            raise SensorError(f"source {self.describe} is closed")
        if (raw := self._grab()) is None:
            return None
        if self._preprocess:
            return preprocess_frame(raw, self.spec)
        _check_frame(raw)
        if raw.shape[:2] != self.spec.shape:
            raise SensorError(
                f"source {self.describe} gives {raw.shape[1]}x{raw.shape[0]} frames, "
                f"not {self.spec.width}x{self.spec.height}: preprocess them"
            )
        return cv2.cvtColor(raw, cv2.COLOR_BGR2RGB)

    def read(self) -> np.ndarray:
        """The next frame.

        Raises:
            SensorError: the source is closed or has ended, or the device stopped delivering.
            ImageError: an image in a folder source cannot be read.
        """
        if (frame := self._next()) is None:
            raise SensorError(f"source {self.describe} has no more frames")
        return frame

    def frames(self) -> Iterator[np.ndarray]:
        """Yield frames until the source ends (a device does not end: it raises SensorError)."""
        while (frame := self._next()) is not None:
            yield frame

    __iter__ = frames

    def grab_background(self, n_frames: int = 10) -> np.ndarray:
        """Average ``n_frames`` frames of the untouched gel, which cancels most sensor noise."""
        return average_frames(self.read, n_frames)

    def close(self) -> None:
        """Release the device or file; calling it again does nothing."""
        if not self._closed:
            self._closed = True
            self._release()

    def __enter__(self) -> TactileSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _open_capture(what: str, *args: object) -> cv2.VideoCapture:
    # OpenCV logs WARN lines for a capture that does not open; the SensorError says it better.
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    try:
        cap = cv2.VideoCapture(*args)
    finally:
        cv2.utils.logging.setLogLevel(level)
    if not cap.isOpened():
        cap.release()
        raise SensorError(f"cannot open {what}")
    return cap


def _open_device(
    index: int, spec: SensorSpec, flush_frames: int, timeout_s: float, name: str | None, preprocess: bool
) -> TactileSource:
    path = f"/dev/video{index}" if _LINUX else f"camera {index}"
    if name is None:
        name = next((d.name for d in list_video_devices() if d.index == index), "")
    # V4L2 directly: CAP_ANY may try GStreamer first, which is slower to open and to read.
    cap = _open_capture(
        f"video device {path} (missing, or busy in another program)",
        index,
        cv2.CAP_V4L2 if _LINUX else cv2.CAP_ANY,
    )
    if spec.raw_width:  # 0 keeps the driver's default mode
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, spec.raw_width)
    if spec.raw_height:
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, spec.raw_height)
    what = f"video device {path}" + (f" ({name})" if name else "")
    # read() on an unplugged or stalled camera can block for long (V4L2's select() waits 10 s), so
    # reads run on a worker thread that is waited on for timeout_s only.
    pool = ThreadPoolExecutor(1, thread_name_prefix="vitatouch-capture")
    stalled: list[Future] = []

    def grab() -> np.ndarray:
        if stalled and not stalled[-1].done():
            raise SensorError(f"{what} is still stalled on an earlier read")
        future = pool.submit(cap.read)
        try:
            ok, frame = future.result(timeout=timeout_s)
        except TimeoutError:
            stalled.append(future)  # should it come back after all, its stale frame is dropped
            raise SensorError(
                f"{what} sent no frame within {timeout_s:g} s (unplugged, or stalled)"
            ) from None
        if not ok or frame is None:
            raise SensorError(f"reading from {what} failed (unplugged, or stopped streaming)")
        return frame

    def release() -> None:
        pool.shutdown(wait=False)
        if stalled and not stalled[-1].done():
            # Releasing under a blocked read() can crash the backend; release once it returns.
            stalled[-1].add_done_callback(lambda _f: cap.release())
        else:
            cap.release()

    try:
        for _ in range(flush_frames):  # V4L2 hands out frames queued before we asked
            grab()
    except SensorError:
        release()
        raise
    return TactileSource(grab, release, spec, what, preprocess=preprocess)


def _open_file(path: Path, spec: SensorSpec, loop: bool, preprocess: bool) -> TactileSource:
    what = f"video file {path}"
    cap = _open_capture(f"{what} (not a video OpenCV can decode)", str(path))

    def grab() -> np.ndarray | None:
        ok, frame = cap.read()
        if not ok and loop and cap.set(cv2.CAP_PROP_POS_FRAMES, 0):
            ok, frame = cap.read()
        return frame if ok else None

    return TactileSource(grab, cap.release, spec, what, preprocess=preprocess)


def _open_folder(folder: Path, spec: SensorSpec, loop: bool, preprocess: bool) -> TactileSource:
    files = sorted(
        p
        for p in folder.iterdir()
        if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file() and not p.name.startswith(".")
    )
    if not files:
        raise SensorError(f"image folder {folder} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    order = itertools.cycle(files) if loop else iter(files)

    def grab() -> np.ndarray | None:
        if (path := next(order, None)) is None:
            return None
        rgb = load_rgb(path, what="tactile frame", allow_grey=False)
        # Raw frames are BGR wherever they come from, so one preprocess path serves every source.
        return np.ascontiguousarray(rgb[..., ::-1])

    return TactileSource(
        grab, lambda: None, spec, f"image folder {folder} ({len(files)} images)", preprocess=preprocess
    )


def open_source(
    source: int | str | os.PathLike,
    spec: SensorSpec,
    *,
    flush_frames: int = 5,
    timeout_s: float = 2.0,
    preprocess: bool = True,
    loop: bool = False,
) -> TactileSource:
    """Open a live sensor or a recording as a :class:`TactileSource`.

    Args:
        source: a device index (``0`` or ``"0"``), ``"/dev/videoN"`` (or a udev link to one, such
            as ``/dev/v4l/by-id/...``), a video file, a folder of images (played in name order),
            or a substring of a device name (``"GelSight Mini"``, ``"DIGIT"``).
        spec: the sensor; sets the resolution asked of a device and the preprocessing.
        flush_frames: frames read and dropped after opening a device.
        timeout_s: longest wait for one frame from a device.
        preprocess: apply :func:`preprocess_frame`; False for recordings already at ``spec.shape``.
        loop: start a file or folder again at its end (demo previews); devices ignore it.

    Raises:
        SensorError: the source does not exist, does not open, or gives no frames.
    """
    if isinstance(source, bool) or flush_frames < 0 or not timeout_s > 0:
        raise ValueError("source must not be a bool, flush_frames >= 0 and timeout_s > 0")
    text = str(source) if isinstance(source, int) else os.fspath(source)
    if isinstance(source, int) or (isinstance(source, str) and text.isascii() and text.isdigit()):
        return _open_device(int(text), spec, flush_frames, timeout_s, None, preprocess)
    if text.startswith("/dev/"):  # also resolves udev links such as /dev/v4l/by-id/...
        if not (m := re.fullmatch(r"/dev/video(\d+)", os.path.realpath(text))):
            raise SensorError(f"{text} is not a video device (/dev/videoN)")
        return _open_device(int(m[1]), spec, flush_frames, timeout_s, None, preprocess)
    path = Path(text)
    if path.is_dir():
        return _open_folder(path, spec, loop, preprocess)
    if path.exists():
        return _open_file(path, spec, loop, preprocess)
    try:
        device = find_device(text)
    except SensorError:
        if isinstance(source, os.PathLike) or os.sep in text or _FILE_LIKE.search(text):
            raise SensorError(f"source {text} does not exist") from None
        raise
    return _open_device(device.index, spec, flush_frames, timeout_s, device.name, preprocess)


# -- a press as a clip ----------------------------------------------------------------------------

#: Most frames a captured press keeps (4 s at the GelSight Mini's 25 fps); a clip may hold more
#: (:data:`vitatouch.tactile.clip.MAX_CLIP_FRAMES`), a press by hand takes well under this.
MAX_PRESS_FRAMES = 100
#: A frame has left the background when the mean difference of its most changed cells (the top
#: :data:`PEAK_FRACTION` of a :data:`PRESS_GRID` x :data:`PRESS_GRID` grid) is over this, in grey
#: levels. Averaging a cell's pixels takes sensor noise down: an untouched gel at 3 to 8 grey
#: levels of pixel noise scores 1 to 2; a 2 mm ball 0.1 mm into the gel scores about 6.
PRESS_START = 4.0
#: Side of the grid frames are reduced to before they are compared with the background.
PRESS_GRID = 32
#: The share of the grid's cells whose difference says that contact began (a small contact
#: changes a few cells a lot, which the mean of the whole frame would hide).
PEAK_FRACTION = 0.02
#: Frames in a row without a deeper contact after which the press has reached its deepest.
PRESS_SETTLE = 4


def contact_scores(
    frame: np.ndarray, background_small: np.ndarray, grid: int = PRESS_GRID
) -> tuple[float, float]:
    """How far ``frame`` is from the background (reduced by :func:`reduce_frame`), as
    (peak, mean): the mean difference of its most changed cells (contact began) and of all its
    cells (how deep and wide the contact is), in grey levels."""
    diff = np.abs(reduce_frame(frame, grid) - background_small).mean(axis=-1).ravel()
    k = max(1, round(diff.size * PEAK_FRACTION))
    return float(np.partition(diff, diff.size - k)[-k:].mean()), float(diff.mean())


def reduce_frame(frame: np.ndarray, grid: int = PRESS_GRID) -> np.ndarray:
    """A frame averaged down to ``grid`` x ``grid`` cells (float32): what a press is judged on."""
    _check_frame(frame)
    return cv2.resize(frame, (grid, grid), interpolation=cv2.INTER_AREA).astype(np.float32)


class PressRecorder:
    """Frames of a press, fed one at a time (:meth:`feed`), kept from the first that leaves the
    background to the deepest one.

    Contact begins at the first frame whose peak difference (:func:`contact_scores`) is over
    ``start_threshold``; the contact's depth is its mean difference, and the press has reached
    its deepest when ``settle_frames`` frames in a row have not gone deeper than the deepest yet
    (by more than ``min_growth`` grey levels, or ``rel_growth`` of it), or when ``max_frames``
    frames have been recorded. The clip (:meth:`clip`) ends at the deepest frame.

    Args:
        background: the untouched gel (``None``: the first frame fed is taken for it).
        fps: the source's frame rate, recorded with the clip.
        max_frames: the cap on frames recorded from first contact.
        wait_frames: frames to wait for contact before giving up (``None``: no limit).
    """

    def __init__(
        self,
        background: np.ndarray | None,
        *,
        fps: float | None = None,
        max_frames: int = MAX_PRESS_FRAMES,
        wait_frames: int | None = None,
        start_threshold: float = PRESS_START,
        settle_frames: int = PRESS_SETTLE,
        min_growth: float = 0.05,
        rel_growth: float = 0.01,
        grid: int = PRESS_GRID,
    ) -> None:
        if max_frames < 1 or settle_frames < 1 or (wait_frames is not None and wait_frames < 1):
            raise ValueError("max_frames, settle_frames and wait_frames must be at least 1")
        self.fps, self.max_frames, self.wait_frames = fps, max_frames, wait_frames
        self.start_threshold, self.settle_frames = start_threshold, settle_frames
        self.min_growth, self.rel_growth, self.grid = min_growth, rel_growth, grid
        self._bg = None if background is None else reduce_frame(background, grid)
        self.frames: list[np.ndarray] = []  # from first contact on
        self.depths: list[float] = []  # each recorded frame's mean difference
        self.deepest = -1  # index in frames of the deepest frame so far
        self.seen = 0  # frames fed, before contact too
        self.done = False
        self.latest: np.ndarray | None = None  # the last frame fed (for a live view)

    @property
    def started(self) -> bool:
        return bool(self.frames)

    def feed(self, frame: np.ndarray) -> bool:
        """Take the next frame; returns whether the press is over (then :meth:`clip`).

        Raises:
            SensorError: no frame left the background within ``wait_frames`` frames.
        """
        if self.done:
            return True
        self.seen += 1
        self.latest = frame
        if self._bg is None:
            self._bg = reduce_frame(frame, self.grid)
            return False
        peak, depth = contact_scores(frame, self._bg, self.grid)
        if not self.frames:
            if peak <= self.start_threshold:
                if self.wait_frames is not None and self.seen >= self.wait_frames:
                    raise SensorError(
                        f"no press: nothing on the gel left the background within {self.seen} frames "
                        "(capture the background with nothing pressed, then press the part)"
                    )
                return False
        self.frames.append(frame)
        self.depths.append(depth)
        best = self.depths[self.deepest] if self.deepest >= 0 else -np.inf
        if depth > best + max(self.min_growth, self.rel_growth * best):
            self.deepest = len(self.frames) - 1
        if len(self.frames) >= self.max_frames or len(self.frames) - 1 - self.deepest >= self.settle_frames:
            self.done = True
        return self.done

    def clip(self) -> Clip:
        """The press from first contact to its deepest frame (the clip's last).

        Raises:
            SensorError: no frame has left the background yet.
        """
        if not self.frames:
            raise SensorError("no press recorded yet: nothing on the gel left the background")
        return Clip(np.stack(self.frames[: self.deepest + 1]), fps=self.fps)


def record_press(
    read: Callable[[], np.ndarray],
    background: np.ndarray | None,
    *,
    fps: float | None = None,
    max_frames: int = MAX_PRESS_FRAMES,
    wait_frames: int | None = 250,
    on_frame: Callable[[np.ndarray, PressRecorder], None] | None = None,
    **kwargs,
) -> Clip:
    """Record one press from ``read`` (a frame source: :meth:`TactileSource.read`,
    :meth:`app.capture.SensorSession.read`) as a :class:`Clip`: from the first frame that leaves
    ``background`` to the deepest one, at most ``max_frames`` frames, at ``fps``. ``on_frame``
    is called with each frame read and the recorder (a live view). ``kwargs``: the thresholds of
    :class:`PressRecorder`.

    Raises:
        SensorError: no contact within ``wait_frames`` frames (10 s at 25 fps), or the source
            failed.
    """
    rec = PressRecorder(background, fps=fps, max_frames=max_frames, wait_frames=wait_frames, **kwargs)
    while True:
        frame = read()
        done = rec.feed(frame)
        if on_frame is not None:
            on_frame(frame, rec)
        if done:
            return rec.clip()
