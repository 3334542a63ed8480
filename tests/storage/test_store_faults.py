"""Migrations, concurrent writers, crashes and a full disk: the store keeps its word."""

from __future__ import annotations

import errno
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest
from sqlalchemy import inspect, text

from storage import db
from storage.blobs import BlobStore
from storage.errors import IntegrityProblem, StorageError
from storage.repository import Store
from tests.storage.conftest import png_bytes

ROOT = Path(__file__).resolve().parents[2]


def _populate(store: Store, n: int = 5) -> None:
    store.create_label_set("defect", ["Normal", "Scratch"])
    for i in range(n):
        sid, _ = store.add_sample(rgb=png_bytes(i), tactile=png_bytes(100 + i), part=f"P{i}")
        store.set_label(sid, "defect", "Scratch" if i % 2 else "Normal", operator="ana")
        conv = store.start_conversation(sid, "ana")
        t = store.record_turn(conv, question="q", answer="Normal", task="defect", confidence=0.3)
        store.correct_turn(t, "Scratch", operator="bob")


def _run_threads(target, n: int) -> None:
    """Start n threads of target(k) together and wait for all of them."""
    threads = [threading.Thread(target=target, args=(k,)) for k in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


@pytest.mark.parametrize("populated", [False, True], ids=["empty", "populated"])
def test_migrations_up_and_down(store, populated: bool) -> None:
    if populated:
        _populate(store)
    tables = set(inspect(store.engine).get_table_names())
    assert {"samples", "labels", "corrections", "adaptation_runs", "alembic_version"} <= tables
    assert db.current_revision(store.engine) == "0005"
    # One step back: the turns lose the familiarity column and keep their rows.
    turns = store.review_queue(limit=1000) if populated else []
    db.downgrade(store.engine, "0001")
    assert "familiar" not in {c["name"] for c in inspect(store.engine).get_columns("turns")}
    db.upgrade(store.engine)
    assert "familiar" in {c["name"] for c in inspect(store.engine).get_columns("turns")}
    assert [t.id for t in store.review_queue(limit=1000)] == [t.id for t in turns]
    db.downgrade(store.engine, "base")
    assert set(inspect(store.engine).get_table_names()) <= {"alembic_version"}
    db.upgrade(store.engine)
    assert db.current_revision(store.engine) == "0005"
    _populate(store, 2)  # usable again after the round trip
    assert store.page_samples().total == 2


def test_reopening_keeps_everything(tmp_path: Path) -> None:
    with Store(tmp_path) as st:
        _populate(st)
    with Store(tmp_path) as st:
        assert st.page_samples().total == 5
        assert st.check()["integrity_check"] == "ok"


def test_sqlite_runs_in_wal_with_foreign_keys(sqlite_store: Store) -> None:
    with sqlite_store.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 5000


def test_concurrent_threads_lose_nothing(store) -> None:
    store.create_label_set("defect", ["Normal", "Scratch"])
    sid, _ = store.add_sample(rgb=png_bytes(1), part="P")
    conv = store.start_conversation(sid)
    errors: list[BaseException] = []

    def worker(k: int) -> None:
        try:
            for i in range(15):
                t = store.record_turn(conv, question=f"q{k}-{i}", answer="a", task="defect", confidence=0.5)
                store.correct_turn(t, f"fixed {k}-{i}", operator=f"op{k}")
                store.set_label(sid, "defect", "Scratch" if (k + i) % 2 else "Normal", operator=f"op{k}")
        except BaseException as exc:
            errors.append(exc)

    _run_threads(worker, 8)
    assert not errors, errors
    turns = store.conversation(conv)
    assert len(turns) == 8 * 15
    assert all(t.corrected and t.answer.startswith("fixed") for t in turns)


_WRITER = textwrap.dedent("""
    import sys
    sys.path.insert(0, {root!r})
    from storage.repository import Store
    from tests.storage.conftest import png_bytes
    k = int(sys.argv[1])
    st = Store(sys.argv[2], sys.argv[3] or None)
    for i in range(25):
        sid, _ = st.add_sample(rgb=png_bytes(10_000 * k + i), part=f"proc{{k}}")
        st.set_label(sid, "defect", "Normal", operator=f"p{{k}}")
    st.close()
""")


def test_concurrent_processes_lose_nothing(store, tmp_path: Path) -> None:
    store.create_label_set("defect", ["Normal"])
    script = tmp_path / "writer.py"
    script.write_text(_WRITER.format(root=str(ROOT)))
    url = "" if store.engine.dialect.name == "sqlite" else store.url
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), str(k), str(store.data_dir), url], stderr=subprocess.PIPE, text=True
        )
        for k in range(4)
    ]
    for p in procs:
        _, err = p.communicate(timeout=240)
        assert p.returncode == 0, err
    assert store.page_samples().total == 100
    assert store.class_counts("defect") == {"Normal": 100}


_CRASH = textwrap.dedent("""
    import os, signal, sys
    sys.path.insert(0, {root!r})
    from sqlalchemy import event
    from storage.repository import Store
    from tests.storage.conftest import png_bytes
    st = Store(sys.argv[1])
    st.create_label_set("defect", ["Normal"])
    inserted = []
    @event.listens_for(st.engine, "after_cursor_execute")
    def seen(conn, cursor, statement, *args):
        if statement.lstrip().upper().startswith("INSERT INTO SAMPLES"):
            inserted.append(statement)
    @event.listens_for(st.engine, "commit")
    def die(conn):
        # The sample's INSERT has run, its blobs are on disk; the plug is pulled before COMMIT.
        if inserted:
            os.kill(os.getpid(), signal.SIGKILL)
    st.add_sample(rgb=png_bytes(1), tactile=png_bytes(2), part="P")
""")


def test_crash_between_blob_write_and_commit_leaves_the_store_consistent(tmp_path: Path) -> None:
    with Store(tmp_path):
        pass
    script = tmp_path / "crash.py"
    script.write_text(_CRASH.format(root=str(ROOT)))
    done = subprocess.run(
        [sys.executable, str(script), str(tmp_path)], timeout=120, capture_output=True, text=True
    )
    assert done.returncode == -9, done.stderr
    with Store(tmp_path) as st:
        report = st.check()
        assert report["integrity_check"] == "ok"
        assert report["missing_files"] == []  # no row points at nothing
        assert len(report["orphan_files"]) == 2  # the files written before the crash
        assert st.page_samples().total == 0
        # The same images stored again reuse the files and complete the sample.
        st.add_sample(rgb=png_bytes(1), tactile=png_bytes(2), part="P")
        assert st.check()["orphan_files"] == []


def test_full_disk_while_saving_an_image(tmp_path: Path, monkeypatch) -> None:
    st = Store(tmp_path)
    real_fsync = __import__("os").fsync

    def no_space(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("storage.blobs.os.fsync", no_space)
    with pytest.raises(StorageError, match="disk is full"):
        st.add_sample(rgb=png_bytes(3), part="P")
    monkeypatch.setattr("storage.blobs.os.fsync", real_fsync)
    assert st.blobs.temp_files() == [] and list(st.blobs) == []
    assert st.page_samples().total == 0
    st.add_sample(rgb=png_bytes(3), part="P")  # and the store keeps serving
    assert st.page_samples().total == 1
    st.close()


def test_tampered_blob_is_detected(sqlite_store: Store) -> None:
    sid, _ = sqlite_store.add_sample(rgb=png_bytes(4), part="P")
    sha = sqlite_store.get_sample(sid).rgb_sha
    path = sqlite_store.blobs.path(sha)
    path.write_bytes(png_bytes(5))
    with pytest.raises(IntegrityProblem, match="does not match its hash"):
        sqlite_store.image(sha)
    path.unlink()
    with pytest.raises(IntegrityProblem, match="missing"):
        sqlite_store.image(sha)
    assert sqlite_store.check()["missing_files"] == [sha]


def test_blob_paths_are_checked(tmp_path: Path) -> None:
    bs = BlobStore(tmp_path)
    with pytest.raises(StorageError, match="not a sha256"):
        bs.path("../../etc/passwd")
    sha = bs.put(b"abc")
    assert bs.path(sha).read_bytes() == b"abc" and bs.put(b"abc") == sha


def test_concurrent_captures_sharing_a_part_and_a_background(store) -> None:
    """Writers racing to create the same part, operator and blob all succeed, each with its own
    sample (a lost race used to hand back another capture's id on PostgreSQL)."""
    background = png_bytes(7)
    results: list[int] = []
    errors: list[BaseException] = []

    def capture(k: int) -> None:
        try:
            sid, created = store.add_sample(
                rgb=png_bytes(500 + k),
                tactile=png_bytes(900 + k),
                background=background,
                part="new-part",
                operator="new-operator",
                source="capture",
            )
            assert created
            results.append(sid)
            store.create_label_set("shared", ["A"], exist_ok=True)
            store.ensure_operator("another-new-operator")
        except BaseException as exc:
            errors.append(exc)

    _run_threads(capture, 12)
    assert not errors, errors
    assert len(set(results)) == 12
    views = [store.get_sample(i) for i in results]
    assert {v.part for v in views} == {"new-part"}
    assert len({v.rgb_sha for v in views}) == 12
    assert store.check()["missing_files"] == []


def test_reimport_does_not_undo_an_operators_correction(sqlite_store: Store) -> None:
    sqlite_store.create_label_set("defect", ["Normal", "Scratch"])
    kw = {"rgb": png_bytes(1), "part": "P", "source": "import", "labels": {"defect": "Scratch"}}
    sid, created = sqlite_store.add_sample(**kw)
    assert created and sqlite_store.current_labels(sid) == {"defect": "Scratch"}
    sqlite_store.set_label(sid, "defect", "Normal", operator="ana", reason="looked again")
    again, created = sqlite_store.add_sample(**kw)
    assert again == sid and not created
    assert sqlite_store.current_labels(sid) == {"defect": "Normal"}


def test_a_refused_argument_writes_no_file(sqlite_store: Store) -> None:
    with pytest.raises(StorageError, match="unknown source"):
        sqlite_store.add_sample(rgb=png_bytes(1), source="camera")
    with pytest.raises(StorageError, match="part id is longer"):
        sqlite_store.add_sample(rgb=png_bytes(1), part="x" * 200)
    with pytest.raises(StorageError, match="unknown sensor"):
        sqlite_store.add_sample(rgb=png_bytes(1), sensor="no-such-sensor")
    assert list(sqlite_store.blobs) == []


def test_a_finished_run_stays_finished(sqlite_store: Store) -> None:
    sqlite_store.create_label_set("defect", ["Normal"])
    sid, _ = sqlite_store.add_sample(rgb=png_bytes(1), labels={"defect": "Normal"})
    run = sqlite_store.create_run("defect", base_model="m", samples=[(sid, "train")], hyperparameters={})
    sqlite_store.update_run(run, status="running")
    sqlite_store.update_run(run, status="cancelled")
    with pytest.raises(StorageError, match="is cancelled; it cannot become succeeded"):
        sqlite_store.update_run(run, status="succeeded")
    with pytest.raises(StorageError, match="unknown run status"):
        sqlite_store.update_run(run, status="done")
    assert sqlite_store.get_run(run).status == "cancelled"


def test_sqlite_readers_do_not_hold_the_write_lock(sqlite_store: Store) -> None:
    import time

    _sid, _ = sqlite_store.add_sample(rgb=png_bytes(1), part="P")
    with sqlite_store.session(write=False) as s:
        s.execute(text("SELECT count(*) FROM samples")).scalar()
        # While this read transaction is open, a writer gets through at once.
        t0 = time.perf_counter()
        sqlite_store.add_sample(rgb=png_bytes(2), part="P")
        assert time.perf_counter() - t0 < 2.0
    assert sqlite_store.page_samples().total == 2


def test_sweep_removes_a_crashs_leftovers_but_not_a_live_writers(tmp_path: Path) -> None:
    import os
    import time

    with Store(tmp_path) as st:
        orphan = st.blobs.put(png_bytes(7))  # written, its row never committed
        tmp = st.blobs.path(orphan).parent / ".tmp-halfway"
        tmp.write_bytes(b"half")
        kept = st.add_sample(rgb=png_bytes(8), part="P")[0]
        assert st.sweep(min_age_s=3600) == {"orphan_files": [], "temp_files": []}  # too young
        old = time.time() - 7200
        for p in (st.blobs.path(orphan), tmp):
            os.utime(p, (old, old))
        assert st.sweep(min_age_s=3600) == {"orphan_files": [orphan], "temp_files": [".tmp-halfway"]}
        report = st.check()
        assert report["orphan_files"] == [] and report["temp_files"] == [] and report["missing_files"] == []
        assert st.image(st.get_sample(kept).rgb_sha)  # what rows use is untouched
        # A writer about to reuse an old orphan touches it first, so the sweep leaves it.
        again = st.blobs.put(png_bytes(9))
        os.utime(st.blobs.path(again), (old, old))
        st.blobs.put(png_bytes(9))
        assert st.sweep(min_age_s=3600)["orphan_files"] == []
