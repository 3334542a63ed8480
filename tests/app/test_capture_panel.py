"""The Inspect tab's sensor panel: a recording plays like a sensor, reconnects are rate-limited,
sessions are kept apart, devices are listed by name. (A pulled cable: tests/reliability/.)"""

from __future__ import annotations

import numpy as np
import pytest

from app.capture import SensorRegistry, SensorSession, device_choices
from tests.app.helpers import FlakySensor
from tests.realdata import TAXIM
from vitatouch.errors import SensorError, VitaTouchError

REAL = TAXIM


def test_a_recording_plays_as_a_sensor_and_gives_a_background():
    s = SensorSession(str(REAL), "gelsight_mini")
    frame = s.read()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    bg = s.capture_background(3)
    assert bg.shape == frame.shape and s.background is bg and s.frames == 4
    s.close()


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
    with pytest.raises(SensorError, match="was disconnected"):
        a.read()  # a closed session stays closed: it does not reopen the device by itself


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
