"""A shift's load on one station: concurrent operator sessions through the robot API, with and
without an adaptation job training in the background.

The station is started as ``vitatouch serve --auth-file`` would start it (login wall and all) on
a free port of 127.0.0.1, with a small VitaSim set imported. Each of ``sessions`` clients
(gradio_client, logged in as its own operator) uploads a pair through ``/inspect`` and asks
``questions`` questions about it through ``/ask`` (the four quick questions in turn), timing each
call as the client sees it. The same is done twice: with the station idle, then while a long
adaptation run trains in the background worker (niced, one thread). The job must not stall the
chat: p95 with the job under twice the idle p95, and no failed request.
"""

from __future__ import annotations

import random
import statistics
import tempfile
import threading
import time
from pathlib import Path

QUESTIONS = (
    "Is this object hard or soft?",
    "Is the surface smooth, textured or rough?",
    "Does this part have a defect? If so, which one and where?",
    "Describe the material and surface properties of this object in five words.",
)
TARGET_P95_RATIO = 2.0


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _summary(ms: list[float]) -> dict:
    if not ms:
        return {"n": 0}
    ms = sorted(ms)
    return {
        "n": len(ms),
        "p50_ms": round(statistics.median(ms), 1),
        "p95_ms": round(ms[min(len(ms) - 1, round(0.95 * (len(ms) - 1)))], 1),
        "mean_ms": round(statistics.fmean(ms), 1),
        "max_ms": round(ms[-1], 1),
    }


def _session(url, user, password, pairs, questions, seed, out, errors):
    from gradio_client import Client, handle_file

    rng = random.Random(seed)
    try:
        client = Client(url, auth=(user, password), verbose=False)
        rgb, tac = rng.choice(pairs)
        t0 = time.perf_counter()
        res = client.predict(handle_file(rgb), handle_file(tac), f"load-{user}", api_name="/inspect")
        out["inspect"].append((time.perf_counter() - t0) * 1000)
        if not res.get("sample_id"):
            errors.append(f"{user}: inspect: {res.get('error')}")
            return
        for n in range(questions):
            q = QUESTIONS[(n + seed) % len(QUESTIONS)]
            t0 = time.perf_counter()
            ans = client.predict(res["sample_id"], q, api_name="/ask")
            out["ask"].append((time.perf_counter() - t0) * 1000)
            if "error" in ans:
                errors.append(f"{user}: ask: {ans['error']}")
    except Exception as exc:  # a failed request is a result here, not a crash of the benchmark
        errors.append(f"{user}: {type(exc).__name__}: {exc}")


def _phase(url, users, pairs, questions, seed) -> dict:
    out: dict[str, list[float]] = {"inspect": [], "ask": []}
    errors: list[str] = []
    threads = [
        threading.Thread(target=_session, args=(url, u, pw, pairs, questions, seed + k, out, errors))
        for k, (u, pw) in enumerate(users)
    ]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    requests = len(out["inspect"]) + len(out["ask"])
    return {
        "wall_s": round(time.perf_counter() - t0, 1),
        "requests": requests,
        "failed": len(errors),
        "errors": errors[:10],
        "ask": _summary(out["ask"]),
        "inspect": _summary(out["inspect"]),
    }


def run(
    *,
    quick: bool = False,
    checkpoint: str | None = None,
    sessions: int | None = None,
    questions: int | None = None,
) -> dict:
    import gradio as gr

    from app.security import hash_password
    from app.services import Station, read_clip_for_store
    from app.ui import launch
    from finetune import jobs
    from finetune.lora import LoraSettings
    from storage.importers import import_dataset
    from vitatouch.sim.writer import SimConfig, write_dataset

    sessions = sessions or (2 if quick else 8)
    questions = questions or (4 if quick else 50)
    tmp = tempfile.TemporaryDirectory(prefix="vitatouch-load-")
    root = Path(tmp.name)
    sim = root / "sim"
    write_dataset(
        sim, SimConfig(objects=16, pairs_per_object=2, seed=5, workers=1, baselines=False), progress=False
    )
    import json

    rows = [json.loads(line) for line in (sim / "pairs.jsonl").read_text().splitlines()]
    pairs = [(str(sim / r["rgb"]), str(sim / r["tactile"])) for r in rows]
    users = [(f"op{k}", f"pass-{k}") for k in range(sessions)]
    auth = root / "users.json"
    auth.write_text(
        json.dumps(
            {
                "users": [
                    {"name": u, "role": "engineer", "password_hash": hash_password(p, iterations=1000)}
                    for u, p in users
                ]
            }
        )
    )
    station = Station(root / "data", checkpoint=checkpoint, auth_file=auth, worker_idle_exit_s=30)
    import_dataset(station.store, "vitaset", sim, operator=users[0][0], clip_reader=read_clip_for_store)
    port = _free_port()
    launch(station, port=port, block=False)
    url = f"http://127.0.0.1:{port}/"
    worker = None
    try:
        _phase(url, users[:1], pairs, 2, seed=99)  # warm-up: first requests compile and cache
        idle = _phase(url, users, pairs, questions, seed=0)
        endless = LoraSettings(max_epochs=10_000, min_epochs=10_000, max_steps=10**7, batch_size=4)
        run_id = jobs.submit(
            station.store, "defect_presence", 3, base_model=station.base_model, settings=endless
        )
        worker = jobs.spawn_worker(station.data_dir, checkpoint=checkpoint, idle_exit_s=30)
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            r = station.store.get_run(run_id)
            if r.status != "queued" and r.progress.get("phase") == "training":
                break
            if r.status in ("failed", "cancelled", "succeeded"):
                raise RuntimeError(f"the background run ended before the load: {r.status} {r.error}")
            time.sleep(0.5)
        step_before = station.store.get_run(run_id).progress.get("step", 0)
        busy = _phase(url, users, pairs, questions, seed=0)
        job = station.store.get_run(run_id)
        job_steps = job.progress.get("step", 0) - step_before
        still_training = job.status == "running"
        jobs.cancel(station.store, run_id)
    finally:
        if worker is not None:
            try:
                worker.wait(timeout=120)
            except Exception:
                worker.kill()
        gr.close_all()
        station.close()
        tmp.cleanup()
    ratio = busy["ask"]["p95_ms"] / idle["ask"]["p95_ms"] if idle["ask"].get("p95_ms") else None
    failed = idle["failed"] + busy["failed"]
    busy.update(job_steps_during_phase=job_steps, job_still_training=still_training)
    return {
        "checkpoint": station.engine.revision,
        "checkpoint_folder": str(checkpoint) if checkpoint else "shipped default",
        "sessions": sessions,
        "questions_per_session": questions,
        "idle": idle,
        "with_adaptation": busy,
        "p95_ratio": round(ratio, 2) if ratio else None,
        "target_p95_ratio": TARGET_P95_RATIO,
        "requests_served": idle["requests"] + busy["requests"],
        "failed_requests": failed,
        "meets_target": bool(ratio is not None and ratio < TARGET_P95_RATIO and not failed),
    }
