"""Online backup: a consistent copy while the station keeps writing, on SQLite and PostgreSQL."""

from __future__ import annotations

import hashlib
import shutil
import sqlite3
import subprocess
import threading
import time

import pytest
from sqlalchemy import create_engine, text

from storage.backup import backup
from storage.errors import StorageError
from storage.models import Part
from storage.repository import Store
from tests.storage.conftest import fresh_pg_database, png_bytes

WRITE_FOR_S = 1.0
#: A backup that only finishes once the writes stop is a backup a busy station never gets.
BACKUP_LIMIT_S = 20.0


class Writer(threading.Thread):
    """Keeps adding samples (each with its own image) until told to stop."""

    def __init__(self, store: Store) -> None:
        super().__init__(daemon=True)
        self.store, self.stop, self.count, self.error = store, threading.Event(), 0, None

    def run(self) -> None:
        try:
            while not self.stop.is_set():
                self.store.add_sample(
                    rgb=png_bytes(10_000 + self.count, (32, 32)), part=f"W{self.count % 5}", source="capture"
                )
                self.count += 1
        except BaseException as exc:  # reported by the test
            self.error = exc


def _check_backup_folder(dest) -> set[str]:
    """The copy is whole: integrity_check passes and every blob row has its file, by hash."""
    with sqlite3.connect(dest / "vitatouch.db") as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        names = {r[0] for r in conn.execute("SELECT sha256 FROM blobs")}
        referenced = {r[0] for r in conn.execute("SELECT rgb_sha FROM samples WHERE rgb_sha IS NOT NULL")}
    conn.close()
    assert referenced <= names
    for sha in names:
        f = dest / "blobs" / sha[:2] / sha[2:]
        assert f.is_file(), f"blob {sha[:12]} has a row in the backup but no file"
        assert hashlib.sha256(f.read_bytes()).hexdigest() == sha
    return names


def test_backup_while_another_thread_writes(sqlite_store, tmp_path) -> None:
    store = sqlite_store
    # A database of a few thousand pages: big enough that copying it takes several steps,
    # during which the writer commits (a backup that restarts on every write never ends).
    with store.session() as s:
        s.add(Part(name="padding", description="x" * 24_000_000))
    base = [store.add_sample(rgb=png_bytes(i), tactile=png_bytes(i + 500), part="B")[0] for i in range(5)]
    writer = Writer(store)
    writer.start()
    t0 = time.monotonic()
    while writer.count < 5 and time.monotonic() - t0 < 10:
        time.sleep(0.01)
    watchdog = threading.Timer(BACKUP_LIMIT_S, writer.stop.set)
    watchdog.start()
    try:
        before = writer.count
        summary = backup(store, tmp_path / "bk")
        finished_while_writing = not writer.stop.is_set()
        during = writer.count - before
        time.sleep(max(0.0, WRITE_FOR_S - (time.monotonic() - t0)))
    finally:
        watchdog.cancel()
        writer.stop.set()
        writer.join(30)
    assert writer.error is None, writer.error
    assert finished_while_writing, "the backup only finished once the writes had stopped"
    assert during > 0, "the writer was blocked during the backup"
    assert summary["integrity_check"] == "ok"
    assert writer.count > before

    dest = tmp_path / "bk"
    names = _check_backup_folder(dest)
    assert summary["blobs"] == len(names)
    # The snapshot is a prefix of what was written: every base sample and some of the writer's.
    with Store(dest) as restored:
        page = restored.page_samples(per_page=1000)
        assert len(base) < page.total <= len(base) + writer.count
        for sid in base:
            v = restored.get_sample(sid)
            assert restored.image(v.rgb_sha) == store.image(v.rgb_sha)
            assert restored.image(v.tactile_sha, verify=True)
        for v in page.items:
            assert restored.image(v.rgb_sha, verify=True)
        report = restored.check()
        assert report["missing_files"] == [] and report["integrity_check"] == "ok"
    # The live store is untouched and still complete.
    assert store.page_samples().total == len(base) + writer.count


def test_backup_refuses_a_used_folder(sqlite_store, tmp_path) -> None:
    sqlite_store.add_sample(rgb=png_bytes(1), part="A")
    used = tmp_path / "used"
    used.mkdir()
    (used / "keep.txt").write_text("someone's file")
    with pytest.raises(StorageError, match="is not empty"):
        backup(sqlite_store, used)
    assert [p.name for p in used.iterdir()] == ["keep.txt"]
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    with pytest.raises(StorageError, match="not a folder"):
        backup(sqlite_store, a_file)
    # An existing empty folder is fine.
    empty = tmp_path / "empty"
    empty.mkdir()
    assert backup(sqlite_store, empty)["blobs"] == 1
    with pytest.raises(StorageError, match="is not empty"):
        backup(sqlite_store, empty)


def test_backup_copies_registered_adapters(sqlite_store, tmp_path) -> None:
    folder = sqlite_store.data_dir / "adapters" / "7"
    folder.mkdir(parents=True)
    (folder / "adapter_config.json").write_text('{"r": 16}')
    (folder / "adapter_model.safetensors").write_bytes(b"\0" * 64)
    sqlite_store.register_adapter(name="defect-a", base_model="m@1", path="adapters/7", sha256="0" * 64)
    (sqlite_store.data_dir / "adapters" / "scratch").mkdir()  # not registered: not copied
    summary = backup(sqlite_store, tmp_path / "bk")
    assert summary["adapters"] == 1
    copied = tmp_path / "bk" / "adapters" / "7"
    assert (copied / "adapter_config.json").read_text() == '{"r": 16}'
    assert (copied / "adapter_model.safetensors").read_bytes() == b"\0" * 64
    assert not (tmp_path / "bk" / "adapters" / "scratch").exists()


def test_postgresql_backup(pg_url, pg_admin_url, tmp_path) -> None:
    if shutil.which("pg_dump") is None or shutil.which("pg_restore") is None:
        pytest.skip("pg_dump / pg_restore are not installed")
    with Store(tmp_path / "data", pg_url) as store:
        store.create_label_set("defect", ["Normal", "Scratch"])
        ids = [store.add_sample(rgb=png_bytes(i), tactile=png_bytes(i + 50), part="P")[0] for i in range(3)]
        store.set_label(ids[0], "defect", "Scratch", operator="ana")
        summary = backup(store, tmp_path / "bk")
        shas = store.referenced_blobs()
    dump = tmp_path / "bk" / "vitatouch.pgdump"
    assert summary["database"] == str(dump) and dump.stat().st_size > 0
    assert summary["blobs"] == len(shas) == 6
    for sha in shas:
        f = tmp_path / "bk" / "blobs" / sha[:2] / sha[2:]
        assert hashlib.sha256(f.read_bytes()).hexdigest() == sha

    # The dump restores into an empty database, and a store there reads it all back.
    with fresh_pg_database(pg_admin_url, "vt_restore") as restored_url:
        libpq = restored_url.replace("postgresql+psycopg://", "postgresql://")
        done = subprocess.run(
            ["pg_restore", "--no-owner", f"--dbname={libpq}", str(dump)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr
        with Store(tmp_path / "bk", restored_url) as restored:
            assert restored.page_samples().total == 3
            assert restored.current_labels(ids[0]) == {"defect": "Scratch"}
            v = restored.get_sample(ids[1])
            assert restored.image(v.rgb_sha, verify=True) == png_bytes(1)


def test_postgresql_backup_error_is_one_line(tmp_path, pg_url, pg_admin_url) -> None:
    if shutil.which("pg_dump") is None:
        pytest.skip("pg_dump is not installed")
    with Store(tmp_path / "data", pg_url) as store:
        store.engine.dispose()
        # The database goes away (dropped by someone else) before the backup runs.
        name = pg_url.rsplit("/", 1)[1]
        admin = create_engine(pg_admin_url, isolation_level="AUTOCOMMIT")
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE "{name}" WITH (FORCE)'))
        admin.dispose()
        with pytest.raises(StorageError, match="pg_dump failed") as info:
            backup(store, tmp_path / "bk")
        assert "\n" not in str(info.value) and name in str(info.value)
        assert not (tmp_path / "bk").exists()  # a failed backup leaves no half folder
