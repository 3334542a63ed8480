"""The Inspect tab's tactile sensor: one connection per browser session, which survives unplugging.

A :class:`SensorSession` wraps :func:`vitatouch.tactile.capture.open_source` (a GelSight Mini or
DIGIT by name or /dev path, or a recording played in a loop). When a read fails (the cable was
pulled, the camera stalled) the source is closed and the session says so in one line; each later
read tries to open it again, at most once per ``retry_s``, so the panel recovers by itself when the
sensor comes back. :class:`SensorRegistry` keeps the sessions of all browsers apart.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vitatouch.errors import SensorError, VitaTouchError, one_line
from vitatouch.tactile.capture import (
    PressRecorder,
    TactileSource,
    average_frames,
    list_video_devices,
    open_source,
    record_press,
)
from vitatouch.tactile.clip import MAX_CLIP_FRAMES, Clip
from vitatouch.tactile.specs import SENSORS, SensorSpec, get_sensor

#: Frames averaged for a background (the untouched gel): enough to cancel most sensor noise.
BACKGROUND_FRAMES = 10
#: Longest a captured press may last, from first contact to its deepest frame (the clip's cap).
PRESS_MAX_S = 4.0
#: Longest *Capture press* waits for the part to touch the gel.
PRESS_WAIT_S = 10.0


@dataclass(frozen=True)
class DeviceChoice:
    label: str  # what the picker shows: "GelSight Mini (/dev/video2)"
    value: str  # what open_source takes: "/dev/video2"


def device_choices(sysfs_root: str | None = None) -> list[DeviceChoice]:
    """The video devices by name, for the picker (empty on a machine without any)."""
    devices = list_video_devices() if sysfs_root is None else list_video_devices(sysfs_root)
    return [DeviceChoice(f"{d.name or 'camera'} ({d.path})", d.path) for d in devices]


class SensorSession:
    """A tactile source that reconnects: ``read`` either gives a frame or one line saying why not.

    Args:
        source: what :func:`open_source` takes (device index, /dev path, device name, video file,
            image folder).
        sensor: the sensor model's name (``gelsight_mini``, ``digit``) or a spec file.
        opener: opens the source (tests put a flaky sensor here).
        retry_s: shortest time between two attempts to reopen a lost sensor.
    """

    def __init__(
        self,
        source: str,
        sensor: str | SensorSpec = "gelsight_mini",
        *,
        opener: Callable[..., TactileSource] = open_source,
        retry_s: float = 1.0,
    ) -> None:
        source = (source or "").strip()
        if not source:
            raise VitaTouchError("pick a sensor, or give a video file or image folder to play")
        self.source = source
        self.spec = sensor if isinstance(sensor, SensorSpec) else get_sensor(sensor)
        self._opener, self.retry_s = opener, retry_s
        self._src: TactileSource | None = None
        self._lock = threading.Lock()  # the timer and a button may read at the same moment
        self._last_try = 0.0
        self.lost: str | None = None  # why the sensor is gone, while it is
        self.background: np.ndarray | None = None
        self.frames = 0
        self.reconnects = 0
        self.pressing = False  # a press is being recorded (the live view then reads no frames)
        self._closed = False
        self._open()  # the first open fails loudly: a wrong pick is the operator's to fix

    def _open(self) -> None:
        self._last_try = time.monotonic()
        # Recordings loop, so a demo station can preview a press over and over.
        self._src = self._opener(self.source, self.spec, loop=True)

    @property
    def describe(self) -> str:
        return self._src.describe if self._src is not None else self.source

    @property
    def connected(self) -> bool:
        return self._src is not None

    def read(self) -> np.ndarray:
        """The next frame, reconnecting first if the sensor was lost.

        Raises:
            SensorError: the sensor is (still) gone; the message says what happened and that the
                panel keeps trying.
        """
        with self._lock:
            if self._closed:
                raise SensorError(f"sensor {self.source} was disconnected; connect it again")
            if self._src is None:
                if time.monotonic() - self._last_try < self.retry_s:
                    raise SensorError(f"{self.lost}; retrying")
                try:
                    self._open()
                except SensorError as exc:
                    self.lost = f"sensor {self.source} is not back yet ({one_line(exc)})"
                    raise SensorError(f"{self.lost}; retrying") from None
                self.reconnects += 1
                self.lost = None
            try:
                frame = self._src.read()
            except SensorError as exc:
                self._drop()
                self.lost = f"lost the sensor: {one_line(exc)}"
                raise SensorError(f"{self.lost}; reconnecting when it is back") from None
            self.frames += 1
            return frame

    def capture_background(self, n_frames: int = BACKGROUND_FRAMES) -> np.ndarray:
        """Average ``n_frames`` frames of the untouched gel and keep them as this session's
        background (the reference every depth and every captured sample uses)."""
        self.background = average_frames(self.read, n_frames)
        return self.background

    def press_limits(self) -> tuple[int, int]:
        """(the most frames a press keeps, the frames waited for contact) at the sensor's rate."""
        fps = self.spec.fps or 25.0
        return max(1, min(MAX_CLIP_FRAMES, round(fps * PRESS_MAX_S))), max(1, round(fps * PRESS_WAIT_S))

    def record_press(self, on_frame: Callable[[np.ndarray, PressRecorder], None] | None = None) -> Clip:
        """Record a press as a clip: from the first frame that leaves this session's background
        (without one, the first frame read stands for the untouched gel) to the deepest, at
        most :data:`PRESS_MAX_S` long, waiting at most :data:`PRESS_WAIT_S` for contact.
        ``on_frame`` sees each frame as it is read (the live view of the growing press); while a
        press records, :attr:`pressing` is True.

        Raises:
            SensorError: no contact in time, the sensor was lost, or a press is being recorded
                already (one line each).
        """
        max_frames, wait_frames = self.press_limits()
        with self._lock:
            if self.pressing:
                raise SensorError("a press is being recorded already; wait for it to end")
            self.pressing = True
        try:
            return record_press(
                self.read,
                self.background,
                fps=self.spec.fps,
                max_frames=max_frames,
                wait_frames=wait_frames,
                on_frame=on_frame,
            )
        finally:
            self.pressing = False

    def _drop(self) -> None:
        src, self._src = self._src, None
        if src is not None:
            try:
                src.close()
            except Exception:  # a dead device may fail to close; it is gone anyway
                pass
        self._last_try = time.monotonic()

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._drop()


class SensorRegistry:
    """Each browser session's sensor connection, by session key; thread-safe."""

    def __init__(self, opener: Callable[..., TactileSource] = open_source, retry_s: float = 1.0):
        self._opener, self._retry_s = opener, retry_s
        self._sessions: dict[str, SensorSession] = {}
        self._lock = threading.Lock()

    def connect(self, key: str, source: str, sensor: str = "gelsight_mini") -> SensorSession:
        """Open ``source`` for session ``key``, closing what that session had open before."""
        self.disconnect(key)
        session = SensorSession(source, sensor, opener=self._opener, retry_s=self._retry_s)
        with self._lock:
            self._sessions[key] = session
        return session

    def get(self, key: str) -> SensorSession:
        with self._lock:
            session = self._sessions.get(key)
        if session is None:
            raise VitaTouchError("connect a sensor first (Tactile sensor panel)")
        return session

    def disconnect(self, key: str) -> None:
        with self._lock:
            session = self._sessions.pop(key, None)
        if session is not None:
            session.close()

    def close_all(self) -> None:
        with self._lock:
            sessions, self._sessions = list(self._sessions.values()), {}
        for s in sessions:
            s.close()


def sensor_names() -> list[str]:
    return sorted(SENSORS)
