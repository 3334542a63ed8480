"""``vitatouch pretrain``, ``eval`` and ``ask``: the model's training, task suite and questions."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from cli.common import check_writable
from vitatouch.errors import VitaTouchError


def cmd_pretrain(args: argparse.Namespace) -> int:
    """Train stages 1-2 on a dataset folder and write a checkpoint."""
    from vitatouch.train import TrainConfig, press_recipe_frames, pretrain

    data = Path(args.data)
    if not data.is_dir():
        raise VitaTouchError(f"--data {data} is not a folder")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise VitaTouchError(f"--out {out} exists and is not a folder")
    if args.max_steps is not None and args.max_steps < 1:
        raise VitaTouchError(f"--max-steps must be at least 1, got {args.max_steps}")
    recipe = press_recipe_frames(
        args.preset, init=args.init, tactile_frames=args.tactile_frames, stages=args.stage
    )
    if not recipe and (args.press_steps is not None or args.press_lr is not None):
        raise VitaTouchError(
            "--press-steps and --press-lr set the default preset's two-step recipe (all stages, "
            "no --init, no --tactile-frames); this run has no press step"
        )
    cfg = TrainConfig(seed=args.seed)
    if args.lr is not None:
        cfg.peak_lr = args.lr
    for name in (
        "stage1_steps",
        "stage2_steps",
        "stage1_batch",
        "stage2_batch",
        "stage2_align_batch",
        "threads",
        "press_steps",
        "press_lr",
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
        tactile_frames=args.tactile_frames,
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
    from vitatouch.evaluate import evaluate_pairs
    from vitatouch.report import markdown_table, plot_confusions, plot_reliability

    out = Path(args.json)
    check_writable(out, "--json")
    modalities = tuple(m.strip() for m in args.modalities.split(",") if m.strip())
    bad = set(modalities) - {"vision", "tactile"}
    if bad or not modalities:
        raise VitaTouchError(f"--modalities takes vision, tactile or both, got {args.modalities!r}")
    if args.without_stage1 and not args.ablations:
        raise VitaTouchError("--without-stage1 is a row of the ablation table: give --ablations too")
    pairs = load_pairs(args.data, splits=None if args.split == "all" else (args.split,))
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
        plot_reliability(
            result["metrics"],
            out.with_name(f"{out.stem}-{vname.replace(' ', '_')}-reliability.png"),
            f"{vname}: reliability ({args.split} split)",
        )
    report["wall_s"] = round(time.time() - t0, 1)
    report["metrics"] = report["variants"][name]["metrics"]
    from vitatouch.evaluate import routing_accuracy

    report["routing"] = routing_accuracy(engine, pairs)  # questions reaching their task
    from vitatouch.evaluate import simple_baselines

    try:
        train_pairs = load_pairs(args.data, splits=("train",))
    except VitaTouchError:
        train_pairs = []
    # The baselines learn from the train split and were measured on the test split: they have
    # nothing to say of every split at once.
    report["baselines"] = {} if args.split == "all" else simple_baselines(Path(args.data), pairs, train_pairs)
    out.write_text(json.dumps(report, indent=2) + "\n")
    table = markdown_table({k: v["metrics"] for k, v in report["variants"].items()})
    floor = "".join(
        f"- {task}: "
        + ", ".join(f"{k.replace('_', ' ')} {v:.3f}" for k, v in base.items() if isinstance(v, float))
        + "\n"
        for task, base in report["baselines"].items()
    )
    routed = ", ".join(f"{t} {v['accuracy']:.3f} of {v['n']}" for t, v in report["routing"].items())
    m = report["metrics"]
    noise = "".join(
        f"- {task}: ECE {m[f'{task}_ece']:.3f}; by chance {n['median']:.3f} (95% {n['q95']:.3f}), "
        f"p = {n['p']:.2f}\n"
        for task in ("hardness", "roughness", "defect")
        if (n := m.get(f"{task}_ece_noise"))
    )
    if noise:
        noise = (
            f"Calibration error against chance ({name}; what a perfectly calibrated model with the "
            f"same confidences shows on this many answers):\n\n{noise}\n"
        )
    out.with_suffix(".md").write_text(
        f"# VitaTouch evaluation: {args.data} ({args.split} split, {len(pairs)} pairs)\n\n{table}\n"
        f"{noise}"
        + (f"Simple baselines on the same split:\n\n{floor}\n" if floor else "")
        + f"Questions routed to their task: {routed}\n"
    )
    summary = {k: v for k, v in report["metrics"].items() if isinstance(v, float)}
    print(json.dumps({"metrics": summary, "variants": list(variants), "json": str(out)}))
    return 0


def _ask_images(
    rgb: str | None, tactile: str | None, base: Path | None = None, background: str | None = None
):
    """The RGB image, tactile image, tactile background and press clip of a question (each may
    be None). ``tactile`` may name a press clip (a video, a folder of frames or the station's
    .zip): its deepest frame is then the tactile image."""
    from vitatouch.imageio import load_rgb
    from vitatouch.tactile.clip import is_clip_path, read_clip

    def where(path: str) -> Path:
        p = Path(path)
        return base / p if base is not None and not p.is_absolute() else p

    def load(path: str | None, what: str):
        return load_rgb(where(path), what=what) if path else None

    if not rgb and not tactile:
        raise VitaTouchError("give --rgb, --tactile or both (a question needs at least one image)")
    if background and not tactile:
        raise VitaTouchError("a tactile background needs its tactile image (--tactile)")
    clip = read_clip(where(tactile)) if tactile and is_clip_path(where(tactile)) else None
    tac = clip.contact if clip is not None else load(tactile, "tactile image")
    return load(rgb, "RGB image"), tac, load(background, "tactile background"), clip


def _with_clip(result: dict, clip) -> dict:
    """An answer's JSON with the press clip it read, where there was one."""
    if clip is not None:
        result["tactile_clip"] = {"frames": len(clip), "fps": clip.fps}
    return result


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
                rgb, tac, bg, clip = _ask_images(
                    row.get("rgb"), row.get("tactile"), batch.parent, row.get("background")
                )
                if not str(row.get("question") or "").strip():
                    raise VitaTouchError("no question")
                t0 = time.perf_counter()
                ctx = engine.encode(rgb, tac, background=bg, clip=clip)
                answer = engine.ask(ctx, row["question"])
                result = _with_clip(answer.to_dict(), clip)
                result["latency_ms"] = round((time.perf_counter() - t0) * 1000, 1)
            except VitaTouchError as exc:
                failed += 1
                print(f"vitatouch ask: {batch}:{n}: {exc}", file=sys.stderr)
                result = {"error": str(exc), "line": n}
            print(json.dumps(result), flush=True)
        return 0 if failed == 0 else 2
    if not args.question or not args.question.strip():
        raise VitaTouchError("--question is required (or --batch FILE)")
    rgb, tac, bg, clip = _ask_images(args.rgb, args.tactile, background=args.background)
    engine = _load_engine(args)
    t0 = time.perf_counter()
    ctx = engine.encode(rgb, tac, background=bg, clip=clip)
    answer = engine.ask(ctx, args.question)
    result = _with_clip(answer.to_dict(), clip)
    result["latency_ms"] = round((time.perf_counter() - t0) * 1000, 1)
    print(json.dumps(result))
    return 0


def cmd_familiarity(args: argparse.Namespace) -> int:
    """Fit a checkpoint's familiarity references on the dataset it was trained on (its train
    split; the thresholds on its val split) and write them into the checkpoint folder."""
    from vitatouch.checkpoint import default_checkpoint, load_checkpoint, update_meta
    from vitatouch.data import load_pairs
    from vitatouch.fitting import fit_checkpoint_familiarity

    folder = Path(args.checkpoint or default_checkpoint())
    pairs = load_pairs(args.data, splits=("train", "val"))
    train = [p for p in pairs if p.split == "train"]
    val = [p for p in pairs if p.split == "val"]
    if len(train) < 3 or not val:
        raise VitaTouchError(f"{args.data} needs a train and a val split (has {len(train)} and {len(val)})")
    model, _ = load_checkpoint(folder)
    info = fit_checkpoint_familiarity(model, train, val, folder)
    if info is None:
        raise VitaTouchError(f"{args.data}: too few images to fit familiarity references")
    info["fitted_on"]["data"] = args.describe or str(args.data)
    update_meta(folder, familiarity=info)
    print(json.dumps({"checkpoint": str(folder), "familiarity": info}, indent=2))
    return 0


def cmd_fusion(args: argparse.Namespace) -> int:
    """Refit a checkpoint's fusion weights (and the temperatures they start from) on the
    validation split of the dataset it was trained on, and a clip model's press reader on its
    training split (:func:`vitatouch.fitting.fit_press_readers`), as pretrain does at its end:
    for a checkpoint trained before a change to the fitting rules, without training it again."""
    from vitatouch.checkpoint import default_checkpoint, load_checkpoint, update_meta
    from vitatouch.data import load_pairs
    from vitatouch.fitting import calibrate, fit_press_readers

    folder = Path(args.checkpoint or default_checkpoint())
    pairs = load_pairs(args.data, splits=("train", "val"))
    model, meta = load_checkpoint(folder)
    tasks = meta.get("tasks", {})
    # The press reader on the training split (where the clips recorded forces), its weight and
    # the others' on validation.
    readers = fit_press_readers(
        model, [p for p in pairs if p.split == "train"], tasks, progress=not args.quiet
    )
    temperatures, fusion = calibrate(
        model,
        [p for p in pairs if p.split == "val"],
        tasks,
        meta.get("descriptions", []),
        progress=not args.quiet,
        press_readers=readers,
    )
    if not fusion:
        raise VitaTouchError(f"{args.data}: too few validation pairs with an answer to fit a fusion on")
    before = meta.get("fusion", {})
    changed = sorted(t for t in fusion if fusion[t] != before.get(t))
    # The confidence calibration was fitted on the fused logits: a closed-set task whose
    # weights moved needs it refitted on its new parts.
    stale = [t for t in changed if t in meta.get("calibration", {})]
    update_meta(folder, temperatures=temperatures, fusion=fusion)
    report = {"checkpoint": str(folder), "data": args.describe or str(args.data), "fusion": fusion}
    print(json.dumps({**report, "changed": changed}, indent=2))
    if stale:
        print(
            f"vitatouch fusion: the weights of {', '.join(stale)} changed: refit their confidence with "
            f"`vitatouch recalibrate --checkpoint {folder} --data NEW_PARTS`",
            file=sys.stderr,
        )
    return 0


def cmd_recalibrate(args: argparse.Namespace) -> int:
    """Fit the confidence temperature of each closed-set task on parts the checkpoint never saw
    (every pair of ``--data``: generate it with another seed than the training data's)."""
    from vitatouch.checkpoint import default_checkpoint, update_meta
    from vitatouch.data import load_pairs
    from vitatouch.fitting import fit_confidence_temperatures
    from vitatouch.inference import Engine

    folder = Path(args.checkpoint or default_checkpoint())
    pairs = load_pairs(args.data)
    engine = Engine.load(folder, default_adapter=False)
    fitted = fit_confidence_temperatures(engine, pairs, progress=not args.quiet)
    if not fitted:
        raise VitaTouchError(f"{args.data}: too few pairs with a closed-set answer to calibrate on")
    for info in fitted.values():
        info["data"] = args.describe or str(args.data)
    update_meta(folder, calibration={**engine.meta.get("calibration", {}), **fitted})
    print(json.dumps({"checkpoint": str(folder), "calibration": fitted}, indent=2))
    return 0


def cmd_starter(args: argparse.Namespace) -> int:
    """Install an adapter that ``vitatouch adapt`` trained on a checkpoint as that checkpoint's
    starter (``meta.json``'s ``default_adapter``): copied into ``adapters/NAME`` beside the weights,
    hashed, with the run's held-out figures, after it has been put on the checkpoint once."""
    import shutil

    from vitatouch.checkpoint import default_checkpoint, folder_sha256, install_folder, read_meta, update_meta
    from vitatouch.inference import Engine

    folder = Path(args.checkpoint or default_checkpoint())
    src = Path(args.adapter)
    for needed in ("adapter_model.safetensors", "vitatouch_task.json"):
        if not (src / needed).is_file():
            raise VitaTouchError(f"{src} is not an adapter folder of `vitatouch adapt` (no {needed})")
    try:
        run = json.loads(Path(args.run).read_text())
        after, before = run["after"], run["before"]
        float(after["accuracy"]), int(after["n"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise VitaTouchError(f"{args.run}: not the --json report of an adapt run ({e})") from None
    if run.get("adapter") and run["adapter"] != src.name:
        raise VitaTouchError(f"{args.run} reports adapter {run['adapter']}, not {src.name}")
    name = args.name or src.name
    if "/" in name or name.startswith("."):
        raise VitaTouchError(f"--name {name!r}: a plain folder name is needed")
    Engine.load(folder, adapter=src)  # refuses an adapter this checkpoint cannot carry
    task = json.loads((src / "vitatouch_task.json").read_text())
    previous = read_meta(folder).get("default_adapter") or {}
    expect = folder_sha256(src)

    # A folder meta.json names is never replaced in place (a crash between the copy and
    # meta.json would leave the two disagreeing): the new copy goes beside it, meta.json is
    # rewritten to point at it, and only then is the old one removed.
    def holds_it(rel: str) -> bool:
        return (folder / rel).is_dir() and folder_sha256(folder / rel) == expect

    if previous.get("path") and holds_it(previous["path"]):
        rel, there = previous["path"], True  # this very adapter is the starter already
    else:
        rel = f"adapters/{name}"
        there = holds_it(rel)
        if not there and (folder / rel).exists():
            rel = f"adapters/{name}-{expect[:12]}"
            there = holds_it(rel)
    sha = expect if there else install_folder(  # already there: nothing to copy
        src, folder / rel, expect_sha256=expect,
        mismatch=f"copying {src} changed it (was it being written?); nothing installed",
    )  # fmt: skip
    refs = (task.get("familiarity") or {}).get("references") or {}
    fitted = max((int(r.get("n", 0)) for r in refs.values()), default=0)
    info = {
        "path": rel,
        "id": name,
        "sha256": sha,
        "trained": args.trained,
        "metrics": {
            "accuracy": after["accuracy"],
            "accuracy_before": before.get("accuracy"),
            "n": after["n"],
            "held_out": after.get("held_out"),
            "per_class_recall": after.get("per_class_recall"),
            "product": after.get("product") or task.get("product"),
            "fusion": after.get("fusion"),
        },
    }
    if fitted:
        info["familiarity"] = f"fitted on its run's {fitted} training and validation examples (out of fold)"
    update_meta(folder, default_adapter=info)
    if previous.get("path") and previous["path"] != rel:
        shutil.rmtree(folder / previous["path"], ignore_errors=True)
    print(json.dumps({"checkpoint": str(folder), "default_adapter": info}, indent=2))
    return 0


def register(sub) -> None:
    """Add this group's subcommands to the ``vitatouch`` parser."""
    from vitatouch.config import LLM_DTYPES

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
    p.add_argument(
        "--tactile-frames",
        type=int,
        metavar="F",
        help="frames of each press clip the model reads (default: the preset's; 1: one frame)",
    )
    p.add_argument("--stage", choices=["1", "2", "all"], default="all")
    p.add_argument("--max-steps", type=int, help="cap the steps of each stage")
    p.add_argument("--stage1-steps", type=int)
    p.add_argument("--stage2-steps", type=int, help="(in the default preset's recipe, the one-frame step's)")
    p.add_argument("--stage1-batch", type=int)
    p.add_argument("--stage2-batch", type=int, help="pairs per stage-2 step through the LLM")
    p.add_argument(
        "--stage2-align-batch",
        type=int,
        help="pairs per stage-2 step for the shared-space terms and the tactile encoder",
    )
    p.add_argument(
        "--lr",
        type=float,
        help="peak learning rate (default: the paper's 1e-4; lower for a warm start from --init; "
        "in the default preset's two-step recipe, the one-frame step's)",
    )
    p.add_argument(
        "--press-steps",
        type=int,
        help="a preset that reads press clips (the default) is trained in two steps, the one-frame "
        "model first, then stage 2 on top of it grown to read clips, for this many steps "
        "(default 400; 0: the clip model from scratch in one go)",
    )
    p.add_argument("--press-lr", type=float, help="peak learning rate of the press step (default 2e-5)")
    p.add_argument("--threads", type=int, help="torch threads (default: torch's choice)")
    p.add_argument(
        "--init",
        help="start from this checkpoint (--stage 2 after a stage-1 run, or a one-frame checkpoint "
        "grown by --tactile-frames); it is validated first and kept unless a step beats it",
    )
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
    p.add_argument(
        "--split",
        default="test",
        help="the split to read (default test; all: every pair, for a folder of objects the "
        "checkpoint never saw)",
    )
    p.add_argument("--limit", type=int, help="only the first N pairs")
    p.add_argument("--ablations", action="store_true", help="also vision only and touch only")
    p.add_argument("--without-stage1", help="with --ablations: the checkpoint trained without stage 1")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_eval)

    def meta_fit_args(p: argparse.ArgumentParser, data_help: str) -> None:
        """A command that fits something of a checkpoint's meta.json on a dataset."""
        p.add_argument("--data", required=True, help=data_help)
        p.add_argument("--checkpoint", help="checkpoint folder (default: the shipped checkpoints/default)")
        p.add_argument("--describe", help="how meta.json names the data (default: the folder given)")

    p = sub.add_parser(
        "familiarity",
        help="fit a checkpoint's familiarity references on its training data (pretrain does it too)",
    )
    meta_fit_args(p, "the dataset the checkpoint was trained on")
    p.set_defaults(func=cmd_familiarity)

    p = sub.add_parser(
        "fusion",
        help="refit a checkpoint's fusion weights on its training set's val split, and a clip model's "
        "press reader on its train split (pretrain does it too)",
    )
    meta_fit_args(p, "the dataset the checkpoint was trained on (its train and val splits are read)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_fusion)

    p = sub.add_parser(
        "recalibrate",
        help="fit each closed-set task's confidence temperature on parts the checkpoint never saw",
    )
    meta_fit_args(p, "a VitaSim folder of new parts (another seed)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_recalibrate)

    p = sub.add_parser(
        "starter",
        help="install an adapter trained on a checkpoint as its starter (meta.json's default_adapter)",
    )
    p.add_argument("adapter", help="the adapter folder `vitatouch adapt` wrote (DATA_DIR/adapters/NAME)")
    p.add_argument("--run", required=True, help="that run's `vitatouch adapt --json` report")
    p.add_argument("--trained", required=True, help="how the adapter was trained, as meta.json records it")
    p.add_argument("--name", help="the folder and id it ships under (default: the adapter's folder name)")
    p.add_argument("--checkpoint", help="checkpoint folder (default: the shipped checkpoints/default)")
    p.set_defaults(func=cmd_starter)

    p = sub.add_parser("ask", help="ask the model about a pair; prints JSON")
    p.add_argument("--rgb", help="RGB image")
    p.add_argument(
        "--tactile", help="tactile image, or a press clip (a video, a folder of frames, the station's .zip)"
    )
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
