"""What the subcommands share: output paths checked before work, the store named by flags."""

from __future__ import annotations

import argparse
from pathlib import Path

from vitatouch.errors import VitaTouchError, one_line


def check_writable(path: Path, flag: str) -> None:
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


def open_store(args: argparse.Namespace, *, must_exist: bool = False):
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


def store_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--db", help="SQLAlchemy URL (default: sqlite:///<data-dir>/vitatouch.db)")
    p.add_argument(
        "--data-dir",
        help="folder of the database, blobs and adapters (default: the SQLite file's folder, else ./data)",
    )
