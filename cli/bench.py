"""``vitatouch bench``: the benchmarks, their figures as JSON, and ``vitatouch status``.

One way to start a benchmark: :data:`BENCHMARKS` names each one's module (whose ``run`` takes
keyword options and returns its figures) and the options it reads; every option is a flag of
``vitatouch bench``, and the output records the options the run had (given or default), beside
the machine, the commit and the date. A flag the benchmark does not read is refused in one line
rather than ignored.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import sys
from dataclasses import dataclass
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


def _lines(text: str) -> tuple[str, ...]:
    """``--lines``: product-line names, comma-separated (``none``: no line)."""
    from vitatouch.sim.lines import parse_lines

    return parse_lines(text, "--lines")


def _choices(flag: str, known: tuple[str, ...]):
    """A parser of a comma-separated flag whose names are all in ``known``."""

    def parse(text: str) -> tuple[str, ...]:
        names = _names(text, flag, ", ".join(known))
        if any(n not in known for n in names):
            raise VitaTouchError(f"{flag} takes {', '.join(known)} separated by commas, got {text!r}")
        return names

    return parse


def _noise(text: str) -> tuple[float, ...]:
    """``--noise``: load-cell noise levels in newtons, comma-separated."""
    import math

    try:
        levels = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        levels = ()
    if not levels or any(not math.isfinite(v) or v < 0 for v in levels):
        raise VitaTouchError(f"--noise takes non-negative numbers separated by commas, got {text!r}")
    return levels


def _at_least(flag: str, least: int):
    def check(n: int) -> int:
        if n < least:
            raise VitaTouchError(f"{flag} must be a whole number of at least {least}, not {n}")
        return n

    return check


def _calibration_sets(text: str) -> dict[str, tuple[str, tuple[str, ...] | None]]:
    """``--sets NAME=DIR[:SPLIT],...``: the VitaSim folders bench calibration reads (a split, or
    every pair)."""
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


@dataclass(frozen=True)
class Benchmark:
    """One ``vitatouch bench NAME``: ``module.run(**options)`` gives its figures.

    ``options``: the keywords of ``run`` the command line passes, each the flag of the same name
    (``--label-set`` is ``label_set``); ``needs``: those without which it cannot run;
    ``in_all``: whether ``bench all`` runs it (those that need no data of the user's)."""

    module: str
    options: tuple[str, ...] = ("quick",)
    needs: tuple[str, ...] = ()
    in_all: bool = False


BENCHMARKS = {
    "latency": Benchmark("benchmarks.latency", ("quick", "checkpoint", "data"), in_all=True),
    "adapt": Benchmark(
        "benchmarks.adapt",
        ("quick", "checkpoint", "lines", "variants", "mixed", "partial_json", "defect_data", "lines_dir"),
        in_all=True,
    ),
    "fusion": Benchmark(
        "benchmarks.fusion",
        ("quick", "checkpoint", "lines", "draws", "defect_data", "lines_dir"),
        in_all=True,
    ),
    "reconstruct": Benchmark("benchmarks.reconstruct", in_all=True),
    "storage": Benchmark("benchmarks.storage", in_all=True),
    "load": Benchmark("benchmarks.load", ("quick", "checkpoint"), in_all=True),
    "ceiling": Benchmark(
        "benchmarks.ceiling",
        (
            "quick",
            "lines",
            "sources",
            "epochs",
            "size",
            "lines_only",
            "property_data",
            "defect_data",
            "lines_dir",
        ),
        in_all=True,
    ),
    "familiarity": Benchmark(
        "benchmarks.familiarity", ("quick", "checkpoint", "ks", "seed", "data"), in_all=True
    ),
    "real": Benchmark(
        "benchmarks.real",
        ("quick", "checkpoint", "data", "label_set", "ks", "split_by", "seed", "touch"),
        needs=("data", "label_set"),
    ),
    "calibration": Benchmark(
        "benchmarks.calibration", ("quick", "checkpoint", "sets", "fits"), needs=("sets",)
    ),
    "press-reader": Benchmark(
        "benchmarks.press_reader", ("checkpoint", "data", "split", "noise"), needs=("data",)
    ),
    "press-physics": Benchmark("benchmarks.press_physics", ()),
}
"""Every benchmark, in the order ``vitatouch bench --help`` lists them."""

#: How a flag's text becomes the option ``run`` takes (the rest are argparse's own types).
PARSE = {
    "ks": _ks,
    "lines": _lines,
    "variants": _choices("--variants", ("full", "vision", "tactile")),
    "sources": _choices("--source", ("difference", "deformation")),
    "sets": _calibration_sets,
    "fits": lambda text: _names(text, "--fit", "set names"),
    "noise": _noise,
    "draws": _at_least("--draws", 1),
    "epochs": _at_least("--epochs", 0),
    "size": _at_least("--size", 32),
}


def _flag(option: str) -> str:
    return {"ks": "--k", "sources": "--source", "fits": "--fit", "partial_json": "--partial",
            "mixed": "--no-mixed"}.get(option, "--" + option.replace("_", "-"))  # fmt: skip


def _given(args: argparse.Namespace) -> dict:
    """The benchmark options given on the command line (a flag left out is None), parsed."""
    every = {o for b in BENCHMARKS.values() for o in b.options}
    given = {o: getattr(args, o) for o in sorted(every) if getattr(args, o, None) is not None}
    return {o: PARSE[o](v) if o in PARSE else v for o, v in given.items()}


def _options(name: str, bench: Benchmark, given: dict) -> dict:
    """The keywords ``run`` gets (the options given that it reads)."""
    missing = [_flag(o) for o in bench.needs if o not in given]
    if missing:
        raise VitaTouchError(f"bench {name} needs {' and '.join(missing)}")
    return {o: v for o, v in given.items() if o in bench.options}


#: Options that name a file or folder: the output records its name, not where it lay on the
#: machine that ran it (result files are committed).
PATHS = {"checkpoint", "data", "defect_data", "property_data", "lines_dir", "partial_json"}


def _recorded(run, options: dict) -> dict:
    """What the output records of the run's options: each keyword ``run`` takes, as given or
    as its default, a path by its name (:data:`PATHS`)."""
    out = {}
    for p in inspect.signature(run).parameters.values():
        if p.kind is p.KEYWORD_ONLY or p.kind is p.POSITIONAL_OR_KEYWORD:
            value = options.get(p.name, p.default)
            if value is inspect.Parameter.empty:
                continue
            if p.name in PATHS and value is not None:
                value = Path(value).name
            elif p.name == "sets":
                value = {k: [Path(folder).name, splits] for k, (folder, splits) in value.items()}
            out[p.name] = list(value) if isinstance(value, tuple) else value
    return json.loads(json.dumps(out, default=str))


def run_one(name: str, options: dict) -> dict:
    """Run benchmark ``name`` with ``options``: ``{"machine", "options", name: figures}``."""
    from benchmarks import machine

    run = importlib.import_module(BENCHMARKS[name].module).run
    figures = run(**options)
    return {"machine": machine(), "options": _recorded(run, options), name: figures}


def cmd_bench(args: argparse.Namespace) -> int:
    """Run a benchmark (or every one ``bench all`` runs) and write its figures as JSON, with a
    Markdown table beside it where the benchmark makes one."""
    out = Path(args.json)
    check_writable(out, "--json")
    given = _given(args)
    names = [n for n, b in BENCHMARKS.items() if b.in_all] if args.which == "all" else [args.which]
    read = {o for n in names for o in BENCHMARKS[n].options}
    unread = sorted(_flag(o) for o in given if o not in read)
    if unread:
        raise VitaTouchError(f"bench {args.which} does not read {', '.join(unread)}")
    if "partial_json" in given:
        check_writable(Path(given["partial_json"]), "--partial")
    for flag in ("data", "defect_data", "property_data"):
        if flag in given and not Path(given[flag]).is_dir():
            raise VitaTouchError(f"{_flag(flag)} {given[flag]} is not a folder")
    plans = [(n, _options(n, BENCHMARKS[n], given)) for n in names]
    if args.which == "all":
        results = [run_one(n, o) for n, o in plans]
        result = {"machine": results[0]["machine"], **{n: r[n] for n, r in zip(names, results, strict=True)}}
        result["options"] = {n: r["options"] for n, r in zip(names, results, strict=True)}
    else:
        result = run_one(*plans[0])
        figures = result[args.which]
        if isinstance(figures, dict) and isinstance(figures.get("markdown"), str):
            out.with_suffix(".md").write_text(figures["markdown"] + "\n")
    out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result))
    return 0


def register(sub) -> None:
    """Add this group's subcommands to the ``vitatouch`` parser."""
    p = sub.add_parser(
        "bench",
        help="benchmarks: figures as JSON",
        description="Run one benchmark and write its figures as JSON (with the options it ran "
        "with, the machine, the commit and the date). Each option group names the benchmarks "
        "that read it; a flag the benchmark does not read is refused.",
    )
    p.add_argument("which", choices=[*BENCHMARKS, "all"])
    p.add_argument("--json", required=True, help="where to write the figures")
    p.add_argument("--quick", action="store_true", default=None, help="fewer repetitions (smoke test)")
    p.add_argument(
        "--checkpoint",
        help="base checkpoint, for latency, adapt, fusion, load, familiarity, real, calibration "
        "and press-reader (default: the shipped one)",
    )
    p.add_argument(
        "--data",
        help="the folder it reads: real, a labelled folder in the folder import format "
        "(manifest.csv); latency, the VitaSim pairs timed (default: generated); familiarity, "
        "VitaSim pairs of unseen objects (default: generated); press-reader, a VitaSim set "
        "whose clips recorded forces",
    )
    p.add_argument(
        "--k",
        dest="ks",
        metavar="K[,K]",
        help="real: training examples per class, comma-separated (default 5,10); familiarity: "
        "the largest (default 10)",
    )
    p.add_argument("--seed", type=int, help="real, familiarity: which K examples are drawn (default 0)")
    adapt = p.add_argument_group("adapt, fusion, ceiling: the defect sets")
    adapt.add_argument(
        "--lines",
        help="product lines, comma-separated (default the four of benchmarks.defect_sets.DEFAULT_LINES; "
        "none: the mixed set alone)",
    )
    adapt.add_argument("--defect-data", help="a ready mixed-material defect set (default: generated)")
    adapt.add_argument(
        "--lines-dir",
        help="a folder of ready line sets, one sub-folder a line; missing ones are written there",
    )
    adapt.add_argument("--variants", help="adapt: full, vision, tactile, comma-separated (default all three)")
    adapt.add_argument(
        "--no-mixed",
        dest="mixed",
        action="store_false",
        default=None,
        help="adapt: leave out the mixed-material hard row",
    )
    adapt.add_argument(
        "--partial",
        dest="partial_json",
        metavar="CELLS.json",
        help="adapt: rewrite the cells measured so far to this JSON after each",
    )
    adapt.add_argument(
        "--draws", type=int, help="fusion: draws of the few-shot examples per cell (default 3)"
    )
    ceiling = p.add_argument_group("ceiling: the supervised references")
    ceiling.add_argument("--property-data", help="the property set (default: vitatouch sim's, generated)")
    ceiling.add_argument(
        "--source",
        dest="sources",
        metavar="SOURCE[,SOURCE]",
        help="what the per-line reference reads: difference, deformation (VitaSim's true gel "
        "deformation), comma-separated (default difference)",
    )
    ceiling.add_argument(
        "--epochs", type=int, help="epochs of the trained references (default 6; with --lines-only 8)"
    )
    ceiling.add_argument("--size", type=int, help="image side of the properties half, px (default 224)")
    ceiling.add_argument(
        "--lines-only",
        action="store_true",
        default=None,
        help="the per-line defect reference and its few-shot probes alone",
    )
    cal = p.add_argument_group("calibration: a recalibration read across sets of parts")
    cal.add_argument(
        "--sets", help="NAME=DIR[:SPLIT], comma-separated: VitaSim folders (a split, or every pair)"
    )
    cal.add_argument(
        "--fit",
        dest="fits",
        metavar="NAME[,A+B]",
        help="set names, comma-separated, to fit a calibration on each as recalibrate does "
        "(a+b: on both together)",
    )
    real = p.add_argument_group("real: adaptation on a labelled real folder")
    real.add_argument("--label-set", help="the manifest's label column to adapt to (e.g. roughness)")
    real.add_argument("--split-by", help="the column whose groups are held out in turn (default part_id)")
    real.add_argument(
        "--touch",
        choices=("frame", "clip"),
        help="read each row's tactile frame (default) or its press clip (tactile_clip)",
    )
    press = p.add_argument_group("press-reader: the checkpoint's press reader under load-cell noise")
    press.add_argument("--split", help="the split scored (default test)")
    press.add_argument(
        "--noise", help="noise levels in newtons, comma-separated (default 0,0.01,0.03,0.1,0.3)"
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
