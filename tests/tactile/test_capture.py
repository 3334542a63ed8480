"""Frame capture: real OpenCV video files, image folders and a fake sysfs tree; no mocks."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from vitatouch.errors import ImageError, SensorError
from vitatouch.imageio import save_rgb
from vitatouch.tactile.capture import (
    VideoDevice,
    find_device,
    list_video_devices,
    open_source,
    preprocess_frame,
)
from vitatouch.tactile.specs import DIGIT, GELSIGHT_MINI, custom_sensor

# A GelSight-like raw frame: 700x490, so the 1/7 crop cuts exactly 100 px left/right, 70 top/bottom.
RAW_W, RAW_H = 700, 490
RED_BGR, GREEN_BGR = (0, 0, 255), (0, 200, 0)


def gelsight_raw(value: int = 0) -> np.ndarray:
    """BGR frame: a red band inside the part the crop removes, a green centre that it keeps.

    The band stops 10 px short of the crop line so that JPEG's colour bleeding stays outside the
    kept area; ``value`` goes in the blue channel of the centre to tell frames apart.
    """
    frame = np.zeros((RAW_H, RAW_W, 3), np.uint8)
    frame[:60] = frame[-60:] = RED_BGR
    frame[:, :90] = frame[:, -90:] = RED_BGR
    frame[120:-120, 150:-150] = (value, *GREEN_BGR[1:])
    return frame


def digit_raw() -> np.ndarray:
    """BGR 320x240 frame, white in its top-right quadrant: transposing moves it bottom-left."""
    frame = np.zeros((240, 320, 3), np.uint8)
    frame[:120, 160:] = 255
    return frame


def write_video(path: Path, frames: list[np.ndarray], fps: float = 10.0) -> Path:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert writer.isOpened()
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


def write_folder(folder: Path, frames_rgb: list[np.ndarray]) -> Path:
    folder.mkdir()
    for i, frame in enumerate(frames_rgb):
        save_rgb(folder / f"frame_{i:03d}.png", frame)
    return folder


def one_line(exc: pytest.ExceptionInfo) -> str:
    message = str(exc.value)
    assert message and "\n" not in message
    return message


# --- preprocess_frame ------------------------------------------------------------------------


def test_preprocess_gelsight_crops_border_resizes_and_swaps_to_rgb() -> None:
    out = preprocess_frame(gelsight_raw(), GELSIGHT_MINI)
    assert out.shape == (240, 320, 3) and out.dtype == np.uint8
    assert out[..., 0].max() == 0  # no red left: the whole band was cut away
    centre = out[60:-60, 80:-80]
    assert (centre == (0, 200, 0)).all()  # RGB order: green stays in channel 1


def test_preprocess_without_crop_keeps_the_border() -> None:
    uncropped = custom_sensor(width=320, height=240, mm_per_px=0.06, crop_fraction=0.0)
    out = preprocess_frame(gelsight_raw(), uncropped)
    assert out[0, 0, 0] == 255 and out[0, 0, 2] == 0  # red, in RGB order


def test_preprocess_digit_transposes() -> None:
    out = preprocess_frame(digit_raw(), DIGIT)
    assert out.shape == (320, 240, 3)
    assert out[:160, :120].min() == 255  # top-left after the SDK's transpose + vertical flip
    assert out[160:].max() == 0 and out[:, 120:].max() == 0


@pytest.mark.parametrize(
    "frame",
    [
        np.zeros((240, 320), np.uint8),
        np.zeros((240, 320, 4), np.uint8),
        np.zeros((240, 320, 3), np.float32),
        np.zeros((0, 320, 3), np.uint8),
    ],
)
def test_preprocess_rejects_frames_that_are_not_8bit_colour(frame: np.ndarray) -> None:
    with pytest.raises(SensorError) as exc:
        preprocess_frame(frame, GELSIGHT_MINI)
    one_line(exc)


# --- video files -----------------------------------------------------------------------------


def test_video_file_gelsight(tmp_path: Path) -> None:
    video = write_video(tmp_path / "press.avi", [gelsight_raw(v) for v in (0, 100, 200)])
    with open_source(video, GELSIGHT_MINI) as src:
        assert "press.avi" in src.describe
        frames = list(src.frames())
    assert len(frames) == 3
    for frame, value in zip(frames, (0, 100, 200), strict=True):
        assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
        assert frame[..., 0].max() < 40  # the red band is gone (JPEG leaves a little noise)
        centre = frame[60:-60, 80:-80].reshape(-1, 3).mean(axis=0)
        assert np.allclose(centre, (0, 200, value), atol=8)  # B of BGR lands in RGB's channel 2


def test_video_file_digit_transposes(tmp_path: Path) -> None:
    video = write_video(tmp_path / "digit.avi", [digit_raw()] * 2)
    with open_source(str(video), DIGIT) as src:
        frame = src.read()
    assert frame.shape == (320, 240, 3)
    assert frame[10:150, 10:110].mean() > 240 and frame[170:-10].mean() < 15
    assert frame[:, 130:].mean() < 15


def test_video_file_end_and_loop(tmp_path: Path) -> None:
    video = write_video(tmp_path / "two.avi", [gelsight_raw(0), gelsight_raw(200)])
    with open_source(video, GELSIGHT_MINI) as src:
        src.read()
        src.read()
        with pytest.raises(SensorError, match="has no more frames") as exc:
            src.read()
        one_line(exc)
        assert list(src.frames()) == []
    with open_source(video, GELSIGHT_MINI, loop=True) as src:
        blues = [src.read()[120, 160, 2] for _ in range(5)]
    assert [b > 100 for b in blues] == [False, True, False, True, False]


def test_file_that_is_not_a_video(tmp_path: Path) -> None:
    notes = tmp_path / "notes.txt"
    notes.write_text("not a video")
    with pytest.raises(SensorError, match="cannot open video file") as exc:
        open_source(notes, GELSIGHT_MINI)
    one_line(exc)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(SensorError, match="does not exist") as exc:
        open_source(tmp_path / "gone.avi", GELSIGHT_MINI)
    one_line(exc)
    with pytest.raises(SensorError, match="does not exist"):
        open_source("gone.avi", GELSIGHT_MINI)


# --- image folders ---------------------------------------------------------------------------


def test_folder_of_raw_frames_is_preprocessed(tmp_path: Path) -> None:
    raw_rgb = [cv2.cvtColor(gelsight_raw(v), cv2.COLOR_BGR2RGB) for v in (10, 20)]
    folder = write_folder(tmp_path / "raw", raw_rgb)
    (folder / "notes.json").write_text("{}")  # not an image: ignored
    with open_source(folder, GELSIGHT_MINI) as src:
        assert "2 images" in src.describe
        frames = list(src)
    assert len(frames) == 2
    assert frames[0].shape == (240, 320, 3)
    # Same result as a live frame: colour order and crop both hold.
    assert np.array_equal(frames[1], preprocess_frame(gelsight_raw(20), GELSIGHT_MINI))


def test_folder_already_preprocessed(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (240, 320, 3), dtype=np.uint8) for _ in range(3)]
    folder = write_folder(tmp_path / "ready", images)
    with open_source(folder, GELSIGHT_MINI, preprocess=False) as src:
        frames = list(src.frames())
    assert all(np.array_equal(a, b) for a, b in zip(frames, images, strict=True))
    with open_source(folder, DIGIT, preprocess=False) as src, pytest.raises(SensorError) as exc:
        src.read()  # 320x240 frames are not DIGIT's 240x320
    one_line(exc)


def test_folder_is_read_in_name_order_and_loops(tmp_path: Path) -> None:
    folder = tmp_path / "order"
    folder.mkdir()
    for name, value in (("b.png", 2), ("a.png", 1), ("c.png", 3)):
        save_rgb(folder / name, np.full((240, 320, 3), value, np.uint8))
    with open_source(folder, GELSIGHT_MINI, preprocess=False, loop=True) as src:
        values = [int(src.read()[0, 0, 0]) for _ in range(7)]
    assert values == [1, 2, 3, 1, 2, 3, 1]


def test_grab_background_averages_and_rounds(tmp_path: Path) -> None:
    values = (10, 20, 31, 200)
    images = [np.full((240, 320, 3), v, np.uint8) for v in values]
    images[1][0, 0] = (0, 255, 7)
    folder = write_folder(tmp_path / "bg", images)
    with open_source(folder, GELSIGHT_MINI, preprocess=False) as src:
        background = src.grab_background(n_frames=3)
        assert background.dtype == np.uint8 and background.shape == (240, 320, 3)
        assert (background[1:] == 20).all()  # (10 + 20 + 31) / 3 = 20.33
        assert background[0, 0].tolist() == [14, 99, 16]  # 13.67, 98.67, 16.0
        assert src.read()[0, 0, 0] == 200  # the background used exactly three frames
        with pytest.raises(SensorError, match="no more frames"):
            src.grab_background(n_frames=2)
        with pytest.raises(ValueError):
            src.grab_background(n_frames=0)


def test_folder_with_corrupt_image(tmp_path: Path) -> None:
    folder = write_folder(tmp_path / "bad", [np.zeros((240, 320, 3), np.uint8)])
    good = (folder / "frame_000.png").read_bytes()
    (folder / "frame_001.png").write_bytes(good[: len(good) // 2])  # truncated mid-file
    with open_source(folder, GELSIGHT_MINI, preprocess=False) as src:
        src.read()
        with pytest.raises(ImageError) as exc:
            src.read()
    assert "frame_001.png" in one_line(exc)


def test_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(SensorError, match="holds no images") as exc:
        open_source(tmp_path / "empty", GELSIGHT_MINI)
    one_line(exc)


def test_closed_source(tmp_path: Path) -> None:
    folder = write_folder(tmp_path / "one", [np.zeros((240, 320, 3), np.uint8)])
    src = open_source(folder, GELSIGHT_MINI, preprocess=False)
    src.close()
    src.close()  # twice is fine
    with pytest.raises(SensorError, match="closed"):
        src.read()


# --- devices ---------------------------------------------------------------------------------


@pytest.fixture
def sysfs(tmp_path: Path) -> Path:
    root = tmp_path / "video4linux"
    names = {
        "video0": "GelSight Mini R0B 2BNK-CFGW",
        "video1": "GelSight Mini R0B 2BNK-CFGW",
        "video2": "DIGIT: DIGIT",
        "video10": "Integrated Camera: Integrated C",
    }
    for node, name in names.items():
        (root / node).mkdir(parents=True)
        (root / node / "name").write_text(name + "\n")
    (root / "v4l-subdev0").mkdir()  # not a video node
    (root / "videoX").mkdir()
    return root


def test_list_video_devices(sysfs: Path, tmp_path: Path) -> None:
    devices = list_video_devices(sysfs)
    assert [d.index for d in devices] == [0, 1, 2, 10]  # numeric order, not 0, 1, 10, 2
    assert devices[3] == VideoDevice(10, "/dev/video10", "Integrated Camera: Integrated C")
    assert list_video_devices(tmp_path / "nowhere") == []


def test_find_device(sysfs: Path) -> None:
    devices = list_video_devices(sysfs)
    assert find_device("GelSight Mini", devices).index == 0  # first of the two nodes
    assert find_device("gelsight mini", devices).index == 0
    assert find_device("digit", devices).path == "/dev/video2"
    assert find_device("DIGIT", list(reversed(devices))).index == 2
    with pytest.raises(SensorError) as exc:
        find_device("Taxim", devices)
    message = one_line(exc)
    assert "Taxim" in message and "/dev/video10 (Integrated Camera: Integrated C)" in message
    assert "DIGIT: DIGIT" in message
    with pytest.raises(SensorError, match="found: none"):
        find_device("DIGIT", [])
    with pytest.raises(SensorError):
        find_device("  ", devices)  # a blank name would match everything


@pytest.mark.parametrize("source", [97, "97", "/dev/video97"])
def test_device_that_does_not_open(source: int | str) -> None:
    with pytest.raises(SensorError) as exc:
        open_source(source, GELSIGHT_MINI, timeout_s=0.5)
    message = one_line(exc)
    assert "cannot open video device" in message and "97" in message


def test_device_name_that_matches_nothing() -> None:
    with pytest.raises(SensorError, match="no video device named like") as exc:
        open_source("No Such Sensor", DIGIT)
    one_line(exc)


def test_dev_path_that_is_not_a_video_node() -> None:
    with pytest.raises(SensorError, match="not a video device"):
        open_source("/dev/null", DIGIT)


def test_a_real_digit_frame_plays_as_a_digit_recording_and_is_its_own_background(tmp_path: Path) -> None:
    from tests.realdata import DIGIT_BACKGROUND
    from vitatouch.imageio import load_rgb
    from vitatouch.tactile.difference import difference_image

    real = load_rgb(DIGIT_BACKGROUND)
    assert real.shape == (*DIGIT.shape, 3)  # DIGIT's portrait frame: 320 tall, 240 wide
    folder = tmp_path / "digit"
    folder.mkdir()
    (folder / DIGIT_BACKGROUND.name).write_bytes(DIGIT_BACKGROUND.read_bytes())
    with open_source(folder, DIGIT, preprocess=False, loop=True) as src:
        background = src.grab_background(n_frames=3)
        frame = src.read()
    assert np.array_equal(frame, real) and np.array_equal(background, real)
    assert np.abs(difference_image(frame, background).astype(int) - 128).max() <= 1
    # The same frame as a GelSight Mini's is the wrong shape and is refused in one line.
    with open_source(folder, GELSIGHT_MINI, preprocess=False) as src, pytest.raises(SensorError) as exc:
        src.read()
    one_line(exc)
