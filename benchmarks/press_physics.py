"""What VitaSim's press shows of hardness (``vitatouch bench press-physics``).

VitaSim renders a touch from the gel's deformation alone (:mod:`vitatouch.tactile.contact`: the
gel and the part compress in series; :mod:`vitatouch.tactile.optics`: shading of the gel's
normals and marker motion down its slopes), so whatever a press clip says of hardness has to be
in how that deformation differs between a hard and a soft part. This measures it directly, with
no model: the same surface (a flat face and a curved one, with a fine random relief) pressed by a
hard (metal), a firm (plastic) and a soft (rubber) part to the same forces, and for each the
approach, the gel's imprint (mean and deepest), the contact share, the frames of the press at the
station's speed, and how far the rendered frames are from the hard part's at that force next to
how far the hard part's own frames at the two forces are from each other.
"""

from __future__ import annotations

import numpy as np

#: One stiffness ratio (part / gel) a class: the geometric middle of VitaSim's ranges.
STIFFNESS = {
    "hard": float(np.sqrt(3e3 * 3e4)),
    "firm": float(np.sqrt(40 * 400)),
    "soft": float(np.sqrt(0.6 * 3.0)),
}
FORCES_N = (2.0, 6.0)
FACES_MM = {"flat": float("inf"), "curved R=40 mm": 40.0}
SPEED_MM_S = 0.5  # the middle of vitatouch.sim.render.PRESS_SPEED_MM_S


def run(relief_mm: float = 0.002, seed: int = 0) -> dict:
    """The table of :mod:`benchmarks.press_physics` (rows as dicts) and its Markdown."""
    from vitatouch.tactile import optics
    from vitatouch.tactile.contact import press
    from vitatouch.tactile.specs import SENSORS

    spec = SENSORS["gelsight_mini"]
    h, w = spec.shape
    y = (np.mgrid[0:h, 0:w][0] - h / 2) * spec.mm_per_px
    relief = np.random.default_rng(seed).normal(0, relief_mm, (h, w))
    unit = optics.Optics.random(np.random.default_rng(seed), markers=spec.markers)
    step = SPEED_MM_S / spec.fps
    rows = []
    for face, radius in FACES_MM.items():
        surf = relief - (y**2 / (2 * radius) if np.isfinite(radius) else 0.0)
        frames, face_rows = {}, []
        for force in FORCES_N:
            for name, ratio in STIFFNESS.items():
                pr = press(surf, spec, force_n=force, stiffness_ratio=ratio)
                img = optics.render_tactile(
                    pr.deformation_mm, spec, unit, rng=np.random.default_rng(seed + 7)
                )
                frames[(name, force)] = img.astype(np.float32)
                face_rows.append(
                    {
                        "face": face,
                        "part": name,
                        "stiffness_ratio": round(ratio, 2),
                        "force_n": force,
                        "approach_mm": round(pr.approach_mm, 4),
                        "imprint_mean_mm": round(float(pr.deformation_mm.mean()), 4),
                        "imprint_max_mm": round(float(pr.deformation_mm.max()), 4),
                        "contact_share": round(float(pr.contact_mask.mean()), 3),
                        "press_frames": round(pr.approach_mm / step, 1),
                    }
                )
        forces_apart = float(np.abs(frames[("hard", FORCES_N[0])] - frames[("hard", FORCES_N[1])]).mean())
        for r in face_rows:
            hard = frames[("hard", r["force_n"])]
            r["frame_vs_hard_same_force"] = round(
                float(np.abs(frames[(r["part"], r["force_n"])] - hard).mean()), 2
            )
            r["hard_frames_between_forces"] = round(forces_apart, 2)
        rows += face_rows
    return {"sensor": "gelsight_mini", "speed_mm_s": SPEED_MM_S, "rows": rows, "markdown": markdown(rows)}


def markdown(rows: list[dict]) -> str:
    out = [
        "| face | part | force | approach | imprint mean / deepest | contact | press frames "
        "| frame vs hard, same force | hard at 2 N vs 6 N |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['face']} | {r['part']} | {r['force_n']:.0f} N | {r['approach_mm']:.3f} mm | "
            f"{r['imprint_mean_mm']:.4f} / {r['imprint_max_mm']:.4f} mm | {100 * r['contact_share']:.0f}% | "
            f"{r['press_frames']:.1f} | {r['frame_vs_hard_same_force']:.2f} | "
            f"{r['hard_frames_between_forces']:.2f} |"
        )
    return "\n".join(out)
