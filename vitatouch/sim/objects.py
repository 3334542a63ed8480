"""Objects and touches: what VitaSim draws before it renders anything.

An :class:`SimObject` is one physical part: a material instance (its own colour, texture scale
and orientation, roughness, stiffness), a shape and size, the curvature where it is touched, and
at most one defect. A :class:`Touch` is one capture of it: where the sensor lands (the part's
centre or its edge), how hard it presses, the sensor unit, and the camera's lighting, pose,
glare and occlusion. Both are plain data drawn from a seeded generator, so a dataset is
reproducible from its seed alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vitatouch.sim.defects import DEFECT_TYPES, LOCATIONS, Defect, sample_defect
from vitatouch.sim.lines import ProductLine
from vitatouch.sim.materials import CATALOGUE, Material

SHAPES = ("plate", "disc", "block")


@dataclass(frozen=True)
class SimObject:
    """One part, with ground truth."""

    object_id: str
    material: Material
    colour: tuple[float, float, float]
    shape: str
    size_mm: tuple[float, float]
    curvature_mm: float  # radius of the surface where touched (inf: flat)
    texture_pitch_mm: float
    texture_depth_mm: float
    texture_angle: float
    texture_seed: int
    rms_mm: float
    corr_mm: float
    stiffness: float
    defect: Defect | None

    @property
    def defect_label(self) -> str:
        return self.defect.label if self.defect else "Normal"

    @property
    def defect_site_label(self) -> str:
        return self.defect.site_label if self.defect else "Normal"


@dataclass(frozen=True)
class Touch:
    """One capture of an object: the press and the camera view."""

    pair_id: str
    site: str  # "centre" or "edge"
    offset_mm: tuple[float, float]  # where the sensor lands, from the site's nominal point
    rotation: float  # sensor rotation relative to the object, radians
    edge_distance_mm: float  # at an edge site: from the frame centre to the part edge
    force_n: float
    sensor_unit: int
    seed: int
    # camera
    light_azimuth: float
    light_elevation: float
    exposure: float
    white_balance: tuple[float, float, float]
    glare: float
    occluder: str  # none | gripper | cable | glove
    view_scale: float  # mm per camera pixel
    view_offset: tuple[float, float]  # part centre in the frame, as a fraction of its size
    view_rotation: float
    bench: int
    blur: float
    noise: float


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def sample_object(
    index: int,
    rng: np.random.Generator,
    *,
    defect_rate: float = 0.5,
    materials: tuple[Material, ...] = CATALOGUE,
    defect_types: tuple[str, ...] = DEFECT_TYPES,
    line: ProductLine | None = None,
) -> SimObject:
    """Draw one object. Materials cycle so every material appears before any repeats.

    ``line``: a product line's part (its materials, shapes, sizes, curvature, and its two
    defect types at its sizes) instead of any catalogue material with any defect.
    """
    if line is not None:
        by_name = {m.name: m for m in CATALOGUE}
        materials = tuple(by_name[n] for n in line.materials)
        defect_types = line.defect_types
    mat = (
        materials[index % len(materials)]
        if index < len(materials)
        else materials[int(rng.integers(len(materials)))]
    )
    base = np.asarray(mat.colours[int(rng.integers(len(mat.colours)))], float)
    colour = tuple(np.clip(base + rng.normal(0, 14, 3), 5, 250))
    shapes = line.shapes if line is not None else SHAPES
    shape = shapes[int(rng.integers(len(shapes)))]
    if line is not None:
        size = (float(rng.uniform(*line.size_mm)), float(rng.uniform(*line.size_mm)))
        flat = rng.random() >= line.curved
        curvature = float("inf") if flat else _log_uniform(rng, *line.curvature_mm)
    else:
        size = (float(rng.uniform(35, 80)), float(rng.uniform(30, 70)))
        curvature = float("inf") if rng.random() < 0.55 else _log_uniform(rng, 12, 90)
    defect = None
    if rng.random() < defect_rate:
        kind = defect_types[int(rng.integers(len(defect_types)))]
        sizes = line.defects[kind] if line is not None else None
        defect = sample_defect(kind, LOCATIONS[int(rng.integers(2))], rng, sizes)
    return SimObject(
        object_id=f"obj{index:04d}",
        material=mat,
        colour=colour,
        shape=shape,
        size_mm=size,
        curvature_mm=curvature,
        texture_pitch_mm=float(rng.uniform(*mat.texture_pitch_mm)),
        texture_depth_mm=float(rng.uniform(*mat.texture_depth_mm)),
        texture_angle=float(rng.uniform(0, np.pi)),
        texture_seed=int(rng.integers(1 << 31)),
        rms_mm=_log_uniform(rng, *mat.rms_mm),
        corr_mm=float(rng.uniform(*mat.corr_mm)),
        stiffness=_log_uniform(rng, *mat.stiffness),
        defect=defect,
    )


def sample_touch(obj: SimObject, k: int, rng: np.random.Generator, *, sensor_units: int) -> Touch:
    """Draw the k-th capture of an object.

    A defective part is touched where its defect is (that is what the operator inspects); a good
    part is touched at its centre or its edge alike, so "the frame shows an edge" says nothing
    about a defect by itself.
    """
    site = obj.defect.location if obj.defect else ("edge" if rng.random() < 0.5 else "centre")
    occluder = rng.choice(["none", "gripper", "cable", "glove"], p=[0.55, 0.25, 0.1, 0.1])
    return Touch(
        pair_id=f"{obj.object_id}_p{k:02d}",
        site=site,
        offset_mm=(float(rng.normal(0, 1.5)), float(rng.normal(0, 1.5))),
        rotation=float(rng.uniform(0, 2 * np.pi)),
        edge_distance_mm=float(rng.uniform(1.5, 5.0)),
        force_n=float(rng.uniform(1.5, 9.0)),
        sensor_unit=int(rng.integers(sensor_units)),
        seed=int(rng.integers(1 << 31)),
        light_azimuth=float(rng.uniform(0, 2 * np.pi)),
        light_elevation=float(rng.uniform(0.4, 1.3)),
        exposure=float(np.exp(rng.normal(0, 0.2))),
        white_balance=tuple(float(v) for v in np.exp(rng.normal(0, 0.06, 3))),
        glare=float(rng.uniform(0.2, 1.3)),
        occluder=str(occluder),
        view_scale=float(rng.uniform(0.22, 0.4)),
        view_offset=(float(rng.normal(0, 0.08)), float(rng.normal(0, 0.08))),
        view_rotation=float(rng.uniform(-0.5, 0.5)),
        bench=int(rng.integers(4)),
        blur=float(rng.uniform(0, 1.2)),
        noise=float(rng.uniform(1.0, 6.0)),
    )
