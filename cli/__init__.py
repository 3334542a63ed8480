"""The ``vitatouch`` command: one entry point, each subcommand a plain function.

The names and flags follow the command-line contract in docs/architecture.md. Bad input ends with one
line on stderr and exit status 2; a traceback means a bug. The command line sits at the top of the
import graph, above the app and the benchmarks, and nothing imports it: its subcommands reach the
model (``vitatouch``), the store, stage 3 (``finetune``), the app and the benchmarks, each imported
inside the command that needs it so ``vitatouch --help`` loads none of them. One module per command group:

- :mod:`cli.tactile`: ``sim``, ``calibrate``, ``calibrate-sim``, ``reconstruct``
- :mod:`cli.store`: ``import``, ``export``, ``backup``
- :mod:`cli.station`: ``adapt``, ``serve``
- :mod:`cli.model`: ``pretrain``, ``eval``, ``ask``
- :mod:`cli.bench`: ``bench``
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from cli import bench, model, station, store, tactile
from vitatouch.errors import VitaTouchError

GROUPS = (tactile, store, station, model, bench)
"""The command groups, in the order ``vitatouch --help`` lists them."""


def _user_errors() -> tuple[type[Exception], ...]:
    """Exceptions that are the user's to fix: ours, and the store's once it is loaded."""
    errors: list[type[Exception]] = [VitaTouchError]
    if "storage.errors" in sys.modules:
        errors.append(sys.modules["storage.errors"].StorageError)
    return tuple(errors)


def build_parser() -> argparse.ArgumentParser:
    """The ``vitatouch`` parser: every group's subcommands, each with its function as ``func``."""
    parser = argparse.ArgumentParser(
        prog="vitatouch", description="VitaTouch inspection station: tactile optics, data, model."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in GROUPS:
        group.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one subcommand; returns its exit status (2 for the user's error, 130 on Ctrl-C)."""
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
