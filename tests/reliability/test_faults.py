"""Faults: the app killed with SIGKILL mid-write, a full disk, a locked database.

After each kill the station is started again, as a supervisor would: every write the app had
acknowledged is there, SQLite's integrity check is ok, no file or row is left orphaned, an
interrupted adaptation is marked failed and the adapter that was active still is.
"""

from __future__ import annotations

import errno
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from app.services import Station
from storage.errors import StorageError
from tests.app.helpers import png, tiny_adapter
from vitatouch.errors import VitaTouchError

CHILD = Path(__file__).with_name("station_child.py")
pytestmark = pytest.mark.slow


def _run_and_kill(mode: str, data_dir: Path, checkpoint: Path, *, acks: int, timeout: float = 180):
    """Start the child, let it acknowledge ``acks`` writes (or start training), SIGKILL it in the
    middle of the next one; returns the acknowledged ids (or the training line)."""
    proc = subprocess.Popen(
        [sys.executable, str(CHILD), mode, str(data_dir), str(checkpoint)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    seen: list[str] = []
    deadline = time.monotonic() + timeout
    try:
        for line in proc.stdout:
            seen.append(line.strip())
            if line.startswith("training") or (acks and sum(s.startswith("ack") for s in seen) >= acks):
                break
            if time.monotonic() > deadline:
                break
        os.killpg(proc.pid, signal.SIGKILL)  # mid-write: the child never pauses between writes
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read()
    return seen


def _acked(lines: list[str]) -> list[int]:
    return [int(line.split()[1]) for line in lines if line.startswith("ack")]


def _restart(data: Path, checkpoint: Path) -> Station:
    """The station started again after the kill, as a supervisor would (sweeping at once)."""
    return Station(data, checkpoint=checkpoint, spawn_workers=False, orphan_grace_s=0)


def _consistent(station: Station) -> None:
    report = station.store.check()
    assert report["integrity_check"] == "ok"
    assert report["missing_files"] == [] and report["orphan_files"] == [] and report["temp_files"] == []


@pytest.mark.parametrize("round_", range(3))
def test_killed_during_corrections_loses_no_acknowledged_one(tmp_path, test_checkpoint, round_):
    data = tmp_path / "data"
    seen = _run_and_kill("corrections", data, test_checkpoint, acks=5 + 7 * round_)
    acked = _acked(seen)
    station = _restart(data, test_checkpoint)
    try:
        from storage.models import Correction

        with station.store.session(write=False) as s:
            stored = {c.id: c.new_answer for c in s.query(Correction)}
        assert set(acked) <= set(stored)  # every acknowledged correction is there
        assert len(stored) - len(acked) in (0, 1)  # at most the one in flight, complete or not at all
        for n, cid in enumerate(acked):
            assert stored[cid] == f"answer {n}"
        _consistent(station)
    finally:
        station.close()


@pytest.mark.parametrize("round_", range(3))
def test_killed_during_blob_writes_leaves_no_orphan_after_restart(tmp_path, test_checkpoint, round_):
    data = tmp_path / "data"
    seen = _run_and_kill("samples", data, test_checkpoint, acks=3 + 4 * round_)
    acked = _acked(seen)
    station = _restart(data, test_checkpoint)
    try:
        for sid in acked:
            sample = station.store.get_sample(sid)
            for sha in (sample.rgb_sha, sample.tactile_sha):
                station.store.image(sha)  # there, and its hash checks
        assert station.store.page_samples().total - len(acked) in (0, 1)
        _consistent(station)  # the restart swept what the kill left half done
    finally:
        station.close()


def test_killed_between_the_image_files_and_the_commit_leaves_nothing_after_restart(
    tmp_path, test_checkpoint
):
    from storage.repository import Store

    data = tmp_path / "data"
    proc = subprocess.run(
        [sys.executable, str(CHILD), "samples-then-pull-the-plug", str(data), str(test_checkpoint)],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    acked = _acked(proc.stdout.splitlines())
    assert len(acked) == 3
    with Store(data) as st:  # as the plug left it: the fourth pair's files, no row for them
        assert len(st.check()["orphan_files"]) == 2 and st.page_samples().total == 3
    station = _restart(data, test_checkpoint)
    try:
        assert len(station.swept["orphan_files"]) == 2
        assert sorted(s.id for s in station.store.page_samples().items) == sorted(acked)
        _consistent(station)
    finally:
        station.close()


def test_killed_during_adaptation_fails_the_run_and_keeps_the_active_adapter(tmp_path, test_checkpoint):
    data = tmp_path / "data"
    station = Station(data, checkpoint=test_checkpoint, spawn_workers=False)
    station.store.create_label_set("defect", ["Normal", "Scratch"])
    for i, cls in enumerate(["Normal"] * 4 + ["Scratch"] * 4):
        station.store.add_labelled_sample(
            rgb=Path(png(tmp_path / f"r{i}.png", i)).read_bytes(),
            tactile=Path(png(tmp_path / f"t{i}.png", 50 + i)).read_bytes(),
            part=f"{cls}-{i}",
            labels={"defect": cls},
        )
    before = tiny_adapter(station, "before-the-crash")
    station.activate("eve", before)
    station.close()

    seen = _run_and_kill("adapt", data, test_checkpoint, acks=0, timeout=240)
    _, run_id, worker_pid = seen[-1].split()
    try:
        os.kill(int(worker_pid), signal.SIGKILL)  # the plug was pulled: the worker dies too
    except ProcessLookupError:
        pass
    time.sleep(0.5)

    station = _restart(data, test_checkpoint)
    try:
        assert station.recovered["failed_runs"] == [int(run_id)]
        run = station.store.get_run(int(run_id))
        assert run.status == "failed" and "interrupted" in run.error and run.adapter_id is None
        assert station.store.active_adapter(station.base_model).id == before
        assert station.engine.adapter_id == "before-the-crash"  # and it is on the engine again
        assert not any(p.name.startswith(".partial-") for p in (data / "adapters").iterdir())
        _consistent(station)
    finally:
        station.close()


# --------------------------------------------------------------------------------------------
# A full disk and a locked database: a clear message, nothing half-written, still serving.


@pytest.fixture
def station(tmp_path, test_checkpoint):
    s = Station(tmp_path / "data", checkpoint=test_checkpoint, spawn_workers=False)
    yield s
    s.close()


def test_full_disk_while_saving_an_image_is_one_line_and_serving_goes_on(station, tmp_path, monkeypatch):
    real_fsync = os.fsync

    def no_space(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("storage.blobs.os.fsync", no_space)
    with pytest.raises(StorageError, match="disk is full") as info:
        station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    assert "\n" not in str(info.value)
    monkeypatch.setattr("storage.blobs.os.fsync", real_fsync)
    assert station.store.page_samples().total == 0
    _consistent(station)
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    assert station.ask("ana", ins, "Is this object hard or soft?")[0].label in ("Hard", "Soft")


def test_full_disk_while_saving_an_adapter_fails_the_run_keeping_the_active_one(
    station, tmp_path, monkeypatch, test_checkpoint
):
    from finetune import jobs
    from finetune.lora import LoraSettings

    station.store.create_label_set("defect", ["Normal", "Scratch"])
    for i, cls in enumerate(["Normal"] * 4 + ["Scratch"] * 4):
        station.store.add_labelled_sample(
            rgb=Path(png(tmp_path / f"r{i}.png", i)).read_bytes(),
            part=f"{cls}-{i}",
            labels={"defect": cls},
        )
    before = tiny_adapter(station, "kept")
    station.activate("eve", before)
    fast = LoraSettings(top_layers=1, max_epochs=1, min_epochs=1, max_steps=2, batch_size=2)
    run_id = jobs.submit(station.store, "defect", 2, base_model=station.base_model, settings=fast)

    def half_written_then_full(tensors, filename, metadata=None):
        Path(filename).write_bytes(b"\0" * 1000)  # the disk fills up mid-file
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("peft.peft_model.safe_save_file", half_written_then_full)
    with pytest.raises(jobs.AdaptError, match="space"):
        jobs.Runner(station.store, checkpoint=test_checkpoint).execute(run_id)
    run = station.store.get_run(run_id)
    assert run.status == "failed" and "space" in run.error.lower() and run.adapter_id is None
    assert [p.name for p in (station.data_dir / "adapters").iterdir() if p.is_dir()] == ["kept"]
    assert station.store.active_adapter(station.base_model).id == before


def test_a_locked_database_is_a_clear_message_and_then_works(station, tmp_path):
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    _, turn = station.ask("ana", ins, "Is this object hard or soft?")
    db = sqlite3.connect(station.data_dir / "vitatouch.db", timeout=1)
    db.execute("BEGIN EXCLUSIVE")  # another program holds the write lock
    release = threading.Timer(60, db.rollback)
    try:
        with pytest.raises((StorageError, VitaTouchError), match=r"busy|locked") as info:
            station.correct("ana", turn, "Soft", new_label="Soft")
        assert "\n" not in str(info.value)
    finally:
        release.cancel()
        db.rollback()
        db.close()
    assert station.store.corrections(turn) == []  # nothing half-written
    station.correct("ana", turn, "Soft", new_label="Soft")  # and it works once the lock is gone
    assert station.store.corrections(turn)[0].new_answer == "Soft"
