"""``vitatouch bench``: the benchmarks, their figures as JSON."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cli.common import check_writable
from vitatouch.errors import VitaTouchError


def _ks(text: str) -> tuple[int, ...]:
    try:
        ks = tuple(int(k) for k in text.split(",") if k.strip())
    except ValueError:
        raise VitaTouchError(f"--k takes whole numbers separated by commas, got {text!r}") from None
    if not ks or min(ks) < 1:
        raise VitaTouchError(f"--k needs at least one K of 1 or more, got {text!r}")
    return ks


def _names(text: str, flag: str, what: str) -> tuple[str, ...]:
    """A comma-separated flag's names, in order, once each; none at all is one line."""
    names = tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    if not names:
        raise VitaTouchError(f"{flag} takes {what} separated by commas, got {text!r}")
    return names


def _adapt_lines(text: str | None) -> tuple[str, ...] | None:
    """``--lines``: product-line names, comma-separated (``none``: the mixed set alone)."""
    from vitatouch.sim.lines import parse_lines

    return None if text is None else parse_lines(text, "--lines")


def _adapt_variants(text: str | None) -> tuple[str, ...]:
    """``--variants``: which stage-3 variants to train (full, vision, tactile)."""
    known = ("full", "vision", "tactile")
    if text is None:
        return known
    names = _names(text, "--variants", ", ".join(known))
    if any(n not in known for n in names):
        raise VitaTouchError(f"--variants takes {', '.join(known)} separated by commas, got {text!r}")
    return names


def _calibration_sets(text: str | None) -> dict[str, tuple[str, tuple[str, ...] | None]]:
    """``--sets NAME=DIR[:SPLIT],...``: the VitaSim folders bench calibration reads (a split, or
    every pair)."""
    if not text:
        raise VitaTouchError("bench calibration needs --sets NAME=DIR[:SPLIT],... (VitaSim folders)")
    sets = {}
    for item in _names(text, "--sets", "NAME=DIR[:SPLIT] items"):
        name, eq, rest = item.partition("=")
        folder, _, split = rest.partition(":")
        if not eq or not name or not folder:
            raise VitaTouchError(f"--sets takes NAME=DIR[:SPLIT] items, got {item!r}")
        if name in sets:
            raise VitaTouchError(f"--sets names {name!r} twice")
        if not Path(folder).is_dir():
            raise VitaTouchError(f"--sets {name}: {folder} is not a folder")
        sets[name] = (folder, (split,) if split else None)
    return sets


def cmd_bench(args: argparse.Namespace) -> int:
    """Run a benchmark and write its figures as JSON (and, for ``real``, ``familiarity``,
    ``adapt`` and ``fusion``, a Markdown table beside it)."""
    out = Path(args.json)
    check_writable(out, "--json")
    if args.which == "real":
        if not args.data or not args.label_set:
            raise VitaTouchError("bench real needs --data DIR and --label-set NAME")
        if not Path(args.data).is_dir():
            raise VitaTouchError(f"--data {args.data} is not a folder")
        from benchmarks import machine
        from benchmarks.real import run

        figures = run(
            data=args.data,
            label_set=args.label_set,
            ks=_ks(args.k),
            split_by=args.split_by,
            checkpoint=args.checkpoint,
            quick=args.quick,
            seed=args.seed,
            touch=args.touch,
        )
        result = {"machine": machine(), "real": figures}
        out.with_suffix(".md").write_text(figures["markdown"] + "\n")
    elif args.which == "familiarity":
        from benchmarks import machine
        from benchmarks.familiarity import run

        figures = run(quick=args.quick, checkpoint=args.checkpoint, k=max(_ks(args.k)))
        result = {"machine": machine(), "familiarity": figures}
        out.with_suffix(".md").write_text(figures["markdown"] + "\n")
    elif args.which == "adapt":
        from benchmarks import machine
        from benchmarks.adapt import run

        lines, variants = _adapt_lines(args.lines), _adapt_variants(args.variants)
        if args.partial:
            check_writable(Path(args.partial), "--partial")
        if args.no_mixed and (lines == () or (lines is None and args.quick)):
            # --quick measures no product line unless --lines names some.
            raise VitaTouchError("bench adapt: no product line with --no-mixed leaves no set to measure")
        figures = run(
            quick=args.quick,
            checkpoint=args.checkpoint,
            lines=lines,
            variants=variants,
            mixed=not args.no_mixed,
            partial_json=args.partial,
        )
        result = {"machine": machine(), "adapt": figures}
        out.with_suffix(".md").write_text(figures["markdown"] + "\n")
    elif args.which == "calibration":
        from benchmarks import machine
        from benchmarks.calibration import run

        sets = _calibration_sets(args.sets)
        fits = _names(args.fit, "--fit", "set names") if args.fit else ()
        figures = run(sets, fits, checkpoint=args.checkpoint, progress=not args.quick)
        result = {"machine": machine(), "calibration": figures}
        out.with_suffix(".md").write_text(figures["markdown"] + "\n")
    elif args.which == "latency":
        from benchmarks import machine
        from benchmarks.latency import run

        result = {"machine": machine(), "latency": run(quick=args.quick, checkpoint=args.checkpoint)}
    elif args.which == "fusion":
        from benchmarks import machine
        from benchmarks.fusion import run

        figures = run(
            quick=args.quick, checkpoint=args.checkpoint, lines=_adapt_lines(args.lines), draws=args.draws
        )
        result = {"machine": machine(), "fusion": figures}
        out.with_suffix(".md").write_text(figures["markdown"] + "\n")
    else:
        from benchmarks import run_benchmark

        result = run_benchmark(args.which, quick=args.quick)
    out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result))
    return 0


def register(sub) -> None:
    """Add this group's subcommands to the ``vitatouch`` parser."""
    p = sub.add_parser("bench", help="benchmarks: figures as JSON")
    p.add_argument(
        "which",
        choices=[
            "latency",
            "adapt",
            "fusion",
            "reconstruct",
            "storage",
            "load",
            "ceiling",
            "real",
            "familiarity",
            "calibration",
            "all",
        ],
    )
    p.add_argument("--json", required=True, help="where to write the figures")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")
    adapt = p.add_argument_group("bench adapt: the defect table, in pieces (default: all of it)")
    adapt.add_argument(
        "--lines",
        help="product lines, comma-separated (default the four of benchmarks.adapt.DEFAULT_LINES; "
        "none: the mixed set alone)",
    )
    adapt.add_argument("--variants", help="full, vision, tactile, comma-separated (default all three)")
    adapt.add_argument("--no-mixed", action="store_true", help="leave out the mixed-material hard row")
    adapt.add_argument("--partial", help="rewrite the cells measured so far to this JSON after each cell")
    fusion = p.add_argument_group("bench fusion: the rules that weigh stage 3's heads (also takes --lines)")
    fusion.add_argument(
        "--draws", type=int, default=3, help="draws of the few-shot examples per cell (default 3)"
    )
    cal = p.add_argument_group("bench calibration: a recalibration read across sets of parts")
    cal.add_argument(
        "--sets", help="NAME=DIR[:SPLIT], comma-separated: VitaSim folders (a split, or every pair)"
    )
    cal.add_argument(
        "--fit",
        help="set names, comma-separated, to fit a calibration on each as recalibrate does "
        "(a+b: on both together)",
    )
    real = p.add_argument_group("bench real: adaptation on a labelled real folder")
    real.add_argument("--data", help="a folder in the folder import format (manifest.csv)")
    real.add_argument("--label-set", help="the manifest's label column to adapt to (e.g. roughness)")
    real.add_argument(
        "--k",
        default="5,10",
        help="training examples per class, comma-separated (default 5,10; familiarity: the largest)",
    )
    real.add_argument("--split-by", default="part_id", help="the column whose groups are held out in turn")
    real.add_argument(
        "--seed", type=int, default=0, help="which K examples are drawn and the LoRA's seed (default 0)"
    )
    real.add_argument(
        "--touch",
        choices=("frame", "clip"),
        default="frame",
        help="read each row's tactile frame (default) or its press clip (tactile_clip)",
    )
    real.add_argument(
        "--checkpoint",
        help="base checkpoint, for real, familiarity, calibration, adapt, fusion and latency "
        "(default: the shipped one)",
    )
    p.set_defaults(func=cmd_bench)

    st = sub.add_parser(
        "status",
        help="the README's status table, made from the result files in docs/results",
        description="Print the status table every figure of which is read from its result file "
        "(docs/results/, checkpoints/default/eval.json); --write puts it into the README and "
        "fills the docs' generated figure tables, --check exits 1 where one is stale.",
    )
    st.add_argument("--readme", default=None, help="the README (default: the repository's)")
    what = st.add_mutually_exclusive_group()
    what.add_argument("--write", action="store_true", help="rewrite the README's table and the docs' tables")
    what.add_argument("--check", action="store_true", help="exit 1 where one of those tables is stale")
    st.set_defaults(func=cmd_status)


def cmd_status(args: argparse.Namespace) -> int:
    from benchmarks import status

    readme = Path(args.readme) if args.readme else status.ROOT / "README.md"
    if args.write:
        changed = [readme] if status.write(readme) else []
        changed += status.write_tables() if not args.readme else []
        print(f"vitatouch status: {', '.join(map(str, changed)) or 'every page already up to date'}")
        return 0
    if args.check:
        stale = [] if status.in_readme(readme.read_text(encoding="utf-8")) == status.block() else [readme]
        stale += status.stale_pages() if not args.readme else []
        if stale:
            print(
                f"vitatouch status: {', '.join(map(str, stale))}: a table is not the one its result "
                "files make: run `vitatouch status --write`",
                file=sys.stderr,
            )
            return 1
        print(f"vitatouch status: {readme} and the docs' tables agree with their result files")
        return 0
    print(status.table())
    return 0
