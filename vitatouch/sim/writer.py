"""``vitatouch sim``: write a VitaSet-like dataset to a folder.

Layout::

    DIR/rgb/<pair>.jpg                 camera views
    DIR/tactile/<pair>.jpg             tactile frames
    DIR/tactile/background_unitK.png   each sensor unit's frame with nothing pressed
    DIR/tactile_clip/<pair>/           each touch as a press clip: NN.jpg frames, clip.json
    DIR/heightmaps/<pair>.npy          ground-truth gel deformation, mm (with --heightmaps)
    DIR/pairs.jsonl                    one line per pair: labels and physical ground truth
    DIR/annotations.jsonl              one line per (pair, task): instruction, answer, split
    DIR/manifest.csv                   the station's ``folder`` import format
    DIR/sensor.json                    the sensor spec and each unit's optics
    DIR/datasheet.{json,md}            counts per class and split, baselines
    DIR/contact_sheet.png              one pair per material, labelled

Objects are split into train / val / test (no object in two splits), stratified by material (on
a product line by material and defect class).
Everything is a function of the seed: object ``i`` draws from ``default_rng([seed, i])``, so the
same seed gives the same files whatever the number of worker processes. The dataset is built in a
hidden sibling folder and moved into place when complete.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import shutil
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vitatouch import prompts
from vitatouch.errors import VitaTouchError
from vitatouch.files import atomic_write
from vitatouch.imageio import save_rgb
from vitatouch.sim.defects import DEFECT_TYPES
from vitatouch.sim.objects import sample_object, sample_touch
from vitatouch.sim.render import defect_footprint, render_press_clip, render_tactile_frame, render_view
from vitatouch.tactile import optics
from vitatouch.tactile.specs import SensorSpec, get_sensor

SPLITS = ("train", "val", "test")
LABEL_SETS = (
    "hardness",
    "roughness",
    "material",
    "material_name",
    "defect",
    "defect_presence",
    "defect_site",
)


@dataclass(frozen=True)
class SimConfig:
    """What to generate.

    Attributes:
        objects: number of objects (the paper's VitaSet has 186; the default set has 400, so that
            its test split of 60 objects decides a few points of accuracy).
        pairs_per_object: captures per object.
        seed: everything follows from it.
        sensor: sensor name or a .json spec.
        sensor_units: distinct units (each its own optics and background).
        image_format: "jpg" or "png".
        defect_rate: share of objects with a defect.
        defect_types: the defect types drawn (a defect-recognition set can keep to a taxonomy).
        line: a product line's name (:mod:`vitatouch.sim.lines`): its parts and its two defects
            only, instead of every catalogue material; empty for the mixed set.
        split: fractions of objects for train, val, test.
        workers: processes (0: one per CPU).
        heightmaps: also write ground-truth deformation maps.
        baselines: fit the datasheet's baselines.
        clips: also write each touch as a press clip (``tactile_clip/<pair>/``, the frames from
            first contact to the touch's force, :func:`vitatouch.sim.render.render_press_clip`);
            the single frame is written as without it.
    """

    objects: int = 400
    pairs_per_object: int = 7
    seed: int = 0
    sensor: str = "gelsight_mini"
    sensor_units: int = 4
    image_format: str = "jpg"
    defect_rate: float = 0.5
    defect_types: tuple[str, ...] = DEFECT_TYPES
    line: str = ""
    split: tuple[float, float, float] = (0.7, 0.15, 0.15)
    workers: int = 0
    heightmaps: bool = False
    baselines: bool = True
    clips: bool = True

    def __post_init__(self) -> None:
        if self.objects < 1:
            raise ValueError("SimConfig.objects must be at least 1")
        if self.pairs_per_object < 1:
            raise ValueError("SimConfig.pairs_per_object must be at least 1")
        if self.image_format not in {"jpg", "png"}:
            raise ValueError("SimConfig.image_format must be 'jpg' or 'png'")
        if not 0 <= self.defect_rate <= 1:
            raise ValueError("SimConfig.defect_rate must be in [0, 1]")
        if len(self.split) != 3 or abs(sum(self.split) - 1) > 1e-6 or min(self.split) < 0:
            raise ValueError("SimConfig.split must be three fractions summing to 1")
        unknown = sorted(set(self.defect_types) - set(DEFECT_TYPES))
        if unknown or not self.defect_types:
            raise ValueError(
                f"SimConfig.defect_types must be some of {', '.join(DEFECT_TYPES)}"
                + (f"; unknown: {', '.join(unknown)}" if unknown else "")
            )
        if self.line:
            from vitatouch.sim.lines import get_line

            try:
                get_line(self.line)
            except ValueError as exc:
                raise ValueError(f"SimConfig.line: {exc}") from None
        if self.sensor_units < 1:
            raise ValueError("SimConfig.sensor_units must be at least 1")
        if self.seed < 0:
            raise ValueError("SimConfig.seed must be >= 0")
        if self.workers < 0:
            raise ValueError("SimConfig.workers must be >= 0 (0: one per CPU)")


def sensor_units(cfg: SimConfig) -> list[optics.Optics]:
    """The dataset's sensor units, drawn from the seed."""
    spec = get_sensor(cfg.sensor)
    rng = np.random.default_rng([cfg.seed, 1_000_003])
    return [optics.Optics.random(rng, markers=spec.markers) for _ in range(cfg.sensor_units)]


def assign_splits(strata: list[str], fractions: tuple[float, float, float], seed: int) -> list[str]:
    """Split objects so each stratum's objects (a material's; on a product line a material's
    parts of one defect class) spread over the splits in the fractions."""
    rng = np.random.default_rng([seed, 2_000_003])
    by_material: dict[str, list[int]] = defaultdict(list)
    for i, m in enumerate(strata):
        by_material[m].append(i)
    out = [""] * len(strata)
    # Carry the rounding over materials so the totals match the fractions.
    carry = np.zeros(3)
    for m in sorted(by_material):
        idx = by_material[m]
        rng.shuffle(idx)
        want = np.asarray(fractions) * len(idx) + carry
        counts = np.floor(want).astype(int)
        rest = len(idx) - counts.sum()
        for j in np.argsort(-(want - counts))[:rest]:
            counts[j] += 1
        carry = want - counts
        k = 0
        for split, n in zip(SPLITS, counts, strict=True):
            for i in idx[k : k + n]:
                out[i] = split
            k += n
    return out


def _generate_object(job: tuple[int, SimConfig, str]) -> list[dict]:
    index, cfg, out_dir = job
    out = Path(out_dir)
    spec = get_sensor(cfg.sensor)
    units = sensor_units(cfg)
    rng = np.random.default_rng([cfg.seed, index])
    from vitatouch.sim.lines import get_line

    line = get_line(cfg.line) if cfg.line else None
    obj = sample_object(
        index, rng, defect_rate=cfg.defect_rate, defect_types=tuple(cfg.defect_types), line=line
    )
    rows = []
    for k in range(cfg.pairs_per_object):
        touch = sample_touch(obj, k, rng, sensor_units=cfg.sensor_units)
        view = render_view(obj, touch)
        clip_rel, clip_info = None, {}
        if cfg.clips:
            frames, forces, pr = render_press_clip(obj, touch, spec, units[touch.sensor_unit])
            tac = frames[-1]
            clip_rel = f"tactile_clip/{touch.pair_id}"
            clip_info = {"clip_frames": len(frames), "clip_forces_n": forces}
            _write_clip(out / clip_rel, frames, forces, spec.fps, cfg.image_format)
        else:
            tac, pr = render_tactile_frame(obj, touch, spec, units[touch.sensor_unit])
        rgb_rel = f"rgb/{touch.pair_id}.{cfg.image_format}"
        tac_rel = f"tactile/{touch.pair_id}.{cfg.image_format}"
        save_rgb(out / rgb_rel, view, quality=92)
        save_rgb(out / tac_rel, tac, quality=95)
        if cfg.heightmaps:
            np.save(out / "heightmaps" / f"{touch.pair_id}.npy", pr.deformation_mm, allow_pickle=False)
        mat = obj.material
        d = obj.defect
        rows.append(
            {
                "pair_id": touch.pair_id,
                "object_id": obj.object_id,
                "line": cfg.line or "mixed",
                "rgb": rgb_rel,
                "tactile": tac_rel,
                "tactile_background": f"tactile/background_unit{touch.sensor_unit}.png",
                **({"tactile_clip": clip_rel} if clip_rel else {}),
                "labels": {
                    "hardness": mat.hardness,
                    "roughness": mat.roughness,
                    "material": prompts.descriptor_answer(mat.descriptors),
                    "material_name": mat.name,
                    "defect": obj.defect_label,
                    "defect_presence": "Normal" if d is None else "Defective",
                    "defect_site": obj.defect_site_label,
                },
                "truth": {
                    "category": mat.category,
                    "descriptors": list(mat.descriptors),
                    "shape": obj.shape,
                    "size_mm": [round(v, 2) for v in obj.size_mm],
                    "curvature_mm": None if not np.isfinite(obj.curvature_mm) else round(obj.curvature_mm, 2),
                    "stiffness_ratio": round(obj.stiffness, 3),
                    "rms_mm": round(obj.rms_mm, 5),
                    "texture": mat.texture,
                    "texture_pitch_mm": round(obj.texture_pitch_mm, 3),
                    "texture_depth_mm": round(obj.texture_depth_mm, 4),
                    "defect": None if d is None else dataclasses.asdict(d),
                    # Pixels of the tactile frame the defect changes beyond the noise (0: none).
                    "defect_footprint_px": defect_footprint(obj, touch, spec, units[touch.sensor_unit], tac),
                    "site": touch.site,
                    "force_n": round(touch.force_n, 2),
                    "max_depth_mm": round(float(pr.deformation_mm.max()), 4),
                    "contact_area_mm2": round(float(pr.contact_mask.sum()) * spec.mm_per_px**2, 2),
                    "sensor_unit": touch.sensor_unit,
                    "occluder": touch.occluder,
                    "glare": round(touch.glare * mat.gloss, 3),
                    **clip_info,
                },
            }
        )
    return rows


def _is_vitasim(folder: Path) -> bool:
    try:
        return json.loads((folder / "datasheet.json").read_text()).get("generator") == "VitaSim"
    except (OSError, ValueError, AttributeError):
        return False


def _check_out_dir(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise VitaTouchError(f"--out {out} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()) and not _is_vitasim(out):
        raise VitaTouchError(f"--out {out} is not empty and not a VitaSim dataset; choose a new folder")


def write_dataset(out: Path, cfg: SimConfig, *, progress: bool = True) -> dict:
    """Generate the dataset and return a summary (counts and where things are).

    The dataset is written into a hidden sibling folder and moved into place only when it is
    complete, so an interrupted run leaves ``out`` as it was (a previous VitaSim dataset stays
    whole until the new one replaces it).
    """
    final = Path(out)
    try:
        spec: SensorSpec = get_sensor(cfg.sensor)
    except ValueError as exc:
        raise VitaTouchError(str(exc)) from None
    _check_out_dir(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    out = final.parent / f".{final.name}.vitasim-partial"
    shutil.rmtree(out, ignore_errors=True)  # debris of an earlier interrupted run
    (out / "rgb").mkdir(parents=True)
    (out / "tactile").mkdir()
    if cfg.clips:
        (out / "tactile_clip").mkdir()
    if cfg.heightmaps:
        (out / "heightmaps").mkdir()

    units = sensor_units(cfg)
    for k, unit in enumerate(units):
        bg = optics.render_background(spec, unit, rng=np.random.default_rng([cfg.seed, 3_000_017, k]))
        save_rgb(out / "tactile" / f"background_unit{k}.png", bg)
    atomic_write(
        out / "sensor.json",
        json.dumps({"sensor": spec.to_dict(), "units": [_optics_dict(u) for u in units]}, indent=2),
    )

    jobs = [(i, cfg, str(out)) for i in range(cfg.objects)]
    workers = cfg.workers or os.cpu_count() or 1
    rows: list[dict] = []
    from tqdm import tqdm

    bar = tqdm(total=cfg.objects, unit="obj", desc="vitasim", disable=not progress)
    if workers > 1 and cfg.objects > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(workers, cfg.objects)) as pool:
            for r in pool.imap(_generate_object, jobs, chunksize=1):
                rows.extend(r)
                bar.update()
    else:
        for job in jobs:
            rows.extend(_generate_object(job))
            bar.update()
    bar.close()

    # On a product line the classes are what is asked, so a material's Normal parts and each of
    # its defects spread over the splits alike; stratified by material alone, a line of 24 Normal
    # parts could test on one material's and train on the other's (docs/vitasim.md#product-lines).
    strata = [
        r["labels"]["material_name"] + (f" | {r['labels']['defect_site']}" if cfg.line else "")
        for r in rows[:: cfg.pairs_per_object]
    ]
    splits = assign_splits(strata, cfg.split, cfg.seed)
    split_of = {r["object_id"]: s for r, s in zip(rows[:: cfg.pairs_per_object], splits, strict=True)}
    for r in rows:
        r["split"] = split_of[r["object_id"]]

    atomic_write(out / "pairs.jsonl", "".join(json.dumps(r) + "\n" for r in rows))
    atomic_write(out / "annotations.jsonl", _annotations(rows, cfg.seed))
    atomic_write(out / "manifest.csv", _manifest(rows))
    from vitatouch.sim.datasheet import write_datasheet

    sheet = write_datasheet(out, rows, cfg, spec)
    _swap_into_place(out, final)
    return {
        "out": str(final),
        "objects": cfg.objects,
        "pairs": len(rows),
        "annotations": len(rows) * len(prompts.TASKS),
        "splits": dict(Counter(r["split"] for r in rows)),
        "baselines": sheet.get("baselines", {}).get("summary"),
    }


def _write_clip(folder: Path, frames: list[np.ndarray], forces: list[float], fps: float, fmt: str) -> None:
    """A press clip as a frame folder (the station's clip format): ``NN.<fmt>`` in time order
    and ``clip.json`` with the frame rate and each frame's force."""
    folder.mkdir()
    names = [f"{i:02d}.{fmt}" for i in range(len(frames))]
    for name, frame in zip(names, frames, strict=True):
        save_rgb(folder / name, frame, quality=95)
    (folder / "clip.json").write_text(json.dumps({"names": names, "fps": fps, "forces": forces}))


def _swap_into_place(partial: Path, final: Path) -> None:
    old = final.parent / f".{final.name}.vitasim-old"
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        if any(final.iterdir()):
            final.rename(old)
        else:
            final.rmdir()
    partial.rename(final)
    shutil.rmtree(old, ignore_errors=True)


def _optics_dict(unit: optics.Optics) -> dict:
    d = dataclasses.asdict(unit)
    d["lights"] = [dataclasses.asdict(lt) for lt in unit.lights]
    return d


def _annotations(rows: list[dict], seed: int) -> str:
    rng = np.random.default_rng([seed, 4_000_037])
    task_label = {
        "hardness": "hardness",
        "roughness": "roughness",
        "material": "material",
        "defect": "defect_site",
    }
    lines = []
    for r in rows:
        held_out = r["split"] != "train"
        for task in prompts.TASKS:
            options = prompts.instructions(task, held_out=held_out)
            label_set = task_label[task]
            lines.append(
                json.dumps(
                    {
                        "id": f"{r['pair_id']}_{task}",
                        "pair_id": r["pair_id"],
                        "object_id": r["object_id"],
                        "split": r["split"],
                        "task": task,
                        "label_set": label_set,
                        "rgb": r["rgb"],
                        "tactile": r["tactile"],
                        "tactile_background": r["tactile_background"],
                        **({"tactile_clip": r["tactile_clip"]} if r.get("tactile_clip") else {}),
                        "instruction": options[int(rng.integers(len(options)))],
                        "answer": r["labels"][label_set],
                    }
                )
                + "\n"
            )
    return "".join(lines)


def _manifest(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    clips = any(r.get("tactile_clip") for r in rows)
    w.writerow(
        ["rgb", "tactile", "tactile_background", *(["tactile_clip"] if clips else []), "part_id", *LABEL_SETS]
    )
    for r in rows:
        w.writerow(
            [
                r["rgb"],
                r["tactile"],
                r["tactile_background"],
                *([r.get("tactile_clip") or ""] if clips else []),
                r["object_id"],
                *(r["labels"][k] for k in LABEL_SETS),
            ]
        )
    return buf.getvalue()
