"""Image loading with clear errors: every bad file becomes one :class:`ImageError` sentence.

Images are returned as ``uint8`` arrays of shape (H, W, 3) in RGB order. The header is checked
before any pixel is decoded, so a decompression bomb costs nothing.
"""

from __future__ import annotations

import io
import os
import warnings
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from vitatouch.errors import ImageError, one_line

#: File suffixes treated as images when a folder is read (press folders, frame folders).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
#: Largest image accepted, in pixels (a 12-megapixel camera frame fits with room to spare).
MAX_PIXELS = 40_000_000
#: Fewer pixels a side than this carry nothing the encoders can read (they resize to 224-240):
#: a 1x1 image would get a full verdict made of one colour.
MIN_SIDE = 32
#: Largest file accepted, in bytes.
MAX_FILE_BYTES = 200 * 1024 * 1024

_GREY_MODES = {"1", "L", "LA", "La", "I", "I;16", "I;16B", "I;16L", "I;16N", "F"}


def load_rgb(
    source: str | os.PathLike | bytes,
    *,
    what: str = "image",
    max_pixels: int = MAX_PIXELS,
    allow_grey: bool = True,
    min_side: int = MIN_SIDE,
    name: str | None = None,
) -> np.ndarray:
    """Read an image file (any format Pillow reads) as 8-bit RGB.

    Args:
        source: a path, or the file's bytes.
        what: how to name the image in error messages ("tactile image", "background").
        max_pixels: refuse images with more pixels than this, before decoding them.
        min_side: refuse images with fewer pixels than this on either side.
        name: how to name the file in error messages when ``source`` is bytes (default
            "(uploaded file)").
        allow_grey: when False, a single-channel image is refused (a tactile image needs the three
            colour channels that photometric stereo reads); when True it is replicated to RGB.

    Returns:
        ``uint8`` array (H, W, 3), RGB, with EXIF orientation applied.

    Raises:
        ImageError: the file is missing, empty, not an image, truncated, too large, too small, or
            grey where colour is required.
    """
    read_as, data = _read_bytes(source, what)
    name = name or read_as
    img = open_image(data, what=what, name=name, max_pixels=max_pixels, min_side=min_side)
    with warnings.catch_warnings():
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        mode = img.mode
        if mode in _GREY_MODES and not allow_grey:
            raise ImageError(
                f"{what} {name} is a single-channel ({mode}) image; a tactile image needs its "
                "three colour channels"
            )
        if mode in {"P", "PA"} and not allow_grey:
            # A palette keeps at most 256 colours: the shading that encodes the gel's slopes is
            # quantised away, and a reconstruction from it is wrong without looking wrong.
            raise ImageError(
                f"{what} {name} is a palette image; a tactile image needs full "
                "colour (save it as PNG RGB or JPEG)"
            )
        try:
            if img.format in {"PNG", "TIFF"} and _is_16bit_colour(img):
                return _decode_16bit_colour(data, name, what)
            img = ImageOps.exif_transpose(img)
            if img.mode.startswith("I;16"):
                # Pillow's convert() clips 16-bit grey to 0..255 (everything above 255 turns
                # white); keep the high byte instead, as for 16-bit colour.
                grey = (np.asarray(img).astype(np.uint16) >> 8).astype(np.uint8)
                arr = np.repeat(grey[..., None], 3, axis=2)
            else:
                rgb = img.convert("RGB")
                arr = np.asarray(rgb, dtype=np.uint8)
        except (
            OSError,
            ValueError,
            SyntaxError,
            AttributeError,
            EOFError,
            Image.DecompressionBombError,
        ) as exc:
            raise ImageError(f"{what} {name} is truncated or corrupt ({one_line(exc)})") from None
    return np.ascontiguousarray(arr)


def open_image(
    data: bytes,
    *,
    what: str = "image",
    name: str = "(uploaded file)",
    max_pixels: int = MAX_PIXELS,
    min_side: int = MIN_SIDE,
) -> Image.Image:
    """Open an image file's header, no pixel decoded, and refuse it if it is not an image, or too
    large or too small: the check every path an image enters the station by runs first (a
    140 KB PNG can claim 144 megapixels, 2 GB of memory once decoded).

    Raises:
        ImageError: not an image, a corrupt header, more than ``max_pixels`` pixels, or fewer
            than ``min_side`` on a side.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        try:
            img = Image.open(io.BytesIO(data))
        except (Image.DecompressionBombError, Image.DecompressionBombWarning):
            # Pillow refuses headers of ~90+ megapixels before anything is decoded.
            raise ImageError(
                f"{what} {name} is larger than the {max_pixels / 1e6:.0f}-megapixel limit"
            ) from None
        except UnidentifiedImageError:
            raise ImageError(f"{what} {name} is not an image this station can read") from None
        except (OSError, ValueError, SyntaxError, AttributeError, EOFError) as exc:
            # A file that starts like an image and breaks in its header (Pillow's chunk readers
            # raise all of these on garbage).
            raise ImageError(f"{what} {name} is truncated or corrupt ({one_line(exc)})") from None
    width, height = img.size
    if width < 1 or height < 1:
        raise ImageError(f"{what} {name} has no pixels")
    if min(width, height) < min_side:
        raise ImageError(
            f"{what} {name} is {width}x{height} pixels; the model needs at least {min_side} on each side"
        )
    if width * height > max_pixels:
        raise ImageError(
            f"{what} {name} is {width}x{height} pixels; the limit is {max_pixels / 1e6:.0f} megapixels"
        )
    return img


def _read_bytes(source: str | os.PathLike | bytes, what: str) -> tuple[str, bytes]:
    if isinstance(source, bytes | bytearray | memoryview):
        data = bytes(source)
        name = "(uploaded file)"
    else:
        path = Path(source)
        name = str(path)
        if not path.exists():
            raise ImageError(f"{what} {name} does not exist")
        if path.is_dir():
            raise ImageError(f"{what} {name} is a folder, not an image file")
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ImageError(
                f"{what} {name} is {size / 2**20:.0f} MiB; the limit is {MAX_FILE_BYTES / 2**20:.0f} MiB"
            )
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise ImageError(f"{what} {name} cannot be read ({exc.strerror})") from None
    if not data:
        raise ImageError(f"{what} {name} is an empty file")
    return name, data


def _is_16bit_colour(img: Image.Image) -> bool:
    # Pillow opens 48/64-bit PNGs as 8-bit RGB(A) and loses the low bits silently; the PNG header
    # says the true depth, so ask OpenCV to decode those.
    if img.format == "PNG":
        return img.mode in {"RGB", "RGBA"} and _png_bit_depth(img) == 16
    bits = img.info.get("bits") or getattr(img, "bits", None)
    return bool(bits == 16 and img.mode in {"RGB", "RGBA"})


def _png_bit_depth(img: Image.Image) -> int:
    fp = img.fp
    try:
        pos = fp.tell()
        fp.seek(24)
        depth = fp.read(1)[0]
        fp.seek(pos)
        return depth
    except (OSError, IndexError, AttributeError):
        return 8


def _decode_16bit_colour(data: bytes, name: str, what: str) -> np.ndarray:
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None or arr.ndim != 3:
        raise ImageError(f"{what} {name} is truncated or corrupt")
    arr = cv2.cvtColor(arr[..., :3], cv2.COLOR_BGR2RGB)
    if arr.dtype == np.uint16:
        # Keep the high byte: the sensor's 8-bit pipeline is what calibrations are fitted on.
        arr = (arr >> 8).astype(np.uint8)
    return np.ascontiguousarray(arr)


def save_rgb(path: str | os.PathLike, image: np.ndarray, *, quality: int = 95) -> None:
    """Write an RGB ``uint8`` image; the format follows the suffix (.png, .jpg)."""
    path = Path(path)
    img = Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8))
    if path.suffix.lower() in {".jpg", ".jpeg"}:
        img.save(path, quality=quality, subsampling=0)
    else:
        img.save(path)
