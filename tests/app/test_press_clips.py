"""Touch as a press (issue 22), the station's side: *Capture press* records the press as a clip
(first contact to the deepest frame, capped), Inspect and the robot's ``/inspect`` take a clip
beside or instead of the tactile image, and a bad clip is one line that stores nothing."""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from app.capture import SensorRegistry, SensorSession
from tests.app.helpers import handler, png
from vitatouch.errors import ImageError, SensorError, VitaTouchError
from vitatouch.tactile.capture import PressRecorder, TactileSource, average_frames, record_press
from vitatouch.tactile.clip import Clip, pack, read_clip
from vitatouch.tactile.contact import ball_imprint
from vitatouch.tactile.optics import Optics, render_background, render_tactile
from vitatouch.tactile.specs import GELSIGHT_MINI as SPEC

# -- generated presses ---------------------------------------------------------------------------


def _render(depths, *, noise: float = 3.0, seed: int = 0, radius_mm: float = 2.0) -> list[np.ndarray]:
    """A ball pressed into a GelSight Mini's gel ``depths`` mm deep, one frame per depth (0: the
    untouched gel), with the sensor's noise."""
    optics, rng = Optics(noise_std=noise), np.random.default_rng(seed)
    return [
        render_tactile(
            ball_imprint(SPEC.shape, (170, 110), radius_mm, d, SPEC.mm_per_px), SPEC, optics, rng=rng
        )
        if d > 0
        else render_background(SPEC, optics, rng=rng)
        for d in depths
    ]


def _background(noise: float = 3.0, seed: int = 99) -> np.ndarray:
    frames = iter(_render([0] * 10, noise=noise, seed=seed))
    return average_frames(lambda: next(frames), 10)


def _reader(frames):
    it = iter(frames)
    return lambda: next(it)


def _same(a: np.ndarray, frames: list[np.ndarray]) -> list[int]:
    """Where each frame of ``a`` is in ``frames``."""
    return [next(i for i, f in enumerate(frames) if np.array_equal(f, x)) for x in a]


def test_a_press_is_recorded_from_first_contact_to_its_deepest_frame():
    growing = list(np.linspace(0.15, 1.0, 10))
    depths = [0] * 5 + growing + [1.0] * 3 + [0.6, 0.2, 0, 0]  # placed, pressed, held, let go
    frames = _render(depths)
    seen = []
    clip = record_press(
        _reader(frames), _background(), fps=25.0, on_frame=lambda f, r: seen.append(r.started)
    )
    assert isinstance(clip, Clip) and clip.fps == 25.0
    assert _same(clip.frames, frames) == list(range(5, 15))  # the untouched frames are not kept
    assert np.array_equal(clip.contact, frames[14])  # the deepest: the single contact frame
    assert seen[:5] == [False] * 5 and all(seen[5:])  # the live view saw every frame read
    assert len(seen) < len(frames)  # it stopped reading once the press stopped deepening


def test_the_deepest_frame_ends_the_clip_when_the_part_is_let_go():
    depths = [0, 0, 0.2, 0.5, 0.9, 0.6, 0.3, 0, 0, 0, 0]
    frames = _render(depths, seed=1)
    clip = record_press(_reader(frames), _background(), fps=25.0)
    assert _same(clip.frames, frames) == [2, 3, 4]


def test_a_press_longer_than_the_cap_keeps_its_first_frames():
    depths = [0, 0, *np.linspace(0.15, 1.2, 40)]  # a slow press
    frames = _render(depths, seed=2)
    clip = record_press(_reader(frames), _background(), max_frames=8)
    assert _same(clip.frames, frames) == list(range(2, 10)) and clip.fps is None


def test_a_press_already_at_full_depth_is_a_clip_of_one_frame():
    frames = _render([0, 0, 0] + [0.8] * 8, seed=3)
    clip = record_press(_reader(frames), _background(), fps=25.0)
    assert len(clip) == 1 and np.array_equal(clip.contact, frames[3])


def test_sensor_noise_is_not_a_press_and_waiting_ends_in_one_line():
    noisy = _render([0] * 30, noise=8.0, seed=4)  # a noisy unit, nothing on the gel
    with pytest.raises(SensorError, match="no press") as err:
        record_press(_reader(noisy), _background(noise=8.0), wait_frames=30)
    assert "\n" not in str(err.value)
    rec = PressRecorder(None)  # no background: the first frame stands for the untouched gel
    for f in _render([0, 0, 0.5, 0.5, 0.5, 0.5, 0.5], seed=5):
        rec.feed(f)
    assert rec.done and len(rec.clip()) == 1
    with pytest.raises(SensorError, match="no press recorded"):
        PressRecorder(None).clip()


# -- the sensor panel ----------------------------------------------------------------------------


class PressSensor:
    """A sensor a part is pressed on: the untouched gel for ``idle`` frames, then a press, held."""

    def __init__(self, idle: int = 14, depths=(0.2, 0.4, 0.6, 0.8, 1.0)) -> None:
        self.gel = _render([0] * idle, seed=6)
        self.press = _render([*depths, *[depths[-1]] * 6], seed=7)
        self.n = 0

    def open(self, source, spec, **_kw) -> TactileSource:
        def grab():
            frames = self.gel if self.n < len(self.gel) else self.press
            i = self.n if self.n < len(self.gel) else min(self.n - len(self.gel), len(self.press) - 1)
            self.n += 1
            return cv2.cvtColor(frames[i], cv2.COLOR_RGB2BGR)  # raw frames are BGR

        return TactileSource(grab, lambda: None, spec, f"video device {source} (press)", preprocess=False)


def test_the_sensor_session_records_a_press_at_the_sensors_rate():
    sensor = PressSensor()
    s = SensorSession("/dev/video3", "gelsight_mini", opener=sensor.open)
    s.capture_background()  # 10 frames of the untouched gel
    clip = s.record_press()
    assert clip.fps == SPEC.fps and len(clip) == 5 and not s.pressing
    assert np.array_equal(clip.contact, sensor.press[4])
    assert s.press_limits() == (100, 250)  # 4 s and 10 s at 25 fps
    s.pressing = True  # a press being recorded: a second one is refused, not interleaved
    with pytest.raises(SensorError, match="being recorded already"):
        s.record_press()
    s.close()


def _capture_press(station, monkeypatch, session: str):
    """The page built on a :class:`PressSensor`, connected, its background captured and one
    press recorded by ``on_press``: (page, registry, sensor, request, background, the press's
    last output). The caller closes the registry."""
    from app.ui import build

    monkeypatch.setenv("GRADIO_TEMP_DIR", str(station.data_dir / "cache"))
    sensor = PressSensor()
    reg = SensorRegistry(opener=sensor.open, retry_s=0)
    demo = build(station, sensor_registry=reg)
    req = SimpleNamespace(username="ana", session_hash=session)
    try:
        handler(demo, "on_connect")("/dev/video3", "gelsight_mini", req)
        bg, _ = handler(demo, "on_background")(req)
        out = list(handler(demo, "on_press")(req))
    except BaseException:
        reg.close_all()
        raise
    return demo, reg, sensor, req, bg, out[-1]


def test_capture_press_fills_the_tactile_image_and_the_clip(station, monkeypatch):
    import gradio as gr

    demo, reg, sensor, req, bg, last = _capture_press(station, monkeypatch, "s1")
    try:
        tactile, bg2, saved, preview, status = last
        assert bg2 is bg and isinstance(preview, np.ndarray) and "Press captured" in status
        assert "press clip, 5 frames at 25 fps" in status
        clip = read_clip(Path(saved))  # the station's container, lossless
        assert np.array_equal(clip.frames[-1], tactile) and np.array_equal(tactile, sensor.press[4])
        assert Path(saved).resolve().is_relative_to(Path(gr.utils.get_upload_folder()).resolve())
        # The live view takes no frame from a press being recorded.
        reg.get("ana:s1").pressing = True
        assert handler(demo, "on_sensor_tick")(req) == (gr.update(), gr.update())
    finally:
        reg.close_all()


def test_a_frame_the_live_view_cannot_draw_does_not_stop_the_capture(station, monkeypatch):
    """A grey or dark frame from a failing sensor has no depth plot; the press is still kept."""
    import gradio as gr

    import app.ui.inspect_tab as inspect_tab
    from vitatouch.errors import ImageError

    def refuse(frame, background):
        raise ImageError("the tactile image is greyscale; the heightmap needs the sensor's colour image")

    monkeypatch.setattr(inspect_tab, "_live_depth", refuse)
    _, reg, sensor, _, _, last = _capture_press(station, monkeypatch, "s2")
    try:
        tactile, _, saved, preview, status = last
        assert "Press captured" in status and preview == gr.update()
        assert (
            np.array_equal(tactile, sensor.press[4]) and read_clip(Path(saved)).contact.shape == tactile.shape
        )
    finally:
        reg.close_all()


# -- inspecting with a clip ----------------------------------------------------------------------


def _press_video(path: Path, n: int = 6, seed: int = 8) -> Path:
    """A press as an mp4 (OpenCV's mp4v), at 25 fps."""
    frames = _render(list(np.linspace(0.2, 1.0, n)), seed=seed)
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (SPEC.width, SPEC.height))
    for f in frames:
        out.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    out.release()
    return path


def _count(station) -> int:
    return station.store.page_samples(per_page=1).total


def test_inspecting_with_a_clip_stores_it_and_answers(station, tmp_path):
    video = _press_video(tmp_path / "press.mp4")
    ins = station.start("ana", png(tmp_path / "r.png", 1), None, part="P-9", clip_path=str(video))
    stored, info = station.store.sample_clip(ins.sample_id)
    assert stored == video.read_bytes() and info["frames"] == 6 and info["fps"] == 25.0
    assert info["format"] == "video" and ins.clip_info["frames"] == 6
    sample = station.store.get_sample(ins.sample_id)
    assert sample.clip["frames"] == 6 and sample.tactile_sha is not None
    # Only a clip came: the tactile image is its deepest frame, which the depth view shows.
    clip = read_clip(video)
    assert np.array_equal(ins.tactile, clip.contact) and len(ins.clip) == 6
    ans, turn = station.ask("ana", ins, "Is this object hard or soft?", "hardness")
    assert ans.label in ("Hard", "Soft") and turn
    # The station's own container beside a tactile image: both kept, the image as the touch.
    packed = tmp_path / "press.zip"
    packed.write_bytes(pack(clip))
    tac = png(tmp_path / "t.png", 2, size=(64, 48))
    both = station.start("ana", None, tac, clip_path=str(packed))
    stored, info = station.store.sample_clip(both.sample_id)
    assert stored == packed.read_bytes() and info["format"] == "frames"
    assert both.tactile.shape == (48, 64, 3)
    # A single frame is inspected as before: no clip.
    single = station.start("ana", None, tac)
    assert single.clip is None and station.store.sample_clip(single.sample_id) is None
    # A question about the stored sample reads its clip again (the robot's /ask).
    again = station._inspection_of("ana", ins.sample_id)
    assert again.clip is not None and len(again.clip) == 6


def _long_video(path: Path, n: int = 1000) -> Path:
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (32, 32))
    for i in range(n):
        out.write(np.full((32, 32, 3), i % 256, np.uint8))
    out.release()
    return path


def test_a_bad_clip_is_one_line_and_stores_nothing(station, tmp_path):
    rgb = png(tmp_path / "r.png", 1)
    good = _press_video(tmp_path / "good.mp4")
    (tmp_path / "empty.mp4").write_bytes(b"")
    (tmp_path / "cut.mp4").write_bytes(good.read_bytes()[:300])  # truncated
    (tmp_path / "text.mov").write_text("not a video at all")
    (tmp_path / "bad.zip").write_bytes(b"PK\x03\x04" + b"\x00" * 40)  # a damaged container
    mixed = tmp_path / "mixed.zip"  # frames of two sizes: not one sensor's press
    from vitatouch.tactile.clip import encode_png, pack_files

    mixed.write_bytes(
        pack_files(
            [
                ("0.png", encode_png(np.zeros((40, 48, 3), np.uint8))),
                ("1.png", encode_png(np.zeros((48, 40, 3), np.uint8))),
            ]
        )
    )
    long = _long_video(tmp_path / "long.mp4")
    before = _count(station)
    for bad, why in [
        ("empty.mp4", "empty"),
        ("cut.mp4", "corrupt|not a video"),
        ("text.mov", "not a video|corrupt"),
        ("bad.zip", "damaged"),
        ("mixed.zip", "different sizes"),
        (long.name, "1000 frames"),
    ]:
        with pytest.raises(VitaTouchError, match=why) as err:
            station.start("ana", rgb, None, clip_path=str(tmp_path / bad))
        assert "\n" not in str(err.value), bad
    assert _count(station) == before  # nothing stored, not even the RGB image's sample


def test_the_clip_upload_is_checked_from_its_first_bytes(tmp_path, monkeypatch):
    import gradio as gr

    from app.ui.common import _checked_clip_upload, clip_path

    monkeypatch.setenv("GRADIO_TEMP_DIR", str(tmp_path))
    warned = []
    monkeypatch.setattr(gr, "Warning", warned.append)
    check = _checked_clip_upload()
    (tmp_path / "text.mp4").write_text("not a video")
    (tmp_path / "empty.zip").write_bytes(b"")
    assert check({"path": str(tmp_path / "text.mp4")}) is None
    assert check({"path": str(tmp_path / "empty.zip")}) is None
    assert warned[0].startswith("the press clip is not a video") and "empty" in warned[1]
    video = _press_video(tmp_path / "ok.mp4")
    assert check({"path": str(video)}) == gr.update() and len(warned) == 2
    assert clip_path({"path": str(video)}) == str(video) and clip_path(None) is None
    with pytest.raises(gr.Error, match="not a video"):
        clip_path({"path": str(tmp_path / "text.mp4")})


def test_the_robots_inspect_takes_a_clip(station, tmp_path):
    video = _press_video(tmp_path / "press.mp4", seed=9)
    rgb = png(tmp_path / "r.png", 3)
    out = station.robot_inspect("ana", rgb, None, part="P-22", clip_path=str(video))
    assert out["sample_id"] >= 1 and out["answers"]["hardness"]["label"] in ("Hard", "Soft")
    assert station.store.sample_clip(out["sample_id"])[0] == video.read_bytes()
    again = station.robot_inspect("ana", rgb, None, part="P-22", clip_path=str(video))
    assert again["sample_id"] == out["sample_id"] and "repeat" in again  # a retry, not stored again
    (tmp_path / "empty.mp4").write_bytes(b"")
    before = _count(station)
    with pytest.raises(ImageError, match="empty"):
        station.robot_inspect("ana", rgb, None, clip_path=str(tmp_path / "empty.mp4"))
    assert _count(station) == before


@pytest.mark.slow
def test_inspect_over_http_takes_a_clip(tmp_path, test_checkpoint):
    """The robot cell's ``/inspect`` through gradio_client: the clip is its sixth argument."""
    import gradio as gr
    from gradio_client import Client, handle_file

    from app.security import HOLD
    from app.services import Station
    from app.ui import launch
    from tests.app.helpers import free_port, write_users

    users = write_users(tmp_path / "users.json")
    station = Station(tmp_path / "data", checkpoint=test_checkpoint, auth_file=users, spawn_workers=False)
    port = free_port()
    launch(station, host="127.0.0.1", port=port, block=False)
    try:
        client = Client(f"http://127.0.0.1:{port}/", auth=("ana", "op-pass"), verbose=False)
        video = _press_video(tmp_path / "press.mp4", seed=10)
        out = client.predict(
            handle_file(png(tmp_path / "r.png", 1)),
            None,
            "P-1",
            None,
            None,
            handle_file(str(video)),
            api_name="/inspect",
        )
        assert out["sample_id"] >= 1 and "sort" in out, out
        assert station.store.sample_clip(out["sample_id"])[0] == video.read_bytes()
        # Without a clip, as before.
        plain = client.predict(
            handle_file(png(tmp_path / "r.png", 1)),
            handle_file(png(tmp_path / "t.png", 2)),
            "P-2",
            api_name="/inspect",
        )
        assert station.store.sample_clip(plain["sample_id"]) is None
        (tmp_path / "junk.mp4").write_text("junk")
        err = client.predict(
            None, None, "P-3", None, None, handle_file(str(tmp_path / "junk.mp4")), api_name="/inspect"
        )
        assert err["sort"] == HOLD and "\n" not in err["error"] and "clip" in err["error"]
    finally:
        gr.close_all()
        station.close()


# -- in the browser ------------------------------------------------------------------------------

CHROMIUM = "/usr/bin/chromium"


@pytest.mark.slow
@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed")
def test_a_clip_uploaded_in_inspect_plays_beside_the_depth_view(tmp_path, test_checkpoint):
    """Headless Chromium: upload an RGB image and a press clip, inspect, and the clip plays
    beside the depth of its deepest frame; then *Capture press* from a recording of a press.
    Screenshots go to ``$VITATOUCH_ARTIFACTS`` (default: the test's temporary folder)."""
    import os

    import gradio as gr
    from playwright.sync_api import expect, sync_playwright

    from app.services import Station
    from app.ui import launch
    from tests.app.helpers import free_port

    shots = Path(os.environ.get("VITATOUCH_ARTIFACTS", tmp_path / "screens"))
    shots.mkdir(parents=True, exist_ok=True)
    recording = tmp_path / "recording"  # a press played as the sensor: the gel, then a part on it
    recording.mkdir()
    frames = _render([0] * 12 + list(np.linspace(0.15, 1.0, 8)) + [1.0] * 8, seed=11)
    for i, f in enumerate(frames):
        cv2.imwrite(str(recording / f"{i:03d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    station = Station(tmp_path / "data", checkpoint=test_checkpoint, spawn_workers=False)
    port = free_port()
    launch(station, port=port, block=False)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=CHROMIUM, args=["--no-sandbox", "--autoplay-policy=no-user-gesture-required"]
            )
            page = browser.new_page(viewport={"width": 1400, "height": 1300})
            page.goto(f"http://127.0.0.1:{port}/", timeout=60_000)
            expect(page.locator("#inspect-btn")).to_be_visible(timeout=60_000)
            page.locator("#rgb-input input[type=file]").set_input_files(
                png(tmp_path / "rgb.png", 5, (80, 60))
            )
            page.locator("#clip-input input[type=file]").set_input_files(
                str(_press_video(tmp_path / "press.mp4"))
            )
            expect(page.locator("#clip-input")).to_contain_text("press.mp4", timeout=60_000)
            page.wait_for_timeout(1000)
            page.click("#inspect-btn")
            expect(page.locator("#inspect-status")).to_contain_text(
                "with its press clip, 6 frames at 25 fps", timeout=120_000
            )
            video = page.locator("#clip-player video")
            expect(video).to_be_visible(timeout=60_000)
            # It plays: the browser decoded it and its time runs (it loops, so it may wrap).
            page.wait_for_function(
                "() => { const v = document.querySelector('#clip-player video');"
                " return v && v.readyState >= 2 && v.videoWidth > 0 && !v.paused && v.currentTime > 0; }",
                timeout=60_000,
            )
            expect(page.locator("#clip-player")).to_contain_text("Press clip, 6 frames at 25 fps")
            expect(page.locator("#depth-view img")).to_be_visible(timeout=60_000)
            expect(page.locator("#depth-view")).to_contain_text("deepest frame")
            expect(page.locator("#verdict")).not_to_be_empty()
            page.wait_for_timeout(1200)
            page.screenshot(path=str(shots / "press-clip-inspect.png"), full_page=True)
            # Capture press: the recording as the sensor; the clip and its deepest frame arrive.
            page.locator("#sensor-panel").get_by_text("Tactile sensor", exact=True).click()
            page.locator("#sensor-device input").fill(str(recording))
            page.locator("#sensor-device input").press("Enter")
            page.click("#sensor-connect")
            expect(page.locator("#sensor-status")).to_contain_text("Connected", timeout=60_000)
            page.click("#sensor-bg")
            expect(page.locator("#sensor-status")).to_contain_text("Background captured", timeout=60_000)
            samples_before = station.store.page_samples().total
            page.click("#sensor-press")
            # Inspect pressed at once waits for the capture (issue 54, 4: it stored the pair
            # before the press arrived, and the press's new images retired it at once).
            expect(page.locator("#inspect-btn")).to_be_disabled(timeout=10_000)
            page.click("#inspect-btn", timeout=60_000)  # playwright waits for it to be enabled
            expect(page.locator("#sensor-status")).to_contain_text("Press captured", timeout=60_000)
            expect(page.locator("#sensor-status")).to_contain_text("press clip, 8 frames at 25 fps")
            expect(page.locator("#clip-input")).to_contain_text(re.compile(r"press\s*\.zip"), timeout=60_000)
            expect(page.locator("#inspect-status")).to_contain_text(
                "with its press clip, 8 frames", timeout=120_000
            )
            page.wait_for_timeout(1500)  # nothing retires the inspection afterwards
            expect(page.locator("#inspect-status")).to_contain_text("with its press clip, 8 frames")
            assert station.store.page_samples().total == samples_before + 1  # stored once
            try:
                expect(page.locator("#clip-player video")).to_be_visible(timeout=60_000)
            finally:
                page.wait_for_timeout(1200)
                page.screenshot(path=str(shots / "press-clip-captured.png"), full_page=True)
            browser.close()
    finally:
        gr.close_all()
        station.close()
