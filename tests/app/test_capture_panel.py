"""The Inspect tab's sensor panel: a recording plays like a sensor, and a pulled cable is said
in one line and recovered from without the operator doing anything."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from app.capture import SensorRegistry, SensorSession, device_choices
from app.services import Station
from tests.app.helpers import handler, write_users
from vitatouch.errors import SensorError, VitaTouchError
from vitatouch.tactile.capture import TactileSource

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real" / "taxim_ball_presses"


class FlakySensor:
    """A sensor whose cable can be pulled: reads fail and opening fails while it is out."""

    def __init__(self) -> None:
        self.plugged = True
        self.opened = 0
        self.closed = 0
        self.n = 0

    def open(self, source, spec, **_kw) -> TactileSource:
        if not self.plugged:
            raise SensorError(f"cannot open video device {source} (missing, or busy in another program)")
        self.opened += 1

        def grab():
            if not self.plugged:
                raise SensorError(f"reading from {source} failed (unplugged, or stopped streaming)")
            self.n += 1
            frame = np.full((spec.raw_height or 480, spec.raw_width or 640, 3), 100, np.uint8)
            frame[:, :, 0] = self.n % 256  # frames differ, as a live sensor's do
            return frame

        def release():
            self.closed += 1

        return TactileSource(grab, release, spec, f"video device {source} (Flaky)")


def test_a_recording_plays_as_a_sensor_and_gives_a_background():
    if not REAL.is_dir():
        pytest.skip(f"{REAL} is missing")
    s = SensorSession(str(REAL), "gelsight_mini")
    frame = s.read()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    bg = s.capture_background(3)
    assert bg.shape == frame.shape and s.background is bg and s.frames == 4
    s.close()


def test_an_unplugged_sensor_is_said_and_recovers_when_it_comes_back():
    flaky = FlakySensor()
    s = SensorSession("/dev/video4", "digit", opener=flaky.open, retry_s=0.0)
    assert s.read().shape == (320, 240, 3)  # DIGIT frames are portrait
    flaky.plugged = False
    with pytest.raises(SensorError, match="lost the sensor: reading from /dev/video4 failed"):
        s.read()
    assert not s.connected and flaky.closed == 1  # the dead device was released
    with pytest.raises(SensorError, match="not back yet.*retrying"):
        s.read()
    flaky.plugged = True
    assert s.read().shape == (320, 240, 3)
    assert s.connected and s.reconnects == 1 and s.lost is None and flaky.opened == 2


def test_reconnect_attempts_are_rate_limited():
    flaky = FlakySensor()
    s = SensorSession("/dev/video4", "digit", opener=flaky.open, retry_s=3600)
    flaky.plugged = False
    with pytest.raises(SensorError):
        s.read()
    flaky.plugged = True
    with pytest.raises(SensorError, match="retrying"):
        s.read()  # too soon: no new attempt
    assert flaky.opened == 1


def test_a_wrong_pick_fails_at_connect_in_one_line():
    with pytest.raises(VitaTouchError, match="pick a sensor"):
        SensorSession("  ")
    with pytest.raises(SensorError, match="no video device named like 'No Such Sensor'"):
        SensorSession("No Such Sensor")


def test_sessions_are_kept_apart(tmp_path):
    flaky = FlakySensor()
    reg = SensorRegistry(opener=flaky.open, retry_s=0)
    a = reg.connect("a", "/dev/video1")
    reg.connect("b", "/dev/video2")
    assert reg.get("a") is a and reg.get("b").source == "/dev/video2"
    reg.connect("a", "/dev/video3")  # reconnecting a session closes its old source
    assert flaky.closed == 1 and reg.get("a").source == "/dev/video3"
    reg.disconnect("b")
    with pytest.raises(VitaTouchError, match="connect a sensor first"):
        reg.get("b")
    reg.close_all()
    assert flaky.closed == 3


def test_device_picker_lists_devices_by_name(tmp_path):
    root = tmp_path / "video4linux"
    for node, name in {"video0": "GelSight Mini R0B", "video2": "DIGIT: DIGIT"}.items():
        (root / node).mkdir(parents=True)
        (root / node / "name").write_text(name)
    got = device_choices(str(root))
    assert [(c.label, c.value) for c in got] == [
        ("GelSight Mini R0B (/dev/video0)", "/dev/video0"),
        ("DIGIT: DIGIT (/dev/video2)", "/dev/video2"),
    ]


def test_the_panel_handlers_capture_and_survive_an_unplug(tmp_path, test_checkpoint):
    """The app's own handlers, as the page calls them: the live preview says the sensor is gone
    (no exception, so the timer keeps running) and comes back with it."""
    from app.ui import build

    flaky = FlakySensor()
    station = Station(
        tmp_path / "data",
        checkpoint=test_checkpoint,
        auth_file=write_users(tmp_path / "users.json"),
        spawn_workers=False,
    )
    reg = SensorRegistry(opener=flaky.open, retry_s=0)
    demo = build(station, sensor_registry=reg)
    req = SimpleNamespace(username="ana", session_hash="s1")
    try:
        assert "Connected" in handler(demo, "on_connect")("/dev/video7", "gelsight_mini", req)
        bg, msg = handler(demo, "on_background")(req)
        assert bg.shape == (240, 320, 3) and "Background captured" in msg
        frame, bg2, msg = handler(demo, "on_press")(req)
        assert frame.shape == (240, 320, 3) and bg2 is bg and "Press captured" in msg
        tick = handler(demo, "on_sensor_tick")
        img, msg = tick(req)
        assert isinstance(img, np.ndarray) and msg.startswith("Live:")
        flaky.plugged = False
        _, msg = tick(req)
        assert "lost the sensor" in msg
        _, msg = tick(req)
        assert "not back yet" in msg
        flaky.plugged = True
        img, msg = tick(req)
        assert isinstance(img, np.ndarray) and "(reconnected)" in msg
        # Another browser session has no sensor of its own yet.
        other = SimpleNamespace(username="eve", session_hash="s2")
        _, msg = tick(other)
        assert "connect a sensor first" in msg
        # Without a login nothing is read.
        _, msg = tick(SimpleNamespace(username=None, session_hash="s1"))
        assert "please log in" in msg
    finally:
        reg.close_all()
        station.close()
