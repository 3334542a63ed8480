"""Online backup: a consistent copy of the database and its blobs while the station runs.

SQLite: the SQLite online-backup API copies the database in one step, inside one read
transaction: in WAL mode writers keep working meanwhile, and the copy is a single consistent
snapshot. (Copying a few pages at a time would restart from scratch whenever another
connection commits between two steps, so a busy station would never finish a backup.) Blobs
are immutable and written before the rows that name them, so copying every blob the snapshot
names (after the snapshot) gives a store in which every row has its file; the same goes for the
adapter folders the snapshot's adapter rows name. PostgreSQL: ``pg_dump`` (custom format) where
it is installed, and the same blob and adapter copy.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
import sqlite3
import subprocess
from pathlib import Path

from storage.blobs import BlobStore
from storage.errors import IntegrityProblem, StorageError
from storage.repository import Store


def backup(store: Store, dest: str | Path) -> dict:
    """Write ``dest/vitatouch.db`` (or ``dest/vitatouch.pgdump``), ``dest/blobs/`` and
    ``dest/adapters/``.

    Raises:
        StorageError: ``dest`` is a file or a folder that is not empty, or the copy failed (a
            failed backup removes what it wrote).
    """
    dest = Path(dest)
    if dest.exists() and not dest.is_dir():
        raise StorageError(f"backup folder {dest} is a file, not a folder")
    if dest.exists() and any(dest.iterdir()):
        raise StorageError(f"backup folder {dest} is not empty")
    created = not dest.exists()
    try:
        dest.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StorageError(f"cannot create the backup folder {dest} ({exc.strerror})") from None
    try:
        return _backup(store, dest)
    except BaseException:
        # Leave no half backup that looks like a whole one (and blocks the retry).
        if created:
            shutil.rmtree(dest, ignore_errors=True)
        else:
            for p in dest.iterdir():
                if p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)
        raise


def _backup(store: Store, dest: Path) -> dict:
    started = dt.datetime.now(dt.UTC)
    if store.engine.dialect.name == "sqlite":
        db_file = dest / "vitatouch.db"
        try:
            names, adapters, ok = _sqlite_snapshot(store, db_file)
        except sqlite3.Error as exc:
            raise StorageError(f"the SQLite backup failed: {exc}") from None
        if ok != "ok":
            raise StorageError(f"the backup copy fails its integrity check: {ok}")
        database = str(db_file)
    else:
        database = str(_pg_dump(store, dest / "vitatouch.pgdump"))
        # Read after the dump: a superset of the blobs its rows name (extra files are harmless).
        names = store.referenced_blobs()
        adapters = [a.path for a in store.adapters()]
        ok = "ok"
    target_blobs = BlobStore(dest / "blobs")
    copied = 0
    for sha in sorted(names):
        _copy_file(store.blobs.path(sha), target_blobs.path(sha))
        copied += 1
    n_adapters, missing = _copy_adapters(store.data_dir, dest, adapters)
    return {"database": database, "blobs": copied, "adapters": n_adapters,
            "missing_adapters": missing,
            "integrity_check": ok, "started_at": started.isoformat(),
            "seconds": round((dt.datetime.now(dt.UTC) - started).total_seconds(), 2)}


def _sqlite_snapshot(store: Store, db_file: Path) -> tuple[set[str], list[str], str]:
    raw = store.engine.raw_connection()
    try:
        target = sqlite3.connect(db_file)
        try:
            # pages=-1: the whole database in one step, i.e. one snapshot that a concurrent
            # commit cannot restart.
            raw.driver_connection.backup(target, pages=-1)
        finally:
            target.close()
    finally:
        raw.close()
    conn = sqlite3.connect(db_file)  # (sqlite3's "with" commits; it does not close)
    try:
        names = {r[0] for r in conn.execute("SELECT sha256 FROM blobs")}
        adapters = [r[0] for r in conn.execute("SELECT path FROM adapters")]
        ok = conn.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        conn.close()
    return names, adapters, ok


def _pg_dump(store: Store, dump: Path) -> Path:
    if shutil.which("pg_dump") is None:
        raise StorageError("pg_dump is not installed; cannot back up a PostgreSQL store")
    url = store.engine.url.set(drivername="postgresql")
    env = dict(os.environ)
    if url.password is not None:
        # Through the environment, not the command line that every user can read in ps.
        env["PGPASSWORD"] = str(url.password)
        url = url.set(password=None)
    done = subprocess.run(["pg_dump", "--format=custom", f"--file={dump}",
                           f"--dbname={url.render_as_string(hide_password=False)}"],
                          capture_output=True, text=True, env=env)
    if done.returncode != 0:
        lines = [line.strip() for line in done.stderr.splitlines() if line.strip()]
        why = lines[-1] if lines else f"exit status {done.returncode}"
        raise StorageError(f"pg_dump failed: {why}")
    return dump


def _copy_file(src: Path, dst: Path) -> None:
    if not src.is_file():
        raise IntegrityProblem(f"blob {src.parent.name}{src.name[:10]} is missing from the store; "
                               "run a store check before backing up")
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)  # same file system: no copy, blobs never change
    except OSError:
        shutil.copyfile(src, dst)


def _copy_adapters(data_dir: Path, dest: Path, paths: list[str]) -> tuple[int, list[str]]:
    """Copy the adapter folders (relative to the data dir) that the snapshot's rows name."""
    root = data_dir.resolve()
    copied, missing = 0, []
    for rel in sorted(set(paths)):
        src = (data_dir / rel).resolve()
        if not src.is_relative_to(root) or src == root:
            raise StorageError(f"adapter path {rel!r} is outside the data dir")
        if not src.is_dir():
            missing.append(rel)  # registered but gone: said in the summary, not fatal
            continue
        # Copied, not linked: unlike blobs, nothing promises an adapter's files never change.
        shutil.copytree(src, dest / src.relative_to(root))
        copied += 1
    return copied, missing
