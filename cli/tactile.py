"""``vitatouch sim``, ``calibrate``, ``calibrate-sim``, ``reconstruct``: VitaSim data, tactile optics."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from cli.common import check_writable
from vitatouch.errors import VitaTouchError


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Fit a sensor calibration from ball presses."""
    import csv

    from vitatouch.errors import CalibrationError, ImageError
    from vitatouch.imageio import IMAGE_SUFFIXES, load_rgb
    from vitatouch.tactile.calibration import Circle, detect_contact_circle, fit_calibration

    images_dir = Path(args.images)
    if not images_dir.is_dir():
        raise VitaTouchError(f"--images {images_dir} is not a folder")
    if args.epochs < 1:
        raise VitaTouchError(f"--epochs must be at least 1, got {args.epochs}")
    out = Path(args.out)
    check_writable(out, "--out")  # before a fit of a minute, not after it
    background_path = Path(args.background)
    background = load_rgb(background_path, what="background", allow_grey=False)
    manual: dict[str, Circle] = {}
    if args.circles:
        if not Path(args.circles).is_file():
            raise VitaTouchError(f"--circles {args.circles} does not exist")
        try:
            with open(args.circles, newline="") as f:
                for row in csv.DictReader(f):
                    name = row.get("png") or row.get("image") or row.get("file")
                    manual[Path(name).name] = Circle(
                        float(row["center_x_px"]), float(row["center_y_px"]), float(row["contact_radius_px"])
                    )
        except (OSError, KeyError, TypeError, ValueError) as exc:
            raise VitaTouchError(
                f"--circles {args.circles}: expected columns png, center_x_px, center_y_px, "
                f"contact_radius_px ({exc})"
            ) from None
    files = sorted(
        p
        for p in images_dir.iterdir()
        if p.suffix.lower() in IMAGE_SUFFIXES and p.resolve() != background_path.resolve()
    )
    if not files:
        raise VitaTouchError(f"--images {images_dir} holds no images")
    if manual and not {p.name for p in files} & set(manual):
        raise VitaTouchError(f"--circles {args.circles} names none of the images in {images_dir}")
    presses = []
    for path in files:
        try:
            image = load_rgb(path, what="press image", allow_grey=False)
            if image.shape != background.shape:
                if not presses:
                    # The first press already disagrees: the background is the odd one out.
                    raise VitaTouchError(
                        f"press {path.name} is {image.shape[1]}x{image.shape[0]} but the "
                        f"background is {background.shape[1]}x{background.shape[0]}; capture "
                        "both with the same sensor settings"
                    )
                print(
                    f"calibrate: skipping {path.name}: is {image.shape[1]}x{image.shape[0]}, "
                    f"the background {background.shape[1]}x{background.shape[0]}",
                    file=sys.stderr,
                )
                continue
            circle = manual.get(path.name) or detect_contact_circle(image, background)
        except ImageError as exc:
            print(f"calibrate: skipping {path.name}: {exc}", file=sys.stderr)
            continue
        except CalibrationError as exc:
            print(f"calibrate: skipping {path.name}: {exc}", file=sys.stderr)
            continue
        presses.append((image, circle))
        if args.verbose:
            print(
                f"calibrate: {path.name}: circle x={circle.x:.1f} y={circle.y:.1f} r={circle.r:.1f} px",
                file=sys.stderr,
            )
    t0 = time.perf_counter()
    cal = fit_calibration(
        presses,
        background,
        args.ball_radius_mm,
        args.mm_per_px,
        epochs=args.epochs,
        seed=args.seed,
        progress=args.verbose,
    )
    cal.meta["sensor"] = args.sensor
    cal.meta["background"] = background_path.name
    cal.save(out)
    print(
        json.dumps(
            {
                "calibration": str(out),
                "presses": len(presses),
                "skipped": len(files) - len(presses),
                "train_l1": round(cal.meta["train_l1"], 4),
                "fit_s": round(time.perf_counter() - t0, 1),
                "frame": [int(background.shape[1]), int(background.shape[0])],
                "mm_per_px": args.mm_per_px,
            }
        )
    )
    return 0


def cmd_calibrate_sim(args: argparse.Namespace) -> int:
    """Fit and write the calibrations of ``vitatouch sim``'s simulated GelSight Mini units (the
    shipped ``checkpoints/tactile/gelsight_mini_sim`` were made so)."""
    from vitatouch.tactile.sim_units import fit_sim_calibrations

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise VitaTouchError(f"--out {out} is a file; give a folder")
    if args.epochs < 1:
        raise VitaTouchError(f"--epochs must be 1 or more, not {args.epochs}")
    written = fit_sim_calibrations(out, sim_seed=args.sim_seed, epochs=args.epochs, progress=not args.quiet)
    print(json.dumps({"calibrations": [str(w) for w in written]}))
    return 0


def cmd_reconstruct(args: argparse.Namespace) -> int:
    """Tactile image -> heightmap (float32 .npy, mm, positive where the gel is pressed in)."""
    import numpy as np

    from vitatouch.imageio import load_rgb
    from vitatouch.tactile.calibration import Calibration
    from vitatouch.tactile.reconstruct import Reconstructor

    out = Path(args.out)
    check_writable(out, "--out")
    png = Path(args.png) if args.png else None
    if png is not None:
        if png.suffix.lower() != ".png":
            raise VitaTouchError(f"--png {png} must end in .png")
        check_writable(png, "--png")
    cal = Calibration.load(args.calib)
    background = load_rgb(args.background, what="background", allow_grey=False)
    image = load_rgb(args.image, what="tactile image", allow_grey=False)
    t0 = time.perf_counter()
    rec = Reconstructor(cal, background)(image)
    ms = (time.perf_counter() - t0) * 1000
    # Write both outputs to temporary names first; rename only when both are complete.
    tmp = out.with_name(f".{out.name}.tmp.npy")
    tmp_png = png.with_name(f".{png.name}.tmp.png") if png else None
    try:
        np.save(tmp, rec.height_mm.astype(np.float32), allow_pickle=False)
        if png is not None:
            from vitatouch.tactile.viz import save_depth_png

            save_depth_png(tmp_png, rec.height_mm, rec.mm_per_px)
            tmp_png.replace(png)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
        if tmp_png is not None:
            tmp_png.unlink(missing_ok=True)
    print(
        json.dumps(
            {
                "heightmap": str(out),
                "shape": list(rec.height_mm.shape),
                "max_depth_mm": round(rec.max_depth_mm, 4),
                "contact_area_mm2": round(rec.contact_area_mm2, 3),
                "latency_ms": round(ms, 1),
            }
        )
    )
    return 0


def cmd_sim(args: argparse.Namespace) -> int:
    """Generate a VitaSim dataset."""
    from vitatouch.sim.lines import get_line
    from vitatouch.sim.writer import SimConfig, write_dataset

    if args.line:
        try:
            get_line(args.line)
        except ValueError as exc:
            raise VitaTouchError(f"--line: {exc}") from None

    try:
        cfg = SimConfig(
            objects=args.objects,
            pairs_per_object=args.pairs_per_object,
            seed=args.seed,
            sensor=args.sensor,
            image_format=args.format,
            workers=args.workers,
            defect_rate=args.defect_rate,
            defect_types=tuple(t.strip() for t in args.defect_types.split(",") if t.strip()),
            line=args.line or "",
            heightmaps=args.heightmaps,
            baselines=not args.no_baselines,
            clips=not args.no_clips,
        )
    except ValueError as exc:  # the config names the field; say it as the flag
        raise VitaTouchError(str(exc).replace("SimConfig.", "--").replace("_", "-")) from None
    summary = write_dataset(Path(args.out), cfg, progress=not args.quiet)
    print(json.dumps(summary))
    return 0


def register(sub) -> None:
    """Add this group's subcommands to the ``vitatouch`` parser."""
    p = sub.add_parser("sim", help="generate a VitaSim paired RGB + tactile dataset")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--objects",
        type=int,
        default=400,
        help="number of objects (default 400; the paper's VitaSet has 186)",
    )
    p.add_argument("--pairs-per-object", type=int, default=7, help="pairs per object (default 7)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sensor", default="gelsight_mini", help="gelsight_mini, digit or a .json spec")
    p.add_argument("--format", choices=["jpg", "png"], default="jpg", help="image files")
    p.add_argument("--defect-rate", type=float, default=0.5, help="share of objects with a defect")
    p.add_argument(
        "--defect-types",
        default="scratch,dent,crack,burr,pit",
        help="defect types drawn, comma-separated (default: all five)",
    )
    p.add_argument(
        "--line",
        help="one product line's parts and its two defects (machined_aluminium, sheet_steel_panel, "
        "ceramic_tile, cast_iron_housing, moulded_abs_cover, float_glass_pane); default: every material",
    )
    p.add_argument("--workers", type=int, default=0, help="processes (default: CPU count)")
    p.add_argument(
        "--heightmaps", action="store_true", help="also write ground-truth gel deformation maps (.npy, mm)"
    )
    p.add_argument("--no-baselines", action="store_true", help="skip the datasheet's baselines")
    p.add_argument(
        "--no-clips",
        action="store_true",
        help="write each touch's single frame only, not its press clip (tactile_clip/<pair>/)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("calibrate", help="fit a tactile sensor calibration from ball presses")
    p.add_argument("--images", required=True, help="folder of ball-press frames")
    p.add_argument("--background", required=True, help="frame with nothing pressed")
    p.add_argument("--ball-radius-mm", type=float, required=True)
    p.add_argument("--mm-per-px", type=float, required=True)
    p.add_argument("--out", required=True, help="calibration file to write (.safetensors)")
    p.add_argument(
        "--circles",
        help="CSV of manual circles: png, center_x_px, center_y_px, contact_radius_px (others are detected)",
    )
    p.add_argument("--sensor", default="custom", help="sensor name recorded in the calibration")
    p.add_argument("--epochs", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--verbose", action="store_true")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser(
        "calibrate-sim",
        help="fit the calibrations of vitatouch sim's simulated GelSight Mini units",
        description="Render ball presses with each simulated unit's optics (as vitatouch sim --seed "
        "SIM_SEED draws them) and fit one calibration a unit, unit{k}.safetensors, with its "
        "background's thumbnail so the station picks the nearest unit.",
    )
    p.add_argument("--out", required=True, help="folder to write unit{k}.safetensors into")
    p.add_argument("--sim-seed", type=int, default=0, help="vitatouch sim's seed whose units are fitted")
    p.add_argument("--epochs", type=int, default=200)
    p.add_argument("--quiet", action="store_true", help="no progress")
    p.set_defaults(func=cmd_calibrate_sim)

    p = sub.add_parser("reconstruct", help="tactile image -> heightmap in mm (.npy)")
    p.add_argument("--calib", required=True)
    p.add_argument("--background", required=True)
    p.add_argument("--image", required=True)
    p.add_argument("--out", required=True, help="float32 .npy, mm, positive where pressed in")
    p.add_argument("--png", help="also write a depth plot with a scale bar")
    p.set_defaults(func=cmd_reconstruct)
