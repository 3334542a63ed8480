"""``vitatouch bench``: the benchmarks, their figures as JSON."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def cmd_bench(args: argparse.Namespace) -> int:
    """Run a benchmark and write its figures as JSON."""
    from benchmarks import run_benchmark

    result = run_benchmark(args.which, quick=args.quick)
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(json.dumps(result))
    return 0


def register(sub) -> None:
    """Add this group's subcommands to the ``vitatouch`` parser."""
    p = sub.add_parser("bench", help="benchmarks: figures as JSON")
    p.add_argument("which", choices=["latency", "adapt", "reconstruct", "storage", "load", "ceiling", "all"])
    p.add_argument("--json", required=True, help="where to write the figures")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")
    p.set_defaults(func=cmd_bench)
