"""``vitatouch import``, ``export`` and ``backup``: the inspection store."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys

from cli.common import open_store, store_args
from vitatouch.errors import one_line


@contextlib.contextmanager
def _decoders_quiet():
    """Native stderr (file descriptor 2) to /dev/null: FFmpeg and OpenCV's own AVI reader write
    their complaints about a damaged video there, beside the one line that says what is wrong.
    Process-wide, so for the single-threaded command line only."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _read_clip_quietly(path):
    with _decoders_quiet():
        from app.services import read_clip_for_store

        return read_clip_for_store(path)


def cmd_import(args: argparse.Namespace) -> int:
    """Import a dataset (folder manifest, VitaSim output, TVL) into the store."""
    from storage.importers import import_dataset

    with open_store(args) as store:
        report = import_dataset(
            store,
            args.format,
            args.src,
            operator=args.operator,
            add_classes=args.add_classes,
            clip_reader=_read_clip_quietly,
        )
    for err in report.errors:
        print(f"vitatouch import: skipped {one_line(err)}", file=sys.stderr)
    print(json.dumps(report.as_dict()), flush=True)
    if not report.errors:
        return 0
    # A run where rows failed is not a success, even with others stored: scripts must notice.
    stored = report.added + report.existing
    print(
        f"vitatouch import: {len(report.errors)} of {report.rows} rows failed ({stored} stored); "
        "fix them and import again (stored rows are not added twice)",
        file=sys.stderr,
    )
    return 1 if stored else 2


def cmd_export(args: argparse.Namespace) -> int:
    """Export the store as JSON lines + images, or parquet tables."""
    from storage.exporters import export

    with open_store(args, must_exist=True) as store:
        print(json.dumps(export(store, args.format, args.out)))
    return 0


def cmd_backup(args: argparse.Namespace) -> int:
    """Consistent online backup of the database and blobs."""
    from storage.backup import backup

    with open_store(args, must_exist=True) as store:
        print(json.dumps(backup(store, args.out)))
    return 0


def register(sub) -> None:
    """Add this group's subcommands to the ``vitatouch`` parser."""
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
