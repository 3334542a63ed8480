"""A station process for the kill tests: it does one kind of write in a loop and prints
``ack <id>`` after each write the app has acknowledged (the UI would show it), flushing, so
the parent knows exactly what was promised when it sends SIGKILL.

    python tests/reliability/station_child.py MODE DATA_DIR CHECKPOINT

MODE: ``corrections`` (Station.correct on one turn), ``samples`` (Station.start with new
images: blob writes), ``samples-then-pull-the-plug`` (the same, killed on the fourth between its
files and its commit), ``adapt`` (queue a long run for the background worker, print
``training <run id> <worker pid>`` once it trains, then wait to be killed).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from app.services import Station
from finetune import jobs
from finetune.lora import LoraSettings
from tests.app.helpers import png


def main(mode: str, data_dir: str, checkpoint: str) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="vitatouch-child-"))

    def image(seed: int) -> str:  # a new random PNG per seed, as an upload would arrive
        return png(tmp / f"{seed}.png", seed)

    station = Station(data_dir, checkpoint=checkpoint, spawn_workers=False, orphan_grace_s=3600)
    print("ready", flush=True)
    if mode == "corrections":
        ins = station.start("ana", image(1), image(2), part="P-kill")
        _, turn = station.ask("ana", ins, "Is this object hard or soft?")
        for i in range(1_000_000):
            cid = station.correct("ana", turn, f"answer {i}", reason=f"pass {i}")
            print(f"ack {cid}", flush=True)
    elif mode == "samples":
        for i in range(1_000_000):
            ins = station.start("ana", image(100 + 2 * i), image(101 + 2 * i), part=f"P{i}")
            print(f"ack {ins.sample_id}", flush=True)
    elif mode == "samples-then-pull-the-plug":
        # Three samples stored, then the plug is pulled on the fourth after its image files are
        # on disk and its row is written, before the commit: the worst moment, every time.
        import os
        import signal

        from sqlalchemy import event

        for i in range(3):
            ins = station.start("ana", image(100 + 2 * i), image(101 + 2 * i), part=f"P{i}")
            print(f"ack {ins.sample_id}", flush=True)
        inserted = []

        @event.listens_for(station.store.engine, "after_cursor_execute")
        def seen(conn, cursor, statement, *args):
            if statement.lstrip().upper().startswith("INSERT INTO SAMPLES"):
                inserted.append(statement)

        @event.listens_for(station.store.engine, "commit")
        def die(conn):
            if inserted:
                os.kill(os.getpid(), signal.SIGKILL)

        station.start("ana", image(900), image(901), part="P-last")
    elif mode == "adapt":
        slow = LoraSettings(top_layers=1, max_epochs=500, min_epochs=500, max_steps=100_000, batch_size=1)
        run_id = jobs.submit(station.store, "defect", 2, base_model=station.base_model, settings=slow)
        worker = jobs.spawn_worker(station.data_dir, checkpoint=checkpoint, idle_exit_s=60)
        while True:
            run = station.store.get_run(run_id)
            if run.status == "running" and run.progress.get("phase") == "training":
                print(f"training {run_id} {worker.pid}", flush=True)
                break
            time.sleep(0.1)
        time.sleep(3600)
    else:
        raise SystemExit(f"unknown mode {mode}")


if __name__ == "__main__":
    main(*sys.argv[1:4])
