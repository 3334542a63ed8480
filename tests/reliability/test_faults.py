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


# --------------------------------------------------------------------------------------------
# Issue 27: the robot cell under faults. One part, one sample; a full disk refused up front;
# what failed uploads left is swept at start-up.


def test_a_robot_retry_with_the_same_key_gets_the_first_reply_and_stores_nothing(station, tmp_path):
    rgb, tac = png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2)
    first = station.robot_inspect("ana", rgb, tac, part="P-7", client_key="P-7/attempt-1")
    assert "repeat" not in first and first["sample_id"] >= 1
    samples, turns = station.store.page_samples().total, _turns(station)
    again = station.robot_inspect("ana", rgb, tac, part="P-7", client_key="P-7/attempt-1")
    assert {k: v for k, v in again.items() if k != "repeat"} == first
    assert "not stored again" in again["repeat"] and "\n" not in again["repeat"]
    assert (station.store.page_samples().total, _turns(station)) == (samples, turns)
    # A new attempt (a new key) is a new inspection, of the same images too.
    other = station.robot_inspect("ana", rgb, tac, part="P-7", client_key="P-7/attempt-2")
    assert other["sample_id"] != first["sample_id"] and "repeat" not in other


def test_a_reused_key_with_another_part_is_a_conflict_and_the_part_is_held(station, tmp_path):
    # Issue 49, item 3: a robot whose attempt counter reset after a power cycle sends a new part
    # under an old key. Given the first part's reply, a defect would pass on a normal's verdict.
    rgb, tac = png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2)
    first = station.robot_inspect("ana", rgb, tac, part="cell1-77", client_key="cell1-attempt-77")
    samples, turns = station.store.page_samples().total, _turns(station)
    other_images = station.robot_inspect(
        "ana", png(tmp_path / "r2.png", 3), png(tmp_path / "t2.png", 4), part="cell1-77",
        client_key="cell1-attempt-77",
    )
    assert other_images["sort"] == "hold for manual inspection" and other_images["verdict"] is None
    assert other_images["conflict"] == {
        "client_key": "cell1-attempt-77",
        "sample_id": first["sample_id"],
        "differs": ["RGB image", "tactile image"],
    }
    assert "not inspected or stored" in other_images["error"] and "\n" not in other_images["error"]
    assert "answers" not in other_images and "repeat" not in other_images
    # The same images under the key, but named as another part: a conflict too.
    other_part = station.robot_inspect("ana", rgb, tac, part="cell1-78", client_key="cell1-attempt-77")
    assert other_part["conflict"]["differs"] == ["part id"] and other_part["sort"].startswith("hold")
    # A press clip given where the first request had none differs as well.
    from tests.app.test_press_clips import _press_video

    video = _press_video(tmp_path / "press.mp4")
    with_clip = station.robot_inspect(
        "ana", rgb, tac, part="cell1-77", client_key="cell1-attempt-77", clip_path=str(video)
    )
    assert with_clip["conflict"]["differs"] == ["press clip"]
    assert (station.store.page_samples().total, _turns(station)) == (samples, turns)  # nothing stored
    # The true retry still gets the first reply.
    again = station.robot_inspect("ana", rgb, tac, part="cell1-77", client_key="cell1-attempt-77")
    assert {k: v for k, v in again.items() if k != "repeat"} == first


def test_the_robot_keeps_encoded_pairs_not_decoded_clips(station, tmp_path):
    # Issue 49, item 1: two /inspect calls with large clips took the server from 1.9 to 5.9 GB;
    # the 32 pairs kept for /ask held every decoded frame.
    from tests.app.test_press_clips import _press_video

    video = _press_video(tmp_path / "press.mp4")
    reply = station.robot_inspect("ana", png(tmp_path / "r.png", 1), None, clip_path=str(video))
    kept = station._robot[reply["sample_id"]]
    assert kept.clip is None and kept.rgb is None and kept.tactile is None and kept.ctx is not None
    assert kept.clip_info["frames"] >= 2  # what the clip was is still told
    ans, _ = station.ask_sample("ana", reply["sample_id"], "Is this object hard or soft?")
    assert ans.label in ("Hard", "Soft")


def test_a_robot_retry_after_the_station_died_before_replying_gets_one_sample(tmp_path, test_checkpoint):
    data = tmp_path / "data"
    rgb, tac = png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2)
    station = Station(data, checkpoint=test_checkpoint, spawn_workers=False)

    def died(*args, **kwargs):  # the sample is committed; the station dies before it replies
        raise KeyboardInterrupt

    station.verdict = died
    with pytest.raises(KeyboardInterrupt):
        station.robot_inspect("ana", rgb, tac, part="P-8", client_key="P-8/1")
    station.close()
    station = _restart(data, test_checkpoint)
    try:
        assert station.store.page_samples().total == 1
        reply = station.robot_inspect("ana", rgb, tac, part="P-8", client_key="P-8/1")
        assert station.store.page_samples().total == 1 and "not stored again" in reply["repeat"]
        sid = reply["sample_id"]
        assert reply["answers"]["hardness"]["label"] in ("Hard", "Soft") and "sort" in reply
        assert station.store.get_turn(reply["answers"]["hardness"]["turn"]).question  # now recorded
        # The reply made after the restart is the one every later retry gets.
        turns = _turns(station)
        again = station.robot_inspect("ana", rgb, tac, part="P-8", client_key="P-8/1")
        assert again == reply and again["sample_id"] == sid and _turns(station) == turns
    finally:
        station.close()


def test_the_same_pair_without_a_key_is_recognised_by_its_hashes(station, tmp_path):
    rgb, tac = png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2)
    first = station.robot_inspect("ana", rgb, tac, part="P-9")
    again = station.robot_inspect("ana", png(tmp_path / "r2.png", 1), png(tmp_path / "t2.png", 2), part="P-9")
    assert again["sample_id"] == first["sample_id"] and "same images of part P-9" in again["repeat"]
    assert station.store.page_samples().total == 1
    # Another part, or other images, are new samples.
    assert "repeat" not in station.robot_inspect("ana", rgb, tac, part="P-10")
    assert "repeat" not in station.robot_inspect("ana", rgb, png(tmp_path / "t3.png", 3), part="P-9")
    assert station.store.page_samples().total == 3


def _turns(station) -> int:
    from storage.models import Turn

    with station.store.session(write=False) as s:
        return s.query(Turn).count()


def test_under_the_free_space_floor_new_work_is_refused_in_one_line(station, tmp_path):
    station.min_free_bytes = 2**62  # more than any disk has: the disk is "full"
    rgb, tac = png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2)
    with pytest.raises(VitaTouchError, match="disk is nearly full") as info:
        station.start("ana", rgb, tac)
    assert "\n" not in str(info.value)
    with pytest.raises(VitaTouchError, match="disk is nearly full"):
        station.robot_inspect("ana", rgb, tac, client_key="P-1/1")
    assert station.store.page_samples().total == 0
    # An adaptation writes an adapter (issue 49, item 8): refused too, before a run is queued.
    station.store.create_label_set("defect", ["Normal", "Scratch"], exist_ok=True)
    with pytest.raises(VitaTouchError, match="disk is nearly full"):
        station.adapt("eve", "defect", 1)
    assert station.store.runs() == []
    station.min_free_bytes = 0
    assert station.robot_inspect("ana", rgb, tac, client_key="P-1/1")["sample_id"] >= 1


def test_the_free_space_check_compares_free_bytes_with_the_floor(tmp_path, monkeypatch):
    import shutil

    from app.services import free_space_problem

    free = shutil.disk_usage(tmp_path).free  # the real check, on the real disk
    assert free_space_problem(tmp_path, 0) is None
    assert "nearly full" in free_space_problem(tmp_path, free + 2**40)
    usage = shutil._ntuple_diskusage(30 * 2**20, 30 * 2**20 - 300 * 1024, 300 * 1024)
    monkeypatch.setattr("app.services.shutil.disk_usage", lambda path: usage)
    assert free_space_problem(tmp_path, 300 * 1024) is None  # at the floor: still works
    problem = free_space_problem(tmp_path, 300 * 1024 + 1)
    assert problem.startswith("the station's disk is nearly full (300 KB free, under its")
    assert "\n" not in problem


def test_the_restart_sweeps_what_failed_uploads_left_in_the_cache(tmp_path, test_checkpoint):
    cache = tmp_path / "data" / "cache"
    (cache / "3f9a").mkdir(parents=True)
    (cache / "3f9a" / "rgb.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 1000)  # part-written
    for i in range(3):
        (cache / f"tmp{i}abc").write_bytes(b"")  # Gradio's form parser leaves one per upload
    station = _restart(tmp_path / "data", test_checkpoint)
    try:
        assert station.swept["upload_files"] == 4
        assert [p for p in cache.rglob("*")] == []
    finally:
        station.close()
    # A live station's files (younger than the grace) are left alone.
    (cache / "tmp-live").write_bytes(b"")
    station = Station(tmp_path / "data", checkpoint=test_checkpoint, spawn_workers=False, orphan_grace_s=60)
    try:
        assert station.swept["upload_files"] == 0 and (cache / "tmp-live").exists()
    finally:
        station.close()
