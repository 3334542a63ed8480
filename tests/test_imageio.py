"""vitatouch.imageio.load_rgb on real files of every format, and every way a file can be bad."""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from vitatouch.errors import ImageError
from vitatouch.imageio import load_rgb, save_rgb

RNG = np.random.default_rng(0)
#: A smooth colour image (compresses lossily without large errors) and a noisy one (for lossless).
_XX, _YY = np.meshgrid(np.linspace(20, 230, 48), np.linspace(40, 200, 32))
SMOOTH = np.stack([_XX, _YY, np.full((32, 48), 120.0)], axis=-1).astype(np.uint8)
NOISY = RNG.integers(0, 256, (32, 48, 3), dtype=np.uint8)


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return (
        struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    )


def png_header_only(width: int, height: int) -> bytes:
    """A PNG that claims ``width`` x ``height`` 8-bit grey pixels but holds almost no data.

    A decoder that trusted the header would allocate width*height bytes before finding out.
    """
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(b"\x00" * 64))
        + _png_chunk(b"IEND", b"")
    )


# --------------------------------------------------------------------------------------------
# Good files


@pytest.mark.parametrize(
    ("fmt", "suffix", "lossless"),
    [
        ("PNG", ".png", True),
        ("JPEG", ".jpg", False),
        ("BMP", ".bmp", True),
        ("WEBP", ".webp", False),
        ("TIFF", ".tif", True),
    ],
    ids=["png", "jpeg", "bmp", "webp", "tiff"],
)
def test_reads_common_formats(tmp_path: Path, fmt: str, suffix: str, lossless: bool) -> None:
    src = NOISY if lossless else SMOOTH
    path = tmp_path / f"frame{suffix}"
    Image.fromarray(src).save(path, format=fmt, **({} if lossless else {"quality": 95}))
    out = load_rgb(path)
    assert out.dtype == np.uint8
    assert out.shape == src.shape
    assert out.flags.c_contiguous
    err = np.abs(out.astype(int) - src.astype(int))
    if lossless:
        assert err.max() == 0
    else:
        assert err.mean() < 3.0  # lossy, but the same picture (channel order kept)


def test_reads_bytes_and_keeps_rgb_order() -> None:
    red = np.zeros((8, 8, 3), np.uint8)
    red[..., 0] = 255
    ok, buf = cv2.imencode(".png", red[..., ::-1])  # OpenCV writes BGR
    assert ok
    out = load_rgb(buf.tobytes(), min_side=1)
    assert (out[..., 0] == 255).all() and (out[..., 1:] == 0).all()


def test_save_rgb_round_trip(tmp_path: Path) -> None:
    save_rgb(tmp_path / "a.png", NOISY)
    assert np.array_equal(load_rgb(tmp_path / "a.png"), NOISY)
    save_rgb(tmp_path / "a.jpg", SMOOTH)
    assert np.abs(load_rgb(tmp_path / "a.jpg").astype(int) - SMOOTH).mean() < 3.0


def test_palette_image_converts_to_rgb_but_not_as_a_tactile_image(tmp_path: Path) -> None:
    palette_img = Image.fromarray(SMOOTH).quantize(colors=16)
    assert palette_img.mode == "P"
    palette_img.save(tmp_path / "p.png")
    with pytest.raises(ImageError, match="palette image"):
        load_rgb(tmp_path / "p.png", what="tactile image", allow_grey=False)
    out = load_rgb(tmp_path / "p.png")
    assert out.shape == SMOOTH.shape and out.dtype == np.uint8
    assert np.array_equal(out, np.asarray(palette_img.convert("RGB")))
    assert len(np.unique(out.reshape(-1, 3), axis=0)) <= 16


def test_rgba_image_drops_alpha(tmp_path: Path) -> None:
    rgba = np.concatenate([NOISY, np.full((32, 48, 1), 7, np.uint8)], axis=2)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    out = load_rgb(tmp_path / "a.png", allow_grey=False)
    assert out.shape == (32, 48, 3)
    assert np.array_equal(out, NOISY)


def test_16bit_colour_png_keeps_the_high_byte(tmp_path: Path) -> None:
    rgb16 = RNG.integers(0, 65536, (20, 30, 3), dtype=np.uint16)
    ok, buf = cv2.imencode(".png", rgb16[..., ::-1])  # BGR, 16 bits per channel
    assert ok
    path = tmp_path / "deep.png"
    path.write_bytes(buf.tobytes())
    out = load_rgb(path, allow_grey=False, min_side=1)
    assert out.dtype == np.uint8 and out.shape == (20, 30, 3)
    assert np.array_equal(out, (rgb16 >> 8).astype(np.uint8))


def test_16bit_rgba_png_keeps_the_high_byte(tmp_path: Path) -> None:
    bgra16 = RNG.integers(0, 65536, (10, 12, 4), dtype=np.uint16)
    ok, buf = cv2.imencode(".png", bgra16)
    assert ok
    out = load_rgb(buf.tobytes(), min_side=1)
    assert np.array_equal(out, (bgra16[..., 2::-1] >> 8).astype(np.uint8))


def test_grey_image_is_replicated_when_allowed(tmp_path: Path) -> None:
    grey = NOISY[..., 0]
    Image.fromarray(grey, "L").save(tmp_path / "g.png")
    out = load_rgb(tmp_path / "g.png", allow_grey=True)
    assert out.shape == (32, 48, 3)
    for c in range(3):
        assert np.array_equal(out[..., c], grey)


def test_16bit_grey_keeps_the_high_byte_when_allowed(tmp_path: Path) -> None:
    grey16 = np.array([[0, 255, 256, 1000, 40000, 65535]] * 4, np.uint16)
    ok, buf = cv2.imencode(".png", grey16)
    assert ok
    (tmp_path / "g16.png").write_bytes(buf.tobytes())
    out = load_rgb(tmp_path / "g16.png", allow_grey=True, min_side=1)
    assert out.shape == (4, 6, 3)
    expected = (grey16 >> 8).astype(np.uint8)  # [0, 0, 1, 3, 156, 255], not clipped to white
    for c in range(3):
        assert np.array_equal(out[..., c], expected)


# --------------------------------------------------------------------------------------------
# Bad files: each a one-line ImageError naming the file


def _write(data: bytes) -> Callable[[Path], Path]:
    def make(tmp_path: Path) -> Path:
        path = tmp_path / "input.png"
        path.write_bytes(data)
        return path

    return make


def _encoded(suffix: str, image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(suffix, image)
    assert ok
    return buf.tobytes()


def _grey_png(tmp_path: Path) -> Path:
    Image.fromarray(NOISY[..., 0], "L").save(tmp_path / "grey.png")
    return tmp_path / "grey.png"


def _grey16_png(tmp_path: Path) -> Path:
    (tmp_path / "grey16.png").write_bytes(_encoded(".png", RNG.integers(0, 65536, (16, 16), dtype=np.uint16)))
    return tmp_path / "grey16.png"


def _truncated(suffix: str) -> Callable[[Path], Path]:
    def make(tmp_path: Path) -> Path:
        big = RNG.integers(0, 256, (120, 160, 3), dtype=np.uint8)
        data = _encoded(suffix, big)
        path = tmp_path / f"cut{suffix}"
        path.write_bytes(data[: len(data) // 2])
        return path

    return make


def _folder(tmp_path: Path) -> Path:
    (tmp_path / "frames.png").mkdir()
    return tmp_path / "frames.png"


BAD_CASES = [
    # (id, make the file, allow_grey, words the message must hold)
    ("text", _write(b"this is not an image, just some text\n" * 20), True, "not an image"),
    ("empty", _write(b""), True, "empty"),
    ("missing", lambda tmp_path: tmp_path / "nowhere.png", True, "does not exist"),
    ("folder", _folder, True, "folder"),
    ("truncated-png", _truncated(".png"), True, "truncated"),
    ("truncated-jpeg", _truncated(".jpg"), True, "truncated"),
    ("grey-refused", _grey_png, False, "single-channel"),
    ("grey16-refused", _grey16_png, False, "single-channel"),
    ("20000x20000", _write(png_header_only(20000, 20000)), True, "megapixel"),
    ("7000x7000-over-limit", _write(png_header_only(7000, 7000)), True, "megapixels"),
]


@pytest.mark.parametrize(
    ("make", "allow_grey", "words"), [c[1:] for c in BAD_CASES], ids=[c[0] for c in BAD_CASES]
)
def test_bad_file_is_one_line_image_error(
    tmp_path: Path, make: Callable[[Path], Path], allow_grey: bool, words: str
) -> None:
    path = make(tmp_path)
    with pytest.raises(ImageError) as info:
        load_rgb(path, what="tactile image", allow_grey=allow_grey, min_side=1)
    msg = str(info.value)
    assert "\n" not in msg
    assert str(path) in msg
    assert msg.startswith("tactile image ")
    assert words in msg


def test_huge_header_is_refused_without_decoding(tmp_path: Path) -> None:
    import time

    path = tmp_path / "bomb.png"
    path.write_bytes(png_header_only(20000, 20000))
    t0 = time.perf_counter()
    with pytest.raises(ImageError):
        load_rgb(path)
    assert time.perf_counter() - t0 < 0.5  # 400 megapixels were never allocated


def test_max_pixels_is_a_parameter(tmp_path: Path) -> None:
    Image.fromarray(NOISY).save(tmp_path / "a.png")  # 48x32 = 1536 pixels
    assert load_rgb(tmp_path / "a.png", max_pixels=1536).shape == (32, 48, 3)
    with pytest.raises(ImageError, match="48x32"):
        load_rgb(tmp_path / "a.png", max_pixels=1535)


def test_uploaded_bytes_are_named_in_errors() -> None:
    with pytest.raises(ImageError, match=r"^background \(uploaded file\) is an empty file$"):
        load_rgb(b"", what="background")
    with pytest.raises(ImageError, match=r"\(uploaded file\) is not an image"):
        load_rgb(b"GIF? no")


@pytest.mark.parametrize("size", [(1, 1), (31, 200), (200, 20)])
def test_an_image_too_small_for_the_encoders_is_refused_in_one_line(tmp_path: Path, size) -> None:
    """A 1x1 upload once got a full verdict ("DEFECT 66%"): under 32 pixels a side it is refused,
    on arrival (the store's check) and when read, with the reason."""
    from storage.blobs import inspect_image
    from storage.errors import StorageError

    path = tmp_path / "tiny.png"
    Image.fromarray(np.zeros((size[1], size[0], 3), np.uint8)).save(path)
    with pytest.raises(ImageError, match=rf"{size[0]}x{size[1]} pixels; the model needs at least 32"):
        load_rgb(path, what="RGB image")
    with pytest.raises(StorageError, match="needs at least 32 on each side"):
        inspect_image(path.read_bytes(), what="RGB image")
    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(path)
    assert load_rgb(path).shape == (32, 32, 3)
