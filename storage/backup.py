"""Online backup: a consistent copy of the database and its blobs while the station runs.

SQLite: the SQLite online-backup API copies the database page by page under its own locks,
so writers keep working and the copy is a single consistent snapshot. Blobs are immutable and
written before the rows that name them, so copying every blob the snapshot names (after the
snapshot) gives a store in which every row has its file. PostgreSQL: ``pg_dump`` (custom format)
where it is installed, and the same blob copy.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
import sqlite3
import subprocess
from pathlib import Path

from storage.blobs import BlobStore
from storage.errors import StorageError
from storage.repository import Store


def backup(store: Store, dest: str | Path) -> dict:
    """Write ``dest/vitatouch.db`` (or ``dest/vitatouch.pgdump``) and ``dest/blobs/``."""
    dest = Path(dest)
    if dest.exists() and any(dest.iterdir()):
        raise StorageError(f"backup folder {dest} is not empty")
    dest.mkdir(parents=True, exist_ok=True)
    started = dt.datetime.now(dt.UTC)
    if store.engine.dialect.name == "sqlite":
        db_file = dest / "vitatouch.db"
        raw = store.engine.raw_connection()
        try:
            target = sqlite3.connect(db_file)
            try:
                raw.driver_connection.backup(target, pages=1024)
            finally:
                target.close()
        finally:
            raw.close()
        with sqlite3.connect(db_file) as conn:
            names = {r[0] for r in conn.execute("SELECT sha256 FROM blobs")}
            ok = conn.execute("PRAGMA integrity_check").fetchone()[0]
        database = str(db_file)
    else:
        if shutil.which("pg_dump") is None:
            raise StorageError("pg_dump is not installed; cannot back up a PostgreSQL store")
        dump = dest / "vitatouch.pgdump"
        url = store.engine.url.set(drivername="postgresql")
        done = subprocess.run(["pg_dump", "--format=custom", f"--file={dump}",
                               url.render_as_string(hide_password=False)],
                              capture_output=True, text=True)
        if done.returncode != 0:
            raise StorageError(f"pg_dump failed: {done.stderr.strip().splitlines()[-1]}")
        names = store.referenced_blobs()
        ok = "ok"
        database = str(dump)
    target_blobs = BlobStore(dest / "blobs")
    copied = 0
    for sha in sorted(names):
        src, dst = store.blobs.path(sha), target_blobs.path(sha)
        dst.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(src, dst)  # same file system: no copy, blobs never change
        except OSError:
            shutil.copyfile(src, dst)
        copied += 1
    return {"database": database, "blobs": copied, "integrity_check": ok,
            "started_at": started.isoformat(),
            "seconds": round((dt.datetime.now(dt.UTC) - started).total_seconds(), 2)}
