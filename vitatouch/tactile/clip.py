"""Touch as a press: a tactile clip from first contact to full force.

Hardness is how a part gives under a growing force, which one frame at an unknown force does not
show (GelSight hardness estimation, Yuan et al. 2017, reads the frames of a press; Octopi keeps
the frames of each tactile video that change most). A clip is the frames of one press in time
order, the last being the deepest contact (the frame a single-frame capture keeps), with the
sensor's frame rate and, where the rig measures it, the force of each frame.

A clip comes as a video file (mp4, mov, avi, mkv; read with OpenCV), a folder of frames (any
image format the station reads, in name order), or the station's own container: an uncompressed
zip of the frames' original files and a ``clip.json`` (frame names, rate, forces), the form a
frame folder or a live capture is stored in, so that export gives the same files back. Every way
in is checked the way an image is: the header before pixels, frame count and size bounded, one
sentence for what is wrong.

The model reads up to ``F`` frames of a clip (:func:`select_frames`): the deepest frame, and the
frames that change most from their predecessor, each with its position counted back from the
deepest frame (0 is the deepest), so a clip of one frame is today's single-frame input.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import re
import stat
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vitatouch.errors import ImageError
from vitatouch.imageio import IMAGE_SUFFIXES, MAX_FILE_BYTES, MIN_SIDE, load_rgb, open_image

#: Video containers read as clips (by suffix; the bytes decide when there is no name).
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm")
#: Most frames a clip may hold: a press lasts a few seconds (300 frames: 12 s at the GelSight Mini's 25 fps).
MAX_CLIP_FRAMES = 300
#: Most pixels one frame of a clip may have (tactile sensors give well under a megapixel).
MAX_FRAME_PIXELS = 1920 * 1080
#: Most pixels a whole clip may hold once decoded (about 300 MB of RGB).
MAX_CLIP_PIXELS = 100_000_000
#: Frames the model reads from a clip by default (Octopi's five salient frames).
DEFAULT_FRAMES = 5
#: Positions the frame-position embedding knows (counted back from the deepest frame).
MAX_POSITIONS = 16
#: Largest ``clip.json`` read (names and forces of 300 frames take a few KB).
MAX_INDEX_BYTES = 1024 * 1024
#: Name of the container's index inside the zip.
INDEX_NAME = "clip.json"

_ZIP_MAGIC = b"PK\x03\x04"


@dataclass
class Clip:
    """A press: ``frames`` (N, H, W, 3) uint8 RGB in time order, the last the deepest contact.

    ``fps`` is the sensor's frame rate where known; ``forces`` the contact force of each frame
    (N) where the rig measured it; ``names`` the frames' file names where they came as files."""

    frames: np.ndarray
    fps: float | None = None
    forces: list[float] | None = None
    names: list[str] = field(default_factory=list)
    #: The frame files' own bytes where the clip was read from a folder: what the store keeps,
    #: from the same read the frames were decoded from (the folder is not read a second time).
    files: list[bytes] | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        f = self.frames
        if f.ndim != 4 or f.shape[-1] != 3 or f.dtype != np.uint8 or len(f) == 0:
            raise ValueError("a clip's frames are (N >= 1, H, W, 3) uint8")
        if self.forces is not None and len(self.forces) != len(f):
            raise ValueError("a clip needs one force per frame")

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def contact(self) -> np.ndarray:
        """The deepest frame (the last): what a single-frame capture keeps."""
        return self.frames[-1]

    def info(self) -> dict:
        """What the store records beside the clip's blob."""
        h, w = self.frames.shape[1:3]
        return {"frames": len(self), "fps": self.fps, "width": int(w), "height": int(h)}


def is_clip_path(path: str | os.PathLike) -> bool:
    """Whether a path names a clip (a video file or a folder) rather than one image."""
    p = Path(path)
    return p.is_dir() or p.suffix.lower() in VIDEO_SUFFIXES or p.suffix.lower() == ".zip"


def is_clip_bytes(data: bytes) -> bool:
    """Whether a file's bytes are a clip (the station's container or a video), not an image."""
    return data[:4] == _ZIP_MAGIC or _video_kind(data) is not None


def _video_kind(data: bytes) -> str | None:
    head = data[:16]
    if head[4:8] == b"ftyp" or head[4:8] in (b"moov", b"mdat", b"wide", b"free"):
        return ".mp4"
    if head[:4] == b"RIFF" and head[8:12] == b"AVI ":
        return ".avi"
    if head[:4] == b"\x1aE\xdf\xa3":
        return ".mkv"
    return None


def _natural(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _check_frames(frames: list[np.ndarray], name: str, what: str) -> np.ndarray:
    if not frames:
        raise ImageError(f"{what} {name} has no frames")
    shapes = {f.shape for f in frames}
    if len(shapes) > 1:
        sizes = sorted({f"{s[1]}x{s[0]}" for s in shapes})
        raise ImageError(
            f"{what} {name} has frames of different sizes ({', '.join(sizes)}); "
            "a press is one sensor's frames"
        )
    h, w = frames[0].shape[:2]
    if min(h, w) < MIN_SIDE:
        raise ImageError(
            f"{what} {name} is {w}x{h} pixels a frame; the model needs at least {MIN_SIDE} on each side"
        )
    return _stack(frames)


class _PixelBudget:
    """The clip's budget counted frame by frame, before each frame is decoded where its header
    tells its size (a container's or a folder's frame files) and as each is decoded otherwise
    (a video, whose header's frame count and size are the file's own word and can be forged).
    Every frame must have the first one's size: a press is one sensor's frames, and a 64x64
    first frame must not set the budget for 1920x1080 ones after it."""

    def __init__(self, name: str, what: str, count: int | None = None) -> None:
        self.name, self.what, self.count = name, what, count
        self.size: tuple[int, int] | None = None
        self.frames = 0

    def take(self, width: int, height: int) -> None:
        """Count one more frame of ``width`` x ``height``; refuse it before it is kept."""
        if self.size is None:
            self.size = (width, height)
            _frame_budget(self.name, self.what, width, height, self.count or 1)
        elif (width, height) != self.size:
            w0, h0 = self.size
            raise ImageError(
                f"{self.what} {self.name} has frames of different sizes ({w0}x{h0}, {width}x{height}); "
                "a press is one sensor's frames"
            )
        self.frames += 1
        _frame_budget(self.name, self.what, width, height, self.frames)


def _stack(frames: list[np.ndarray]) -> np.ndarray:
    """``np.stack`` of equal frames that frees each frame as it is copied, so a clip at the
    budget costs its size once in memory, not twice."""
    out = np.empty((len(frames), *frames[0].shape), frames[0].dtype)
    for i in range(len(frames)):
        out[i] = frames[i]
        frames[i] = None
    return out


def _size_words(n: int) -> str:
    return f"{n / 2**20:.0f} MiB" if n >= 2**20 else f"{n / 1024:.0f} KiB"


def _frame_size(data: bytes, what: str, name: str = "(uploaded file)") -> tuple[int, int]:
    """A frame file's (width, height) from its header alone (refused in one line as an image
    is when it is not one, too large or too small)."""
    return open_image(data, what=what, name=name, max_pixels=MAX_FRAME_PIXELS).size


def _frame_file(path: Path, what: str, limit: int = MAX_FILE_BYTES) -> bytes:
    """The bytes of one frame file of a folder, opened without following a link and checked to
    be a regular file of at most ``limit`` bytes on the descriptor that reads it: a
    link planted in the folder after it was listed (or checked) is refused, not followed."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        if os.path.islink(path):
            raise ImageError(
                f"{what} {path} is a link; a clip's frames must be files in its folder"
            ) from None
        raise ImageError(f"{what} {path} cannot be read ({exc.strerror or exc})") from None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise ImageError(f"{what} {path} is not a regular file")
        if st.st_size > limit:
            raise ImageError(f"{what} {path} is {_size_words(st.st_size)}; the limit is {_size_words(limit)}")
        data = f.read(limit + 1)
    if len(data) > limit:  # grown since it was looked at
        raise ImageError(f"{what} {path} is over {_size_words(limit)}, the limit")
    if not data:
        raise ImageError(f"{what} {path} is an empty file")
    return data


def _frame_budget(name: str, what: str, width: int, height: int, count: int) -> None:
    if width * height > MAX_FRAME_PIXELS:
        raise ImageError(
            f"{what} {name} has {width}x{height} frames; a clip's frames may have at most "
            f"{MAX_FRAME_PIXELS / 1e6:.1f} megapixels"
        )
    if count > MAX_CLIP_FRAMES:
        raise ImageError(
            f"{what} {name} has {count} frames; a press clip may have at most {MAX_CLIP_FRAMES} "
            "(trim it to the press, from first contact to full force)"
        )
    if count * width * height > MAX_CLIP_PIXELS:
        raise ImageError(
            f"{what} {name} is {count} frames of {width}x{height}; too large to read as one press"
        )


#: A press is taken to have been released after its deepest frame where the last frame's change
#: from the first is under this share of the deepest's: the clip is cut at the deepest frame.
RELEASED_SHARE = 0.7
#: A clip's first frame is the sensor at rest (its background) where its change from the first
#: frames is under this share of the deepest frame's change.
REST_SHARE = 0.25


def contact_changes(frames: np.ndarray, size: int = 64) -> np.ndarray:
    """Each frame's mean absolute difference from the first (N,), on frames reduced to ``size``
    px and smoothed over three frames: how far the gel has been pressed in at each frame."""
    small = np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames]).astype(
        np.float32
    )
    change = np.abs(small - small[0]).mean(axis=(1, 2, 3))
    if len(change) >= 3:
        change = np.convolve(np.pad(change, 1, mode="edge"), np.ones(3) / 3, mode="valid")
    return change


def press_span(frames: np.ndarray) -> tuple[int, int]:
    """(the first frame of contact, the deepest frame) of a press. A real capture is a press
    and a release (a hand-held GelSight Mini video of PhysiCLeAR ends back at rest), where
    VitaSim's and the station's press end at the deepest frame; the deepest is where the gel is
    most changed from the first frame, and contact begins where the change first passes
    :data:`REST_SHARE` of the way to it."""
    if len(frames) < 2:
        return 0, len(frames) - 1
    change = contact_changes(frames)
    deepest = int(np.argmax(change))
    base = float(np.median(change[: max(1, min(5, deepest))])) if deepest else 0.0
    rise = float(change[deepest]) - base
    above = np.nonzero(change[: deepest + 1] >= base + REST_SHARE * rise)[0]
    return (int(above[0]) if len(above) else deepest), deepest


def as_press(clip: Clip) -> Clip:
    """The clip as a press: frames from the first to the deepest (:func:`press_span`), so the
    last is the deepest contact, as every reader of a clip takes it. A clip that ends at its
    deepest frame (VitaSim's, the station's own) is returned as it is; one that goes on into a
    release (its last frame under :data:`RELEASED_SHARE` of the deepest's change) is cut there,
    its forces and file names with it."""
    if len(clip) < 3:
        return clip
    change = contact_changes(clip.frames)
    deepest = int(np.argmax(change))
    if deepest == len(clip) - 1 or change[-1] >= RELEASED_SHARE * change[deepest]:
        return clip
    keep = deepest + 1
    return dataclasses.replace(
        clip,
        frames=clip.frames[:keep],
        forces=clip.forces[:keep] if clip.forces is not None else None,
        names=clip.names[:keep],
        files=clip.files,  # the store keeps what was given, whole
    )


def rest_frame(clip: Clip) -> np.ndarray | None:
    """The clip's first frame where the press grows from it (contact begins later, where the
    change from it first passes :data:`REST_SHARE` of the deepest's): taken for the sensor at
    rest, the press's own background, better than one estimated from the contact frame. None
    for a clip that does not grow from its first frame, or of fewer than three frames. (A clip
    that starts in light contact gives that frame: its imprint is then taken for the gel's.)"""
    if len(clip) < 3:
        return None
    start, _ = press_span(clip.frames)  # a clip that never changes starts at 0 too
    return clip.frames[0] if start > 0 else None


def read_clip(source: str | os.PathLike | bytes, *, what: str = "tactile clip") -> Clip:
    """Read a clip: a video file, a folder of frames, the station's zip container, or the bytes
    of a video or container, as a press (:func:`as_press`: a press and its release is cut at
    its deepest frame).

    Raises:
        ImageError: missing, empty, not a clip, corrupt, more than :data:`MAX_CLIP_FRAMES` frames,
            frames too large or of different sizes.
    """
    return as_press(_read_any(source, what))


def _read_any(source: str | os.PathLike | bytes, what: str) -> Clip:
    if isinstance(source, bytes | bytearray | memoryview):
        data = bytes(source)
        if not data:
            raise ImageError(f"{what} (uploaded file) is an empty file")
        if data[:4] == _ZIP_MAGIC:
            return _read_container(data, "(uploaded file)", what)
        return _read_video_bytes(data, "(uploaded file)", what, _video_kind(data) or ".mp4")
    path = Path(source)
    name = str(path)
    if not path.exists():
        raise ImageError(f"{what} {name} does not exist")
    if path.is_dir():
        return _read_folder(path, what)
    size = path.stat().st_size
    if size == 0:
        raise ImageError(f"{what} {name} is an empty file")
    if size > MAX_FILE_BYTES:
        raise ImageError(
            f"{what} {name} is {size / 2**20:.0f} MiB; the limit is {MAX_FILE_BYTES / 2**20:.0f} MiB"
        )
    if path.suffix.lower() == ".zip":
        return _read_container(path.read_bytes(), name, what)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise ImageError(
            f"{what} {name} is not a clip (a video: {', '.join(VIDEO_SUFFIXES)}, or a folder of frames)"
        )
    return _read_video_file(path, name, what)


def _read_folder(folder: Path, what: str) -> Clip:
    name = str(folder)
    files = sorted(
        (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
        key=lambda p: _natural(p.name),
    )
    if not files:
        raise ImageError(f"{what} {name} holds no image frames")
    if len(files) > MAX_CLIP_FRAMES:
        _frame_budget(name, what, 1, 1, len(files))
    budget = _PixelBudget(name, what, len(files))
    frames, raw = [], []
    for i, p in enumerate(files):
        label = f"frame {i + 1} of {what}"
        data = _frame_file(p, label)
        raw.append(data)
        budget.take(*_frame_size(data, label, str(p)))  # from its header, before it is decoded
        frames.append(load_rgb(data, what=label, name=str(p), max_pixels=MAX_FRAME_PIXELS, allow_grey=False))
    index = folder / INDEX_NAME
    if index.is_file() or index.is_symlink():
        fields = _load_index(_frame_file(index, f"the index of {what}", MAX_INDEX_BYTES), name, what)
    else:
        fields = {}
    fps, forces = _index_fields(fields, len(files))
    return Clip(_check_frames(frames, name, what), fps, forces, [p.name for p in files], raw)


def _load_index(data: bytes, name: str, what: str) -> dict:
    """A clip's ``clip.json``, refused in one sentence when it is damaged or not an object."""
    try:
        index = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ImageError(f"{what} {name} has a damaged {INDEX_NAME}") from None
    if not isinstance(index, dict):
        raise ImageError(f"{what} {name} has a {INDEX_NAME} that is not an object")
    return index


def _index_fields(index: dict, n: int) -> tuple[float | None, list[float] | None]:
    fps = index.get("fps")
    forces = index.get("forces")
    fps = float(fps) if isinstance(fps, int | float) and fps > 0 else None
    if not (
        isinstance(forces, list) and len(forces) == n and all(isinstance(f, int | float) for f in forces)
    ):
        forces = None
    return fps, [float(f) for f in forces] if forces else None


def _read_container(data: bytes, name: str, what: str) -> Clip:
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            try:
                entry = z.getinfo(INDEX_NAME)
            except KeyError:
                index = {}
            else:
                if entry.file_size > MAX_INDEX_BYTES:
                    raise ImageError(f"{what} {name} has a {INDEX_NAME} of {_size_words(entry.file_size)}")
                index = _load_index(z.read(entry), name, what)
            names = index.get("names") or sorted(
                (n for n in z.namelist() if Path(n).suffix.lower() in IMAGE_SUFFIXES), key=_natural
            )
            if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
                raise ImageError(f"{what} {name} holds no frames")
            _check_members(z, names, name, what)
            if len(names) > MAX_CLIP_FRAMES:
                _frame_budget(name, what, 1, 1, len(names))
            # What the frames unpack to, from the zip's directory, before any is read (a small
            # zip of deflated frames can unpack to gigabytes).
            unpacked = sum(z.getinfo(str(n)).file_size for n in names)
            if unpacked > MAX_FILE_BYTES:
                raise ImageError(
                    f"{what} {name} unpacks to {unpacked / 2**20:.0f} MiB; the limit is "
                    f"{MAX_FILE_BYTES / 2**20:.0f} MiB"
                )
            budget = _PixelBudget(name, what, len(names))
            frames = []
            for n in names:
                data = z.read(z.getinfo(str(n)))
                label = f"frame {n} of {what}"
                budget.take(*_frame_size(data, label, name))  # from its header, before it is decoded
                frames.append(
                    load_rgb(data, what=label, name=name, max_pixels=MAX_FRAME_PIXELS, allow_grey=False)
                )
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, UnicodeDecodeError, EOFError) as exc:
        raise ImageError(f"{what} {name} is a damaged clip container ({exc.__class__.__name__})") from None
    fps, forces = _index_fields(index, len(frames))
    return Clip(_check_frames(frames, name, what), fps, forces, [str(n) for n in names])


def _check_members(z: zipfile.ZipFile, names: list[str], name: str, what: str) -> None:
    """A container holds its named frames and its index, stored uncompressed, and nothing else:
    what the store keeps and export writes out is exactly what the model read (a member the
    index does not name could be a gigabyte that no check looked at)."""
    named = set(names)
    if len(named) != len(names):
        raise ImageError(f"{what} {name} names a frame twice")
    for info in z.infolist():
        if info.is_dir():
            continue
        if info.filename != INDEX_NAME and info.filename not in named:
            raise ImageError(
                f"{what} {name} holds {info.filename!r}, which is not one of its frames; a clip "
                "container holds its frames and clip.json only"
            )
        if info.compress_type != zipfile.ZIP_STORED:
            raise ImageError(
                f"{what} {name} has compressed members ({info.filename!r}); a clip container is "
                "an uncompressed zip (zip -0), or upload the frame folder itself"
            )
    missing = [n for n in names if n not in z.NameToInfo]
    if missing:
        raise ImageError(f"{what} {name} names frame {missing[0]!r}, which it does not hold")


def _read_video_bytes(data: bytes, name: str, what: str, suffix: str) -> Clip:
    if len(data) > MAX_FILE_BYTES:
        raise ImageError(
            f"{what} {name} is {len(data) / 2**20:.0f} MiB; the limit is {MAX_FILE_BYTES / 2**20:.0f} MiB"
        )
    # OpenCV reads videos from files only.
    with tempfile.TemporaryDirectory(prefix="vitatouch-clip-") as tmp:
        path = Path(tmp) / f"clip{suffix}"
        path.write_bytes(data)
        return _read_video_file(path, name, what)


def _read_video_file(path: Path, name: str, what: str) -> Clip:
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise ImageError(f"{what} {name} is not a video this station can read")
        width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        claimed = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        # The container's header first: a thousand-frame or 4K video is refused before decoding.
        _frame_budget(name, what, width, height, max(claimed, 0))
        fps = float(cap.get(cv2.CAP_PROP_FPS)) or None
        # The header's count and size are the file's word: each decoded frame is counted with
        # its own size against the budget, and the read stops at the first frame past it.
        budget = _PixelBudget(name, what)
        frames = []
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            budget.take(bgr.shape[1], bgr.shape[0])
            frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            del bgr
    finally:
        cap.release()
    if not frames:
        raise ImageError(f"{what} {name} is truncated or corrupt (no frame could be decoded)")
    return Clip(_check_frames(frames, name, what), fps if fps and 0 < fps < 10_000 else None)


def pack(clip: Clip, *, image_format: str = "png") -> bytes:
    """The station's container for a clip: an uncompressed zip of its frames and ``clip.json``.
    Frames that came as files keep their original bytes (``frame_bytes``) where given through
    :func:`pack_files`; frames from memory are written as PNG (lossless)."""
    files = []
    for i, frame in enumerate(clip.frames):
        ok, buf = cv2.imencode(f".{image_format}", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        if not ok:
            raise ImageError(f"frame {i + 1} of the clip could not be encoded")
        files.append((f"{i:03d}.{image_format}", buf.tobytes()))
    return pack_files(files, fps=clip.fps, forces=clip.forces)


def pack_files(
    files: list[tuple[str, bytes]], *, fps: float | None = None, forces: list[float] | None = None
) -> bytes:
    """A container of frames given as ``(name, original file bytes)`` in time order."""
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_STORED) as z:
        for n, data in files:
            z.writestr(zipfile.ZipInfo(n, date_time=(1980, 1, 1, 0, 0, 0)), data)
        index = {"names": [n for n, _ in files], "fps": fps, "forces": forces}
        z.writestr(zipfile.ZipInfo(INDEX_NAME, date_time=(1980, 1, 1, 0, 0, 0)), json.dumps(index))
    return out.getvalue()


def unpack_to(data: bytes, folder: str | os.PathLike) -> list[Path]:
    """Write a container's frames (with their original names and bytes) and its ``clip.json``
    into ``folder``: the frame folder it was packed from. Returns the frame paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        for info in z.infolist():
            n = Path(info.filename).name  # never a path out of the folder
            if not n:
                continue
            (folder / n).write_bytes(z.read(info))
            if n != INDEX_NAME:
                out.append(folder / n)
    return out


def frame_changes(frames: np.ndarray, size: int = 64) -> np.ndarray:
    """Each frame's mean absolute change from its predecessor (N,), on frames reduced to
    ``size`` px (the first frame: 0)."""
    small = np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames]).astype(
        np.float32
    )
    change = np.zeros(len(frames), np.float32)
    change[1:] = np.abs(np.diff(small, axis=0)).mean(axis=(1, 2, 3))
    return change


def select_frames(frames: np.ndarray, count: int = DEFAULT_FRAMES) -> tuple[list[int], list[int]]:
    """The frames the model reads of a press, as (indices in time order, positions).

    The deepest frame (the last) always; then the frames that change most from their
    predecessor (Octopi's salient frames), ``count`` in all. A position counts back from the
    deepest frame (0) and is capped at :data:`MAX_POSITIONS` - 1, so the frames' timing in the
    press reaches the model; a clip of one frame is today's single frame at position 0."""
    n = len(frames)
    if count < 1:
        raise ValueError("select_frames needs count >= 1")
    if n <= count:
        chosen = list(range(n))
    else:
        change = frame_changes(frames[:-1]) if n > 1 else np.zeros(0)
        order = [int(i) for i in np.argsort(-change, kind="stable")]
        chosen = sorted([*order[: count - 1], n - 1])
    return chosen, [min(n - 1 - i, MAX_POSITIONS - 1) for i in chosen]


def encode_png(frame: np.ndarray) -> bytes:
    """A frame (uint8 RGB) as PNG bytes."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ImageError("a frame of the clip could not be encoded")
    return buf.tobytes()


def for_store(source: str | os.PathLike | bytes, *, what: str = "tactile clip") -> tuple[bytes, bytes, dict]:
    """What the store keeps of a clip: (the contact frame as PNG, the clip's bytes, its info).

    The clip is read and checked whole first (:func:`read_clip`), so nothing of a bad clip is
    stored. A video keeps its own bytes; a frame folder becomes the container of its frames'
    own bytes. ``info``: frames, fps, width, height, and ``format`` ("video" or "frames")."""
    return read_for_store(source, what=what)[:3]


def read_for_store(
    source: str | os.PathLike | bytes, *, what: str = "tactile clip"
) -> tuple[bytes, bytes, dict, Clip]:
    """:func:`for_store` and the clip it read, for a caller that also encodes it (one decode).

    The store keeps the clip as it was given, whole (a press and its release too), with the
    info of what it holds; the contact frame and the clip returned are the press as it is read
    (:func:`as_press`: cut at its deepest frame), which is also how it is read back."""
    if isinstance(source, bytes | bytearray | memoryview):
        data = bytes(source)
        whole = _read_any(data, what)
    else:
        path = Path(source)
        whole = _read_any(path, what)
        if path.is_dir():
            data = pack_files(
                list(zip(whole.names, whole.files, strict=True)), fps=whole.fps, forces=whole.forces
            )
        else:
            data = path.read_bytes()
    clip = as_press(whole)
    info = {**whole.info(), "format": "frames" if data[:4] == _ZIP_MAGIC else "video"}
    return encode_png(clip.contact), data, info, clip
