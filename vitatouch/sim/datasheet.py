"""The dataset's datasheet: counts per class and split, a contact sheet, and baselines.

The baselines answer "is this data trivially separable?": a logistic regression on colour
histograms of both images (what a shortcut would use) against linear probes on frozen
EfficientNet-Lite0 features of the camera view, the tactile frame (minus its background), and
both. A dataset where the histogram baseline comes close to the probes would be too easy.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from vitatouch.files import atomic_write
from vitatouch.imageio import load_rgb
from vitatouch.sim.writer import SPLITS, SimConfig
from vitatouch.tactile.specs import SensorSpec


def counts(rows: list[dict]) -> dict:
    """Pairs per class per split for every label set."""
    out: dict[str, dict[str, dict[str, int]]] = {}
    for label_set in ("hardness", "roughness", "material_name", "defect", "defect_presence", "defect_site"):
        table: dict[str, dict[str, int]] = {}
        for split in SPLITS:
            c = Counter(r["labels"][label_set] for r in rows if r["split"] == split)
            for k, v in c.items():
                table.setdefault(k, {s: 0 for s in SPLITS})[split] = v
        out[label_set] = dict(sorted(table.items()))
    return out


def defect_visibility(rows: list[dict]) -> dict:
    """Per defect type: its touches, and how many of them leave a footprint in the tactile frame
    (``truth.defect_footprint_px`` > 0; in the rest the change stays below the noise), with the
    median footprint of those that do."""
    by_type: dict[str, list[int]] = {}
    for r in rows:
        if r["labels"]["defect"] != "Normal" and "defect_footprint_px" in r["truth"]:
            by_type.setdefault(r["labels"]["defect"], []).append(int(r["truth"]["defect_footprint_px"]))
    return {
        kind: {
            "touches": len(px),
            "felt": sum(p > 0 for p in px),
            "median_footprint_px": int(np.median([p for p in px if p > 0])) if any(px) else 0,
        }
        for kind, px in sorted(by_type.items())
    }


def contact_sheet(out: Path, rows: list[dict], *, per_row: int = 5, tile: int = 160) -> Path:
    """One pair per material (camera | tactile), labelled, as a PNG."""
    seen: dict[str, dict] = {}
    for r in rows:
        seen.setdefault(r["labels"]["material_name"], r)
    tiles = []
    for name, r in sorted(seen.items()):
        rgb = _fit(load_rgb(out / r["rgb"]), tile, tile * 3 // 4)
        tac = _fit(load_rgb(out / r["tactile"]), tile, tile * 3 // 4)
        pair = np.concatenate([rgb, tac], axis=1)
        band = np.full((30, pair.shape[1], 3), 255, np.uint8)
        lab = r["labels"]
        cv2.putText(band, name[:38], (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(
            band,
            f"{lab['hardness']} / {lab['roughness']} / {lab['defect_site']}",
            (4, 25),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.36,
            (60, 60, 60),
            1,
            cv2.LINE_AA,
        )
        tiles.append(np.concatenate([pair, band], axis=0))
    blank = np.full_like(tiles[0], 255)
    while len(tiles) % per_row:
        tiles.append(blank)
    grid = np.concatenate(
        [np.concatenate(tiles[i : i + per_row], axis=1) for i in range(0, len(tiles), per_row)], axis=0
    )
    path = out / "contact_sheet.png"
    cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    return path


def _fit(image: np.ndarray, w: int, h: int) -> np.ndarray:
    """Resize into a w x h tile keeping the aspect ratio (DIGIT frames are portrait)."""
    scale = min(w / image.shape[1], h / image.shape[0])
    small = cv2.resize(
        image,
        (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale))),
        interpolation=cv2.INTER_AREA,
    )
    tile = np.full((h, w, 3), 255, np.uint8)
    y0, x0 = (h - small.shape[0]) // 2, (w - small.shape[1]) // 2
    tile[y0 : y0 + small.shape[0], x0 : x0 + small.shape[1]] = small
    return tile


def write_datasheet(out: Path, rows: list[dict], cfg: SimConfig, spec: SensorSpec) -> dict:
    """Write datasheet.json / datasheet.md / contact_sheet.png and return the datasheet."""
    sheet: dict = {
        "generator": "VitaSim",
        "seed": cfg.seed,
        "objects": cfg.objects,
        "pairs_per_object": cfg.pairs_per_object,
        "pairs": len(rows),
        "sensor": spec.name,
        "sensor_units": cfg.sensor_units,
        "defect_rate": cfg.defect_rate,
        "splits": {
            s: {
                "objects": len({r["object_id"] for r in rows if r["split"] == s}),
                "pairs": sum(r["split"] == s for r in rows),
            }
            for s in SPLITS
        },
        "counts": counts(rows),
        "defect_visibility": defect_visibility(rows),
    }
    contact_sheet(out, rows)
    if cfg.baselines:
        from vitatouch.sim.baselines import run_baselines

        sheet["baselines"] = run_baselines(out, rows)
    atomic_write(out / "datasheet.json", json.dumps(sheet, indent=2))
    atomic_write(out / "datasheet.md", _markdown(sheet))
    return sheet


def _markdown(sheet: dict) -> str:
    lines = [
        f"# VitaSim datasheet (seed {sheet['seed']})",
        "",
        f"{sheet['objects']} objects, {sheet['pairs']} pairs, sensor `{sheet['sensor']}` "
        f"({sheet['sensor_units']} units), defect rate {sheet['defect_rate']}.",
        "",
        "| split | objects | pairs |",
        "|---|---|---|",
    ]
    for s, v in sheet["splits"].items():
        lines.append(f"| {s} | {v['objects']} | {v['pairs']} |")
    for label_set, table in sheet["counts"].items():
        lines += ["", f"## {label_set}", "", "| class | train | val | test |", "|---|---|---|---|"]
        for k, v in table.items():
            lines.append(f"| {k} | {v['train']} | {v['val']} | {v['test']} |")
    vis = sheet.get("defect_visibility")
    if vis:
        lines += [
            "",
            "## Defects the tactile frame shows",
            "",
            "Each defective touch rendered again without its defect: a touch is felt where the "
            "defect changes some pixels by more than the sensor's noise. In the others (shallow "
            "defects on soft or busy surfaces) the change stays below it: touch alone can hardly "
            "show them.",
            "",
            "| defect | touches | felt | median footprint (px) |",
            "|---|---|---|---|",
        ]
        for kind, v in vis.items():
            share = v["felt"] / v["touches"] if v["touches"] else 0.0
            felt = f"{v['felt']} ({share:.0%})"
            lines.append(f"| {kind} | {v['touches']} | {felt} | {v['median_footprint_px']} |")
    b = sheet.get("baselines")
    if b:
        lines += [
            "",
            "## Baselines (test-split accuracy)",
            "",
            b["note"],
            "",
            "| task | majority | colour histograms | vision probe | touch probe | vision + touch probe |",
            "|---|---|---|---|---|---|",
        ]
        for task, r in b["tasks"].items():
            lines.append(
                f"| {task} | {r['majority']:.3f} | {r['colour_histogram']:.3f} | "
                f"{r['vision_probe']:.3f} | {r['touch_probe']:.3f} | "
                f"{r['fused_probe']:.3f} |"
            )
    lines += ["", "![contact sheet](contact_sheet.png)", ""]
    return "\n".join(lines)
