"""``vitatouch adapt`` and ``serve``: stage-3 adaptation runs and the operator app."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cli.common import check_writable, open_store, store_args
from vitatouch.errors import VitaTouchError, one_line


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
        check_writable(Path(args.json), "--json")
    store = open_store(args, must_exist=True)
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
                f"K={args.k}: all {len(plan.train)} train the adapter, measured by cross-validation "
                "over their parts",
                file=sys.stderr,
            )
            if plan.same_parts:
                print(
                    f"note: {', '.join(plan.same_parts)}: on fewer than 3 parts, so its examples are "
                    "held out one by one, not by part (the figure is not one of new parts; a station "
                    "holds this adapter's verdicts for a person)",
                    file=sys.stderr,
                )
        last = [""]

        def show(run_id: int, info: dict) -> None:
            line = format_progress(info)
            if not args.quiet and line != last[0]:
                last[0] = line
                print(f"run {run_id}: {line}", file=sys.stderr, flush=True)

        queue = dict(
            operator=args.operator, settings=settings, seed=args.seed, classes=classes, product=args.product
        )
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
        b, a = out["before"], out["after"]
        nothing = a.get("no_gain")
        activated = bool(args.activate) and (nothing is None or args.override)
        if activated:
            store.activate_adapter(
                base_model,
                out["adapter_id"],
                operator=args.operator,
                reason=f"vitatouch adapt --activate (run {run_id})"
                + (" (override: its run found it changes nothing)" if nothing else ""),
            )
        summary = {
            "run_id": run_id,
            "adapter": out["adapter"],
            "adapter_id": out["adapter_id"],
            "activated": activated,
            "no_gain": nothing,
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
                    "same_parts",
                    "product",
                    "cv_folds",
                    "cv_by",
                    "temperature",
                    "fusion",
                    "components",
                    "epochs",
                    "wall_s",
                )
            },
        }
        if args.json:
            Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
        folded = a.get("held_out") == "cross-validated"
        print(
            f"run {run_id}: adapter {out['adapter']}: "
            + (
                f"accuracy {b['accuracy']:.1%} before, {a['accuracy']:.1%} after, out of fold "
                f"({a['n']} examples, {a.get('cv_folds')} folds by {a.get('cv_by')}), "
                if folded
                else f"{a.get('held_out', 'validation')} accuracy {b['accuracy']:.1%} before, "
                f"{a['accuracy']:.1%} after ({a['n']} examples), "
            )
            + f"{a['wall_s']:.0f} s"
            + (
                "; activated"
                if activated
                else "; not activated"
                if nothing
                else "; activate it with the app or --activate"
            )
        )
        if nothing:
            print(
                f"run {run_id} changes nothing: {nothing['why']}. What would help: "
                + "; ".join(nothing["advice"])
                + (
                    ". Activated anyway (--override)."
                    if activated
                    else ". It is not activated without --override."
                ),
                file=sys.stderr,
            )
        if activated and task_for(args.label_set) == "defect":  # what a station sorts on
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

        from app.security import hash_password

        pw = getpass.getpass("password: ")
        if not pw or pw != getpass.getpass("again: "):
            raise VitaTouchError("the passwords are empty or differ")
        print(hash_password(pw))
        return 0
    from app.services import Station, check_host, check_min_sort_accuracy
    from app.ui import launch

    check_host(args.host, open_access=args.auth_file is None)  # before anything is opened or created
    if args.min_sort_accuracy is not None:
        check_min_sort_accuracy(args.min_sort_accuracy)
    store = open_store(args)  # one-line errors for a bad --db / --data-dir
    data_dir, url = store.data_dir, args.db
    store.close()
    extra = {} if args.min_sort_accuracy is None else {"min_sort_accuracy": args.min_sort_accuracy}
    station = Station(data_dir, url, checkpoint=args.checkpoint, auth_file=args.auth_file, **extra)
    print(f"vitatouch serve: http://{args.host}:{args.port} (data in {data_dir})", file=sys.stderr)
    launch(station, host=args.host, port=args.port, allowed_hosts=args.allowed_host or ())
    return 0


def cmd_onboard(args: argparse.Namespace) -> int:
    """Onboard the station's tactile sensor from the captures it holds, unlabelled
    (:mod:`vitatouch.onboarding`): the base model's closed-set scores re-centred on them."""
    from finetune.jobs import sample_clip, sample_images
    from storage.repository import SampleFilter
    from vitatouch.inference import Engine
    from vitatouch.onboarding import fit_onboarding, onboarding_path

    if not 1 <= args.captures <= 1000:
        raise VitaTouchError(f"--captures {args.captures}: give 1 to 1000 (the newest samples read)")
    store = open_store(args, must_exist=True)
    try:
        engine = Engine.load(args.checkpoint, default_adapter=False)
        contexts, skipped = [], 0
        page = store.page_samples(SampleFilter(), per_page=args.captures, count=False)
        for view in page.items:
            if not getattr(view, "tactile_sha", None):
                continue
            try:
                rgb, tac, bg = sample_images(store, view.id)  # the pair as chat reads it
                clip, _ = sample_clip(store, view.id)
                contexts.append(
                    engine.encode(rgb, tac, background=bg, **({} if clip is None else {"clip": clip}))
                )
            except VitaTouchError:
                skipped += 1  # a sample whose images cannot be read is left out, and counted
        ob = fit_onboarding(engine, contexts)
        # Kept by the weights' id; the file names the revision it was fitted on.
        path = ob.save(onboarding_path(store.data_dir, str(engine.meta.get("id"))))
        summary = {**ob.to_dict(), "path": str(path), "skipped": skipped}
        if args.json:
            check_writable(Path(args.json), "--json")
            Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
        shifts = "; ".join(
            f"{task}: answered {', '.join(f'{c} {v:.0%}' for c, v in ob.shares[task].items())} before"
            for task in ob.offsets
        )
        print(
            f"vitatouch onboard: the sensor onboarded on {ob.captures} captures ({shifts}); "
            f"written to {path}; a running station uses it within a second"
            + (f"; {skipped} samples could not be read" if skipped else "")
        )
        return 0
    finally:
        store.close()


def register(sub) -> None:
    """Add this group's subcommands to the ``vitatouch`` parser."""
    p = sub.add_parser("adapt", help="few-shot LoRA adaptation on a label set of the store")
    store_args(p)
    p.add_argument("--label-set", required=True, help="the label set to adapt to (e.g. defect)")
    p.add_argument(
        "--k",
        type=int,
        default=5,
        help="examples per class, all of which train the adapter (default 5; at least 2)",
    )
    p.add_argument("--classes", help="adapt to these classes of the set only (comma-separated)")
    p.add_argument("--json", help="write the run's metrics here")
    p.add_argument("--checkpoint", help="base checkpoint (default: the shipped one)")
    p.add_argument("--operator", help="recorded as who asked for the run")
    p.add_argument("--activate", action="store_true", help="activate the adapter when it succeeds")
    p.add_argument(
        "--override",
        action="store_true",
        help="with --activate: activate it even where its run found it changes nothing",
    )
    p.add_argument(
        "--product", help="the product line the examples come from, in words (named by the verdict)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--top-layers", type=int, help="LoRA on the top N LLM layers (0: all; default 4)")
    p.add_argument("--max-epochs", type=int, help="epochs at most (default 15; early stopping)")
    p.add_argument("--lr", type=float, help="peak learning rate (default 1e-3)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=cmd_adapt)

    p = sub.add_parser(
        "onboard",
        help="onboard a new tactile sensor from the captures the station holds (no labels needed)",
    )
    store_args(p)
    p.add_argument("--checkpoint", help="base checkpoint (default: the shipped one)")
    p.add_argument(
        "--captures", type=int, default=500, help="the newest N samples with a touch (default 500)"
    )
    p.add_argument("--json", help="write the offsets and what they were fitted on here")
    p.set_defaults(func=cmd_onboard)

    p = sub.add_parser("serve", help="the operator app (Gradio) at http://127.0.0.1:7860")
    store_args(p)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=7860)
    p.add_argument("--auth-file", help="JSON users with roles; without it the app is open on 127.0.0.1 only")
    p.add_argument(
        "--allowed-host",
        action="append",
        metavar="NAME",
        help="a host name the station is reached by (repeatable; localhost, the machine's name and "
        "IP addresses always are): requests under any other name are refused (DNS rebinding)",
    )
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
