"""Sensor specifications as data. Units: pixels for images, millimetres for everything physical.

A :class:`SensorSpec` says what a frame looks like after the sensor maker's own preprocessing
(crop, resize, transpose) and how big one pixel is on the gel. The entries below follow the
makers' SDKs: GelSight Mini frames are cropped by 1/7 of each border and resized to 320x240
(0.0634 mm/px); DIGIT streams 320x240 at 60 fps and its frames are turned to portrait, 240x320.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class SensorSpec:
    """One kind of vision-based tactile sensor.

    Attributes:
        name: identifier used on the command line and in stored samples.
        width: frame width after preprocessing, px.
        height: frame height after preprocessing, px.
        mm_per_px: size of one pixel on the gel surface, mm.
        fps: nominal frame rate of the device.
        crop_fraction: fraction of each border cut from the raw frame before resizing.
        transpose: whether raw landscape frames are turned to portrait as DIGIT's SDK does
            (transpose, then flip vertically).
        raw_width: resolution requested from the device, px (0: leave the driver's default).
        raw_height: see ``raw_width``.
        gel_thickness_mm: elastomer thickness; sets how much it smooths what it touches.
        gel_shore_00: gel hardness on the Shore 00 scale.
        max_depth_mm: deepest press the gel takes before it bottoms out.
        device_names: substrings of the V4L2 device name that identify this sensor.
        markers: whether the gel carries printed marker dots.
    """

    name: str
    width: int
    height: int
    mm_per_px: float
    fps: float = 25.0
    crop_fraction: float = 0.0
    transpose: bool = False
    raw_width: int = 0
    raw_height: int = 0
    gel_thickness_mm: float = 1.5
    gel_shore_00: float = 55.0
    max_depth_mm: float = 1.5
    device_names: tuple[str, ...] = field(default_factory=tuple)
    markers: bool = True

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("SensorSpec.name must not be empty")
        for attr in ("width", "height"):
            if getattr(self, attr) < 8:
                raise ValueError(f"SensorSpec.{attr} must be at least 8 px, got {getattr(self, attr)}")
        if not self.mm_per_px > 0:
            raise ValueError(f"SensorSpec.mm_per_px must be positive, got {self.mm_per_px}")
        if not 0 <= self.crop_fraction < 0.5:
            raise ValueError(f"SensorSpec.crop_fraction must be in [0, 0.5), got {self.crop_fraction}")
        if not self.gel_thickness_mm > 0:
            raise ValueError("SensorSpec.gel_thickness_mm must be positive")
        if not self.max_depth_mm > 0:
            raise ValueError("SensorSpec.max_depth_mm must be positive")

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of a preprocessed frame, as NumPy orders it."""
        return (self.height, self.width)

    @property
    def field_of_view_mm(self) -> tuple[float, float]:
        """(width, height) of the imaged gel area, mm."""
        return (self.width * self.mm_per_px, self.height * self.mm_per_px)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["device_names"] = list(self.device_names)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SensorSpec:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown SensorSpec fields: {', '.join(sorted(unknown))}")
        d = dict(d)
        d["device_names"] = tuple(d.get("device_names", ()))
        return cls(**d)


GELSIGHT_MINI = SensorSpec(
    name="gelsight_mini",
    width=320,
    height=240,
    mm_per_px=0.0634,
    fps=25.0,
    crop_fraction=1 / 7,
    raw_width=3280,
    raw_height=2464,
    gel_thickness_mm=1.5,
    gel_shore_00=55.0,
    max_depth_mm=1.2,
    device_names=("GelSight Mini", "GelSight"),
    markers=True,
)

DIGIT = SensorSpec(
    name="digit",
    width=240,
    height=320,
    mm_per_px=0.0405,
    fps=60.0,
    crop_fraction=0.0,
    transpose=True,
    raw_width=320,
    raw_height=240,
    gel_thickness_mm=1.0,
    gel_shore_00=60.0,
    max_depth_mm=1.0,
    device_names=("DIGIT",),
    markers=False,
)

#: The sensors the station knows by name. A custom sensor is a JSON file of SensorSpec fields.
SENSORS: dict[str, SensorSpec] = {s.name: s for s in (GELSIGHT_MINI, DIGIT)}


def custom_sensor(**fields) -> SensorSpec:
    """A sensor the catalogue does not list (a lab-built GelSight, a new gel), from its fields."""
    fields.setdefault("name", "custom")
    return SensorSpec(**fields)


def get_sensor(name_or_path: str) -> SensorSpec:
    """Look a sensor up by catalogue name, or read a custom one from a JSON file of its fields.

    Raises:
        ValueError: neither a known name nor a readable spec file.
    """
    if name_or_path in SENSORS:
        return SENSORS[name_or_path]
    path = Path(name_or_path)
    if path.suffix == ".json" and path.is_file():
        try:
            return SensorSpec.from_dict(json.loads(path.read_text()))
        except (json.JSONDecodeError, TypeError) as exc:
            raise ValueError(f"sensor spec {path} is not valid: {exc}") from None
    raise ValueError(f"unknown sensor {name_or_path!r}: use one of {', '.join(SENSORS)} or a .json spec file")
