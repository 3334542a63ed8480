"""Content-addressed blob store: each file once, under ``blobs/ab/cdef...`` by its sha256.

Writes are atomic (temp file in the same folder, fsync, rename), so a reader never sees half a
file. The database row for a blob is committed only after its file is in place: a crash between
the two leaves at most a file without a row (found by :meth:`BlobStore.orphans`), never a row
pointing at nothing.
"""

from __future__ import annotations

import errno
import hashlib
import io
import os
import re
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from storage.errors import IntegrityProblem, StorageError

_SHA = re.compile(r"^[0-9a-f]{64}$")
_UMASK = os.umask(0)
os.umask(_UMASK)
#: Largest image the store accepts, in pixels (checked from the header, before decoding).
MAX_PIXELS = 40_000_000
#: Fewer pixels a side than this is no image of a part (vitatouch.imageio.MIN_SIDE: the
#: model's encoders read nothing from it); refused on arrival, like a file that is no image.
MIN_SIDE = 32
MAX_BYTES = 200 * 1024 * 1024
#: Most frames a press clip may hold (vitatouch.tactile.clip.MAX_CLIP_FRAMES, which reads it).
MAX_CLIP_FRAMES = 300
#: The index of the station's clip container (vitatouch.tactile.clip.INDEX_NAME).
CLIP_INDEX = "clip.json"
_ZIP_MAGIC = b"PK\x03\x04"


@dataclass(frozen=True)
class BlobInfo:
    sha256: str
    size: int
    format: str
    width: int | None
    height: int | None


def inspect_image(data: bytes, *, what: str = "image", sha256: str | None = None) -> BlobInfo:
    """Check that ``data`` is a whole, decodable image of sane size; return its description.

    Raises:
        StorageError: empty, not an image, truncated, too large or too small.
    """
    import warnings

    from PIL import Image, UnidentifiedImageError

    if not data:
        raise StorageError(f"{what} is an empty file")
    if len(data) > MAX_BYTES:
        raise StorageError(f"{what} is {len(data) / 2**20:.0f} MiB; the limit is "
                           f"{MAX_BYTES / 2**20:.0f} MiB")
    with warnings.catch_warnings():
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        try:
            img = Image.open(io.BytesIO(data))
            width, height = img.size
            if width * height > MAX_PIXELS:
                raise StorageError(f"{what} is {width}x{height} pixels; the limit is "
                                   f"{MAX_PIXELS / 1e6:.0f} megapixels")
            if min(width, height) < MIN_SIDE:
                raise StorageError(f"{what} is {width}x{height} pixels; the model needs at least "
                                   f"{MIN_SIDE} on each side")
            img.load()  # decodes fully: a truncated file fails here, not later in the model
        except (Image.DecompressionBombError, Image.DecompressionBombWarning):
            raise StorageError(f"{what} is larger than the {MAX_PIXELS / 1e6:.0f}-megapixel "
                               "limit") from None
        except UnidentifiedImageError:
            raise StorageError(f"{what} is not an image") from None
        except (OSError, ValueError, SyntaxError) as exc:
            raise StorageError(f"{what} is truncated or corrupt ({exc})") from None
    fmt = (img.format or "bin").lower()
    return BlobInfo(sha256 or hashlib.sha256(data).hexdigest(), len(data), fmt, width, height)


def video_kind(data: bytes) -> str | None:
    """A video container's file extension by its magic bytes (mp4, mov for QuickTime, avi, mkv
    for Matroska and WebM), or None."""
    if data[4:8] == b"ftyp":
        return "mov" if data[8:12] == b"qt  " else "mp4"
    if data[4:8] in (b"moov", b"mdat", b"wide", b"free"):  # QuickTime without a file type box
        return "mov"
    if data[:4] == b"RIFF" and data[8:12] == b"AVI ":
        return "avi"
    if data[:4] == b"\x1aE\xdf\xa3":
        return "mkv"
    return None


def clip_kind(data: bytes) -> str | None:
    """"frames" (the station's container of frame files), "video", or None: not a clip."""
    if data[:4] == _ZIP_MAGIC:
        return "frames"
    return "video" if video_kind(data) else None


def clip_names(data: bytes, *, what: str = "the clip container") -> list[str]:
    """The frame file names a clip container's index lists, in time order.

    Raises:
        StorageError: not a whole container, no index, or an index naming no or missing frames.
    """
    import json
    import zipfile

    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            members = set(z.namelist())
            index = json.loads(z.read(CLIP_INDEX))
            names = index.get("names") if isinstance(index, dict) else None
            if not isinstance(names, list) or not names or \
                    not all(isinstance(n, str) for n in names):
                raise StorageError(f"{what}'s index names no frames")
            missing = [n for n in names if n not in members]
            if missing:
                raise StorageError(f"{what} lacks its frame {missing[0]!r}")
            # Its named frames and its index, uncompressed, and nothing else: a member no index
            # names (or a deflated one) could unpack to gigabytes that export would write out.
            known = {*names, CLIP_INDEX}
            for info in z.infolist():
                if info.is_dir():
                    continue
                if info.filename not in known:
                    raise StorageError(f"{what} holds {info.filename!r}, which its index does not name")
                if info.compress_type != zipfile.ZIP_STORED:
                    raise StorageError(f"{what} has a compressed member ({info.filename!r}); a clip "
                                       "container is stored uncompressed")
            bad = z.testzip()  # every member's checksum: a truncated or damaged container fails
            if bad is not None:
                raise StorageError(f"{what}'s {bad!r} is damaged")
    except KeyError:
        raise StorageError(f"{what} is a clip container without its {CLIP_INDEX}") from None
    except (zipfile.BadZipFile, ValueError, EOFError, OSError) as exc:
        raise StorageError(f"{what} is a damaged clip container ({exc.__class__.__name__})") from None
    return names


def inspect_clip(data: bytes, info: dict | None, *, what: str = "tactile clip",
                 sha256: str | None = None) -> BlobInfo:
    """Check a press clip cheaply (the store decodes no video): a video container by its magic
    bytes, or the station's container whose index names frames it holds; and ``info`` (what
    the reader that decoded it found: frames >= 1, fps, width, height). Returns its blob's
    description (format ``clip-video`` or ``clip-frames``, the frames' width and height).

    Raises:
        StorageError: empty, too large, not a clip, a damaged container, or info that does not
            describe a press.
    """
    if not data:
        raise StorageError(f"{what} is an empty file")
    if len(data) > MAX_BYTES:
        raise StorageError(f"{what} is {len(data) / 2**20:.0f} MiB; the limit is "
                           f"{MAX_BYTES / 2**20:.0f} MiB")
    kind = clip_kind(data)
    if kind is None:
        raise StorageError(f"{what} is neither a video (mp4, mov, avi, mkv) nor a clip container")
    if not isinstance(info, dict):
        raise StorageError(f"{what} comes without its info (frames, fps, width, height)")
    frames = info.get("frames")
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise StorageError(f"{what} needs a frame count of at least 1, got {frames!r}")
    if frames > MAX_CLIP_FRAMES:
        raise StorageError(f"{what} has {frames} frames; a press clip may have at most "
                           f"{MAX_CLIP_FRAMES}")
    fps = info.get("fps")
    if fps is not None and (isinstance(fps, bool) or not isinstance(fps, int | float)
                            or not 0 < fps < 10_000):
        raise StorageError(f"{what} has a frame rate of {fps!r}; give a positive rate or none")
    size = []
    for side in ("width", "height"):
        v = info.get(side)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < MIN_SIDE):
            raise StorageError(f"{what} has a frame {side} of {v!r}; the model needs at least "
                               f"{MIN_SIDE}")
        size.append(v)
    if kind == "frames":
        names = clip_names(data, what=what)
        if len(names) != frames:
            raise StorageError(f"{what} holds {len(names)} frames but its info says {frames}")
    return BlobInfo(sha256 or hashlib.sha256(data).hexdigest(), len(data), f"clip-{kind}",
                    size[0], size[1])


class BlobStore:
    """Files by sha256 under ``root``.

    Args:
        root: the ``blobs`` folder (created when missing).
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, sha256: str) -> Path:
        if not _SHA.match(sha256):
            raise StorageError(f"not a sha256: {sha256!r}")
        return self.root / sha256[:2] / sha256[2:]

    def exists(self, sha256: str) -> bool:
        return self.path(sha256).is_file()

    def put(self, data: bytes, sha256: str | None = None) -> str:
        """Store bytes (once); return their sha256. Atomic, and durable when it returns.

        Raises:
            StorageError: the disk is full or not writable (nothing is left behind).
        """
        digest = sha256 or hashlib.sha256(data).hexdigest()
        final = self.path(digest)
        if final.is_file() and final.stat().st_size == len(data):
            # Touched, so a sweep of old orphans never takes a file a writer is about to use.
            try:
                os.utime(final)
            except OSError:
                pass
            return digest
        final.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=final.parent)
        try:
            # mkstemp makes 0600 files; blobs are shared read-only data (backups, other
            # stations' workers), so give them the usual file mode.
            os.fchmod(fd, 0o644 & ~_UMASK)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, final)
            fsync_dir(final.parent)
        except OSError as exc:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            if exc.errno == errno.ENOSPC:
                raise StorageError("the disk is full: the image was not saved") from None
            raise StorageError(f"cannot write to the blob store ({exc.strerror})") from None
        return digest

    def read(self, sha256: str, *, verify: bool = False) -> bytes:
        """The blob's bytes; with ``verify``, refuse bytes whose hash is not their name."""
        p = self.path(sha256)
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            raise IntegrityProblem(f"blob {sha256[:12]} is missing from {self.root}") from None
        if verify and hashlib.sha256(data).hexdigest() != sha256:
            raise IntegrityProblem(f"blob {sha256[:12]} does not match its hash (tampered?)")
        return data

    def __iter__(self) -> Iterator[str]:
        for sub in sorted(self.root.iterdir()) if self.root.is_dir() else ():
            if sub.is_dir() and len(sub.name) == 2:
                for f in sorted(sub.iterdir()):
                    if not f.name.startswith(".tmp-") and _SHA.match(sub.name + f.name):
                        yield sub.name + f.name

    def orphans(self, known: set[str]) -> list[str]:
        """Blobs on disk that no row refers to (left by a crash between file and commit)."""
        return [sha for sha in self if sha not in known]

    def temp_files(self) -> list[Path]:
        """Half-written temp files (from a crash mid-write); safe to delete."""
        return sorted(self.root.glob("*/.tmp-*"))

    def sweep(self, known: set[str], *, min_age_s: float = 60.0) -> dict:
        """Delete orphan blobs and temp files older than ``min_age_s`` (a crash's leftovers).

        Younger files are kept: another process may have just written one and not yet
        committed its row (files go to disk before the row, never after).
        """
        import time

        cutoff = time.time() - min_age_s
        removed = {"orphan_files": [], "temp_files": []}
        for kind, paths in (
            ("orphan_files", [self.path(sha) for sha in self.orphans(known)]),
            ("temp_files", self.temp_files()),
        ):
            for p in paths:
                try:
                    if p.stat().st_mtime <= cutoff:
                        p.unlink()
                        removed[kind].append(p.name if kind == "temp_files" else p.parent.name + p.name)
                except FileNotFoundError:
                    continue
        return removed


def fsync_dir(path: Path) -> None:
    # The rename is durable only once the directory entry is on disk.
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
