"""A sensor unplugged mid-capture: the panel says so in one line and recovers when the sensor
comes back, with no action from the operator (issue: reliability). The sensor is a stand-in
whose cable the test pulls: a real one cannot be unplugged from a test."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from app.capture import SensorRegistry, SensorSession
from app.services import Station
from tests.app.helpers import FlakySensor, handler, write_users
from vitatouch.errors import SensorError


def test_an_unplugged_sensor_is_said_and_recovers_when_it_comes_back():
    flaky = FlakySensor()
    s = SensorSession("/dev/video4", "digit", opener=flaky.open, retry_s=0.0)
    assert s.read().shape == (320, 240, 3)  # DIGIT frames are portrait
    flaky.plugged = False
    with pytest.raises(SensorError, match="lost the sensor: reading from /dev/video4 failed"):
        s.read()
    assert not s.connected and flaky.closed == 1  # the dead device was released
    with pytest.raises(SensorError, match=r"not back yet.*retrying"):
        s.read()
    flaky.plugged = True
    assert s.read().shape == (320, 240, 3)
    assert s.connected and s.reconnects == 1 and s.lost is None and flaky.opened == 2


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
        # Capture press streams the press as it grows; its last update is the captured clip.
        frame, bg2, clip_file, _, msg = list(handler(demo, "on_press")(req))[-1]
        assert frame.shape == (240, 320, 3) and bg2 is bg and "Press captured" in msg
        assert str(clip_file).endswith(".zip") and "press clip" in msg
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
