"""The ``vitatouch`` command: one entry point, each subcommand a plain function.

The names and flags follow the command-line contract in ARCHITECTURE.md. Bad input ends with one
line on stderr and exit status 2; a traceback means a bug. This module is the composition root:
its subcommands import ``storage`` (and later ``finetune``, ``app``) inside their functions; no
other module of ``vitatouch`` does.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from vitatouch.errors import VitaTouchError, one_line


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
    _check_writable(out, "--out")  # before a fit of a minute, not after it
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


def cmd_reconstruct(args: argparse.Namespace) -> int:
    """Tactile image -> heightmap (float32 .npy, mm, positive where the gel is pressed in)."""
    import numpy as np

    from vitatouch.imageio import load_rgb
    from vitatouch.tactile.calibration import Calibration
    from vitatouch.tactile.reconstruct import Reconstructor

    out = Path(args.out)
    _check_writable(out, "--out")
    png = Path(args.png) if args.png else None
    if png is not None:
        if png.suffix.lower() != ".png":
            raise VitaTouchError(f"--png {png} must end in .png")
        _check_writable(png, "--png")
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
    from vitatouch.sim.writer import SimConfig, write_dataset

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
            heightmaps=args.heightmaps,
            baselines=not args.no_baselines,
        )
    except ValueError as exc:  # the config names the field; say it as the flag
        raise VitaTouchError(str(exc).replace("SimConfig.", "--").replace("_", "-")) from None
    summary = write_dataset(Path(args.out), cfg, progress=not args.quiet)
    print(json.dumps(summary))
    return 0


def _check_writable(path: Path, flag: str) -> None:
    """Refuse an output path that cannot be written, before any work is done."""
    import os

    if path.is_dir():
        raise VitaTouchError(f"{flag} {path} is a folder; give a file name")
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise VitaTouchError(f"{flag}: cannot create folder {parent} ({exc.strerror})") from None
    if not os.access(parent, os.W_OK):
        raise VitaTouchError(f"{flag}: folder {parent} is not writable")


def _open_store(args: argparse.Namespace, *, must_exist: bool = False):
    """The store named by ``--db`` / ``--data-dir``; any failure to open it is one line.

    ``must_exist``: refuse to create a new, empty SQLite store (export and backup of a mistyped
    path would otherwise "succeed" with nothing in them).
    """
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError, NoSuchModuleError, SQLAlchemyError

    from storage.errors import StorageError
    from storage.repository import Store

    try:
        url = make_url(args.db) if args.db else None
    except ArgumentError:
        raise VitaTouchError(
            f"--db {args.db!r} is not a database URL (for example "
            "sqlite:///data/vitatouch.db or "
            "postgresql+psycopg://user@host/db)"
        ) from None
    data_dir = args.data_dir
    if data_dir is None:
        # A SQLite file names its own data dir (blobs beside it); otherwise ./data.
        if (
            url is not None
            and url.get_backend_name() == "sqlite"
            and url.database
            and url.database != ":memory:"
        ):
            data_dir = str(Path(url.database).parent)
        else:
            data_dir = "data"
    shown = url.render_as_string(hide_password=True) if url is not None else "the default database"
    if must_exist:
        from storage.db import default_url

        sqlite = make_url(args.db or default_url(data_dir))
        if (
            sqlite.get_backend_name() == "sqlite"
            and sqlite.database not in (None, "", ":memory:")
            and not Path(sqlite.database).is_file()
        ):
            raise VitaTouchError(f"no store at {sqlite.database} (check --db / --data-dir)")
    try:
        return Store(data_dir, args.db)
    except NoSuchModuleError:
        raise VitaTouchError(f"--db {shown}: unknown database kind {url.drivername!r}") from None
    except ImportError as exc:  # the URL's driver is not installed
        raise VitaTouchError(
            f"--db {shown}: the database driver is not installed ({exc.name or exc})"
        ) from None
    except StorageError as exc:
        raise VitaTouchError(one_line(exc)) from None
    except SQLAlchemyError as exc:  # e.g. "file is not a database"
        why = getattr(exc, "orig", None) or exc
        raise VitaTouchError(f"cannot open the database {shown}: {one_line(why)}") from None


def cmd_adapt(args: argparse.Namespace) -> int:
    """Few-shot LoRA adaptation on a label set of the store (stage 3), in the foreground."""
    from finetune.jobs import (
        AdaptError,
        Runner,
        follow_run,
        format_progress,
        recover,
        spawn_worker,
        station_of,
        submit,
        worker_lock,
    )
    from finetune.lora import LoraSettings, task_for
    from storage.errors import StorageError

    if args.json:
        _check_writable(Path(args.json), "--json")
    store = _open_store(args, must_exist=True)
    try:
        try:
            given = {"top_layers": args.top_layers, "max_epochs": args.max_epochs, "lr": args.lr}
            settings = LoraSettings(seed=args.seed, **{k: v for k, v in given.items() if v is not None})
        except ValueError as exc:
            raise VitaTouchError(str(exc)) from None
        from finetune.jobs import plan_run

        classes = [c.strip() for c in args.classes.split(",") if c.strip()] if args.classes else None
        plan = plan_run(store, args.label_set, args.k, classes=classes, seed=args.seed)  # refuse first
        if not args.quiet:
            counts = ", ".join(f"{c} {plan.counts[c]}" for c in plan.classes)
            print(
                f"vitatouch adapt: {args.label_set}: {len(plan.classes)} classes ({counts}); "
                f"K={args.k}: {len(plan.train)} train, {len(plan.val)} validation, "
                f"{len(plan.test)} test",
                file=sys.stderr,
            )
        last = [""]

        def show(run_id: int, info: dict) -> None:
            line = format_progress(info)
            if not args.quiet and line != last[0]:
                last[0] = line
                print(f"run {run_id}: {line}", file=sys.stderr, flush=True)

        queue = dict(operator=args.operator, settings=settings, seed=args.seed, classes=classes)
        from vitatouch.checkpoint import default_checkpoint, read_meta

        queue["checkpoint"] = args.checkpoint or default_checkpoint()
        # With no worker for the data dir the run executes here, and this process is the data
        # dir's worker for its duration (a worker started meanwhile would take this running run
        # for a dead one). With one (the app's), the run joins its queue and is followed here.
        with worker_lock(store.data_dir) as got:
            if got:
                recover(store)
                runner = Runner(store, args.checkpoint)
                base_model = runner.base_model
                run_id = submit(store, args.label_set, args.k, base_model=base_model, **queue)
                try:
                    out = runner.execute(run_id, on_progress=lambda info: show(run_id, info))
                except KeyboardInterrupt:
                    raise VitaTouchError(f"run {run_id} interrupted; nothing was registered") from None
        if not got:
            base_model = str(read_meta(queue["checkpoint"]).get("id"))
            run_id = submit(store, args.label_set, args.k, base_model=base_model, **queue)
            print(
                f"vitatouch adapt: a worker runs for this data dir; run {run_id} is queued there",
                file=sys.stderr,
            )
            out = follow_run(store, run_id, db_url=args.db, on_progress=lambda info: show(run_id, info))
        elif store.next_queued_run(station=station_of(store.data_dir)) is not None:  # the app's, meanwhile
            spawn_worker(store.data_dir, db_url=args.db)
        if args.activate:
            store.activate_adapter(
                base_model,
                out["adapter_id"],
                operator=args.operator,
                reason=f"vitatouch adapt --activate (run {run_id})",
            )
        b, a = out["before"], out["after"]
        summary = {
            "run_id": run_id,
            "adapter": out["adapter"],
            "adapter_id": out["adapter_id"],
            "activated": bool(args.activate),
            "label_set": args.label_set,
            "k": args.k,
            "classes": list(plan.classes),
            "before": {k: b[k] for k in ("accuracy", "per_class_recall", "confusion", "n")},
            "after": {
                k: a.get(k)
                for k in (
                    "accuracy",
                    "per_class_recall",
                    "confusion",
                    "n",
                    "held_out",
                    "val_n",
                    "temperature",
                    "best_epoch",
                    "epochs",
                    "wall_s",
                )
            },
        }
        if args.json:
            Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
        print(
            f"run {run_id}: adapter {out['adapter']}: {a.get('held_out', 'validation')} accuracy "
            f"{b['accuracy']:.1%} before, {a['accuracy']:.1%} after ({a['n']} examples), "
            f"{a['wall_s']:.0f} s"
            + ("; activated" if args.activate else "; activate it with the app or --activate")
        )
        if args.activate and task_for(args.label_set) == "defect":  # what a station sorts on
            from app.services import MIN_SORT_ACCURACY

            if not a["accuracy"] >= MIN_SORT_ACCURACY:
                print(
                    "note: a station served with the default bar holds every part for a person "
                    f"with this adapter: {a['accuracy']:.1%} is under its {MIN_SORT_ACCURACY:.0%} "
                    "(set by `vitatouch serve --min-sort-accuracy`)",
                    file=sys.stderr,
                )
        return 0
    except (AdaptError, StorageError) as exc:
        raise VitaTouchError(one_line(exc)) from None
    finally:
        store.close()


def cmd_serve(args: argparse.Namespace) -> int:
    """The operator app on the embedded default (SQLite under ./data, the shipped checkpoint)."""
    if args.hash_password:
        import getpass

        from app.services import hash_password

        pw = getpass.getpass("password: ")
        if not pw or pw != getpass.getpass("again: "):
            raise VitaTouchError("the passwords are empty or differ")
        print(hash_password(pw))
        return 0
    from app.services import Station, check_min_sort_accuracy
    from app.ui import launch

    if args.min_sort_accuracy is not None:  # before anything is opened or created
        check_min_sort_accuracy(args.min_sort_accuracy)
    store = _open_store(args)  # one-line errors for a bad --db / --data-dir
    data_dir, url = store.data_dir, args.db
    store.close()
    extra = {} if args.min_sort_accuracy is None else {"min_sort_accuracy": args.min_sort_accuracy}
    station = Station(data_dir, url, checkpoint=args.checkpoint, auth_file=args.auth_file, **extra)
    print(f"vitatouch serve: http://{args.host}:{args.port} (data in {data_dir})", file=sys.stderr)
    launch(station, host=args.host, port=args.port)
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    """Import a dataset (folder manifest, VitaSim output, TVL) into the store."""
    from storage.importers import import_dataset

    with _open_store(args) as store:
        report = import_dataset(
            store, args.format, args.src, operator=args.operator, add_classes=args.add_classes
        )
    for err in report.errors:
        print(f"vitatouch import: skipped {one_line(err)}", file=sys.stderr)
    print(json.dumps(report.as_dict()))
    return 0 if not report.errors or report.added + report.existing else 2


def cmd_export(args: argparse.Namespace) -> int:
    """Export the store as JSON lines + images, or parquet tables."""
    from storage.exporters import export

    with _open_store(args, must_exist=True) as store:
        print(json.dumps(export(store, args.format, args.out)))
    return 0


def cmd_backup(args: argparse.Namespace) -> int:
    """Consistent online backup of the database and blobs."""
    from storage.backup import backup

    with _open_store(args, must_exist=True) as store:
        print(json.dumps(backup(store, args.out)))
    return 0


def cmd_pretrain(args: argparse.Namespace) -> int:
    """Train stages 1-2 on a dataset folder and write a checkpoint."""
    from vitatouch.train import TrainConfig, pretrain

    data = Path(args.data)
    if not data.is_dir():
        raise VitaTouchError(f"--data {data} is not a folder")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise VitaTouchError(f"--out {out} exists and is not a folder")
    cfg = TrainConfig(seed=args.seed)
    for name in (
        "stage1_steps",
        "stage2_steps",
        "stage1_batch",
        "stage2_batch",
        "stage2_align_batch",
        "threads",
    ):
        value = getattr(args, name)
        if value is not None:
            setattr(cfg, name, value)
    try:
        cfg.__post_init__()
    except ValueError as exc:
        raise VitaTouchError(str(exc)) from None
    result = pretrain(
        data,
        out,
        preset_name=args.preset,
        stages=args.stage,
        cfg=cfg,
        max_steps=args.max_steps,
        progress=not args.quiet,
        init=Path(args.init) if args.init else None,
        paths={k: getattr(args, f"{k}_model") for k in ("vision", "tactile", "text", "llm")},
        llm_dtype=args.llm_dtype,
    )
    print(json.dumps(result))
    return 0


def _load_engine(args: argparse.Namespace):
    from vitatouch.inference import Engine

    if args.adapter and args.adapter != "none":  # refused before the base model loads
        if not Path(args.adapter).is_dir():
            raise VitaTouchError(f"--adapter {args.adapter} is not a folder")
        if not (Path(args.adapter) / "adapter_config.json").is_file():
            raise VitaTouchError(f"--adapter {args.adapter} is not a PEFT adapter (no adapter_config.json)")
    return Engine.load(args.checkpoint, args.adapter)


def cmd_eval(args: argparse.Namespace) -> int:
    """The paper's task suite (and ablations) on a dataset's test split."""
    from vitatouch.data import load_pairs
    from vitatouch.evaluate import evaluate_pairs, markdown_table, plot_confusions

    out = Path(args.json)
    _check_writable(out, "--json")
    modalities = tuple(m.strip() for m in args.modalities.split(",") if m.strip())
    bad = set(modalities) - {"vision", "tactile"}
    if bad or not modalities:
        raise VitaTouchError(f"--modalities takes vision, tactile or both, got {args.modalities!r}")
    if args.without_stage1 and not args.ablations:
        raise VitaTouchError("--without-stage1 is a row of the ablation table: give --ablations too")
    pairs = load_pairs(args.data, splits=(args.split,))
    if args.limit:
        pairs = pairs[: args.limit]
    engine = _load_engine(args)
    variants: dict[str, tuple] = {}
    name = (
        "full"
        if set(modalities) == {"vision", "tactile"}
        else ("vision only" if modalities == ("vision",) else "touch only")
    )
    variants[name] = (engine, modalities)
    if args.ablations:
        variants.setdefault("vision only", (engine, ("vision",)))
        variants.setdefault("touch only", (engine, ("tactile",)))
        if args.without_stage1:
            from vitatouch.inference import Engine

            variants["without stage 1"] = (Engine.load(args.without_stage1, args.adapter), modalities)
    report = {
        "data": str(args.data),
        "split": args.split,
        "pairs": len(pairs),
        "checkpoint": engine.version,
        "variants": {},
    }
    t0 = time.time()
    for vname, (eng, mods) in variants.items():
        result = evaluate_pairs(
            eng.model, eng.meta, pairs, modalities=mods, engine=eng, progress=not args.quiet
        )
        report["variants"][vname] = {
            "modalities": list(mods),
            "checkpoint": eng.version,
            "metrics": result["metrics"],
        }
        if vname == name:
            report["rows"] = result["rows"]
        plot_path = out.with_name(f"{out.stem}-{vname.replace(' ', '_')}-confusion.png")
        plot_confusions(result["metrics"], plot_path, f"{vname} ({args.split} split, {len(pairs)} pairs)")
    report["wall_s"] = round(time.time() - t0, 1)
    report["metrics"] = report["variants"][name]["metrics"]
    from vitatouch.evaluate import simple_baselines

    try:
        train_pairs = load_pairs(args.data, splits=("train",))
    except VitaTouchError:
        train_pairs = []
    report["baselines"] = simple_baselines(Path(args.data), pairs, train_pairs)
    out.write_text(json.dumps(report, indent=2) + "\n")
    table = markdown_table({k: v["metrics"] for k, v in report["variants"].items()})
    floor = "".join(
        f"- {task}: "
        + ", ".join(f"{k.replace('_', ' ')} {v:.3f}" for k, v in base.items() if isinstance(v, float))
        + "\n"
        for task, base in report["baselines"].items()
    )
    out.with_suffix(".md").write_text(
        f"# VitaTouch evaluation: {args.data} ({args.split} split, {len(pairs)} pairs)\n\n{table}\n"
        f"Simple baselines on the same split:\n\n{floor}"
    )
    summary = {k: v for k, v in report["metrics"].items() if isinstance(v, float)}
    print(json.dumps({"metrics": summary, "variants": list(variants), "json": str(out)}))
    return 0


def _ask_images(
    rgb: str | None, tactile: str | None, base: Path | None = None, background: str | None = None
):
    """The RGB image, tactile image and tactile background of a question (each may be None)."""
    from vitatouch.imageio import load_rgb

    def load(path: str | None, what: str):
        if not path:
            return None
        p = Path(path)
        if base is not None and not p.is_absolute():
            p = base / p
        return load_rgb(p, what=what)

    if not rgb and not tactile:
        raise VitaTouchError("give --rgb, --tactile or both (a question needs at least one image)")
    if background and not tactile:
        raise VitaTouchError("a tactile background needs its tactile image (--tactile)")
    return load(rgb, "RGB image"), load(tactile, "tactile image"), load(background, "tactile background")


def cmd_ask(args: argparse.Namespace) -> int:
    """Ask the model about a pair: one JSON object per question."""
    if args.batch:
        if args.question or args.rgb or args.tactile or args.background:
            raise VitaTouchError(
                "--batch reads rgb, tactile, background and question from the file; "
                "do not also give --rgb/--tactile/--background/--question"
            )
        batch = Path(args.batch)
        if not batch.is_file():
            raise VitaTouchError(f"--batch {batch} does not exist")
        rows = []
        for n, line in enumerate(batch.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
                if not isinstance(row, dict):
                    raise TypeError("not an object")
            except (json.JSONDecodeError, TypeError) as exc:
                raise VitaTouchError(f"{batch}:{n}: not a JSON object ({exc})") from None
            rows.append((n, row))
        engine = _load_engine(args)
        failed = 0
        for n, row in rows:
            try:
                odd = [
                    k
                    for k in ("rgb", "tactile", "background", "question")
                    if row.get(k) is not None and not isinstance(row[k], str)
                ]
                if odd:
                    raise VitaTouchError(f"{', '.join(odd)} must be a string (a path, or the question)")
                rgb, tac, bg = _ask_images(
                    row.get("rgb"), row.get("tactile"), batch.parent, row.get("background")
                )
                if not str(row.get("question") or "").strip():
                    raise VitaTouchError("no question")
                t0 = time.perf_counter()
                ctx = engine.encode(rgb, tac, background=bg)
                answer = engine.ask(ctx, row["question"])
                result = answer.to_dict()
                result["latency_ms"] = round((time.perf_counter() - t0) * 1000, 1)
            except VitaTouchError as exc:
                failed += 1
                print(f"vitatouch ask: {batch}:{n}: {exc}", file=sys.stderr)
                result = {"error": str(exc), "line": n}
            print(json.dumps(result), flush=True)
        return 0 if failed == 0 else 2
    if not args.question or not args.question.strip():
        raise VitaTouchError("--question is required (or --batch FILE)")
    rgb, tac, bg = _ask_images(args.rgb, args.tactile, background=args.background)
    engine = _load_engine(args)
    t0 = time.perf_counter()
    ctx = engine.encode(rgb, tac, background=bg)
    answer = engine.ask(ctx, args.question)
    result = answer.to_dict()
    result["latency_ms"] = round((time.perf_counter() - t0) * 1000, 1)
    print(json.dumps(result))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """Run a benchmark and write its figures as JSON."""
    from benchmarks import run_benchmark

    result = run_benchmark(args.which, quick=args.quick)
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result))
    return 0


def _user_errors() -> tuple[type[Exception], ...]:
    """Exceptions that are the user's to fix: ours, and the store's once it is loaded."""
    errors: list[type[Exception]] = [VitaTouchError]
    if "storage.errors" in sys.modules:
        errors.append(sys.modules["storage.errors"].StorageError)
    return tuple(errors)


def build_parser() -> argparse.ArgumentParser:
    from vitatouch.config import LLM_DTYPES

    parser = argparse.ArgumentParser(
        prog="vitatouch", description="VitaTouch inspection station: tactile optics, data, model."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("sim", help="generate a VitaSim paired RGB + tactile dataset")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--objects", type=int, default=186, help="number of objects (default 186)")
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
    p.add_argument("--workers", type=int, default=0, help="processes (default: CPU count)")
    p.add_argument(
        "--heightmaps", action="store_true", help="also write ground-truth gel deformation maps (.npy, mm)"
    )
    p.add_argument("--no-baselines", action="store_true", help="skip the datasheet's baselines")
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

    p = sub.add_parser("reconstruct", help="tactile image -> heightmap in mm (.npy)")
    p.add_argument("--calib", required=True)
    p.add_argument("--background", required=True)
    p.add_argument("--image", required=True)
    p.add_argument("--out", required=True, help="float32 .npy, mm, positive where pressed in")
    p.add_argument("--png", help="also write a depth plot with a scale bar")
    p.set_defaults(func=cmd_reconstruct)

    def store_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--db", help="SQLAlchemy URL (default: sqlite:///<data-dir>/vitatouch.db)")
        p.add_argument(
            "--data-dir",
            help="folder of the database, blobs and adapters "
            "(default: the SQLite file's folder, else ./data)",
        )

    p = sub.add_parser("import", help="import a dataset into the store")
    store_args(p)
    p.add_argument("--format", required=True, choices=["folder", "vitaset", "tvl"])
    p.add_argument("--operator", help="recorded as the importer")
    p.add_argument(
        "--add-classes",
        action="store_true",
        help="let unknown values of existing label sets become new classes",
    )
    p.add_argument("src", help="manifest.csv, or the dataset's folder")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("export", help="export the store")
    store_args(p)
    p.add_argument("--format", required=True, choices=["jsonl", "parquet"])
    p.add_argument("out", help="folder (jsonl) or .parquet file")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("backup", help="consistent online backup of the store")
    store_args(p)
    p.add_argument("--out", required=True, help="an empty or new folder")
    p.set_defaults(func=cmd_backup)

    p = sub.add_parser("adapt", help="few-shot LoRA adaptation on a label set of the store")
    store_args(p)
    p.add_argument("--label-set", required=True, help="the label set to adapt to (e.g. defect)")
    p.add_argument("--k", type=int, default=5, help="training examples per class (default 5)")
    p.add_argument("--classes", help="adapt to these classes of the set only (comma-separated)")
    p.add_argument("--json", help="write the run's metrics here")
    p.add_argument("--checkpoint", help="base checkpoint (default: the shipped one)")
    p.add_argument("--operator", help="recorded as who asked for the run")
    p.add_argument("--activate", action="store_true", help="activate the adapter when it succeeds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--top-layers", type=int, help="LoRA on the top N LLM layers (0: all; default 4)")
    p.add_argument("--max-epochs", type=int, help="epochs at most (default 15; early stopping)")
    p.add_argument("--lr", type=float, help="peak learning rate (default 1e-3)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=cmd_adapt)

    p = sub.add_parser("serve", help="the operator app (Gradio) at http://127.0.0.1:7860")
    store_args(p)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=7860)
    p.add_argument("--auth-file", help="JSON users with roles; without it the app is open on 127.0.0.1 only")
    p.add_argument("--checkpoint", help="base checkpoint (default: the shipped one)")
    p.add_argument("--hash-password", action="store_true", help="print a password hash for the auth file")
    p.add_argument(
        "--min-sort-accuracy",
        type=float,
        default=None,
        metavar="FRACTION",
        help="held-out accuracy the active defect adapter must have measured for the sorter to act on "
        "its verdict (default 0.8; below it every part is held for a person; 0: always act)",
    )
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("pretrain", help="train stages 1-2 of the model on a dataset")
    p.add_argument("--data", required=True, help="dataset folder (annotations.jsonl, as `sim` writes)")
    p.add_argument("--out", required=True, help="checkpoint folder to write")
    p.add_argument("--preset", choices=["default", "test", "paper"], default="default")
    for key, what in (
        ("vision", "EVA-CLIP-G"),
        ("tactile", "AnyTouch ViT-L"),
        ("text", "a BERT text encoder"),
        ("llm", "Vicuna-7B"),
    ):
        p.add_argument(f"--{key}-model", metavar="DIR", help=f"the paper preset's {what} folder")
    p.add_argument(
        "--llm-dtype",
        choices=list(LLM_DTYPES),
        help="precision of the frozen LLM (default: the preset's; float32 for default, bfloat16 for paper)",
    )
    p.add_argument("--stage", choices=["1", "2", "all"], default="all")
    p.add_argument("--max-steps", type=int, help="cap the steps of each stage")
    p.add_argument("--stage1-steps", type=int)
    p.add_argument("--stage2-steps", type=int)
    p.add_argument("--stage1-batch", type=int)
    p.add_argument("--stage2-batch", type=int, help="pairs per stage-2 step through the LLM")
    p.add_argument(
        "--stage2-align-batch",
        type=int,
        help="pairs per stage-2 step for the shared-space terms and the tactile encoder",
    )
    p.add_argument("--threads", type=int, help="torch threads (default: torch's choice)")
    p.add_argument("--init", help="start from this checkpoint (for --stage 2 after a stage-1 run)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_pretrain)

    def model_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--checkpoint", help="checkpoint folder (default: the shipped checkpoints/default)")
        p.add_argument(
            "--adapter",
            help="PEFT LoRA adapter folder to put on the LLM (default: the checkpoint's own, "
            "the starter defect adapter; 'none': no adapter)",
        )

    p = sub.add_parser("eval", help="the paper's task suite on a dataset's test split")
    p.add_argument("--data", required=True)
    model_args(p)
    p.add_argument("--modalities", default="vision,tactile", help="vision, tactile or both")
    p.add_argument("--json", required=True, help="report to write (a .md table and plots go beside it)")
    p.add_argument("--split", default="test")
    p.add_argument("--limit", type=int, help="only the first N pairs")
    p.add_argument("--ablations", action="store_true", help="also vision only and touch only")
    p.add_argument("--without-stage1", help="with --ablations: the checkpoint trained without stage 1")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("ask", help="ask the model about a pair; prints JSON")
    p.add_argument("--rgb", help="RGB image")
    p.add_argument("--tactile", help="tactile image")
    p.add_argument(
        "--background",
        help="the tactile sensor's frame with nothing pressed (estimated from the tactile image if left out)",
    )
    p.add_argument("--question")
    p.add_argument(
        "--batch",
        help="JSON lines of {rgb, tactile, question} (and optionally background), paths relative to the file",
    )
    model_args(p)
    p.set_defaults(func=cmd_ask)

    p = sub.add_parser("bench", help="benchmarks: figures as JSON")
    p.add_argument("which", choices=["latency", "adapt", "reconstruct", "storage", "load", "ceiling", "all"])
    p.add_argument("--json", required=True, help="where to write the figures")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    # transformers' own "Loading weights" bars would bury a one-line answer or error on stderr;
    # the commands print their own progress.
    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except _user_errors() as exc:
        print(f"vitatouch {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full disk, a read-only folder, a vanished file
        where = f" ({exc.filename})" if exc.filename else ""
        print(f"vitatouch {args.command}: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vitatouch {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
