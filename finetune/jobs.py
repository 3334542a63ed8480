"""Adaptation runs from the store: plan, queue, execute, cancel, recover.

A run is planned from a label set's current labels (K examples per class for training, from
parts that give no example to validation), queued as a row with its immutable snapshot of
sample ids, and executed by a worker process (``python -m finetune.worker``), one run at a time
per data dir. Progress (phase, step, loss, ETA) is written to the run's row, where the app reads
it. Cancelling is a status change that the worker sees between steps. The adapter is written to
a hidden folder, moved into ``adapters/`` when complete, and registered together with the run's
success in one transaction; a worker killed at any point leaves no adapter registered, and the
next worker marks the run failed and removes what it left. Activating an adapter is always an
explicit, separate action.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import random
import re
import shutil
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from finetune.lora import (
    Cancelled,
    LoraSettings,
    encode_examples,
    fit_temperature,
    task_for,
    train_lora,
    write_task_info,
)
from storage.blobs import fsync_dir
from storage.errors import NotFound, StorageError
from storage.repository import Store
from vitatouch.errors import VitaTouchError, one_line

ADAPTERS = "adapters"
PARTIAL_PREFIX = ".partial-"
LOCK_NAME = ".worker.lock"


class AdaptError(VitaTouchError):
    """An adaptation that cannot run, with the reason in one line."""


@dataclass(frozen=True)
class Plan:
    """What a run will train and validate on."""

    label_set: str
    task: str
    classes: tuple[str, ...]
    k: int
    train: tuple[tuple[int, str], ...]  # (sample id, label)
    val: tuple[tuple[int, str], ...]
    counts: dict[str, int] = field(default_factory=dict)  # labelled examples per class
    skipped: tuple[str, ...] = ()  # classes of the set nobody has labelled yet

    def snapshot(self) -> list[tuple[int, str]]:
        return [(sid, "train") for sid, _ in self.train] + [(sid, "val") for sid, _ in self.val]


def val_per_class(k: int) -> int:
    """Validation examples per class: enough to stop early and to compare before/after, few
    enough that a K=5 run stays quick."""
    return min(max(3, k // 2), 15)


def plan_run(
    store: Store,
    label_set: str,
    k: int,
    *,
    classes: Sequence[str] | None = None,
    seed: int = 0,
    max_val_per_class: int | None = None,
) -> Plan:
    """A balanced few-shot set: K training examples per class, split by part (a part gives
    examples to training or to validation, never to both); samples without a part count as
    parts of their own. Raises :class:`AdaptError` with what to do when it cannot be done."""
    if not isinstance(k, int) or k < 1:
        raise AdaptError(f"K must be a whole number of at least 1, got {k!r}")
    try:
        ls = store.label_set(label_set)
    except NotFound:
        known = ", ".join(v.name for v in store.label_sets()) or "none yet"
        raise AdaptError(f"no label set {label_set!r} (known: {known})") from None
    if ls.open_vocabulary:
        raise AdaptError(f"label set {label_set!r} is free text; adaptation needs a closed set of classes")
    if classes is not None and not list(classes):
        raise AdaptError("choose at least two classes to adapt to")
    wanted = list(dict.fromkeys(classes)) if classes is not None else list(ls.classes)
    unknown = [c for c in wanted if c not in ls.classes]
    if unknown:
        raise AdaptError(f"label set {label_set!r} has no class {', '.join(map(repr, unknown))}")
    rows = store.labelled_samples(label_set, wanted)
    if not rows:
        raise AdaptError(f"label set {label_set!r} has no labelled examples yet; label some first")
    counts = {c: 0 for c in wanted}
    for _, _, value in rows:
        counts[value] += 1
    skipped = tuple(c for c in wanted if counts[c] == 0) if classes is None else ()
    use = [c for c in wanted if counts[c] > 0 or classes is not None]
    if len(use) < 2:
        raise AdaptError(
            f"label set {label_set!r} has examples of {len(use)} class; adaptation needs at least two"
        )
    short = [f"{c} ({counts[c]})" for c in use if counts[c] < k + 1]
    if short:
        raise AdaptError(
            f"K={k} needs at least {k + 1} examples per class ({k} to train, 1 to validate); "
            f"too few: {', '.join(short)}"
        )
    by_part: dict[str, list[tuple[int, str]]] = defaultdict(list)
    for sid, part, value in rows:
        by_part[part if part else f"sample:{sid}"].append((sid, value))
    rng = random.Random(seed)
    parts = sorted(by_part)
    rng.shuffle(parts)
    need = dict.fromkeys(use, k)
    cap = max_val_per_class if max_val_per_class is not None else val_per_class(k)
    train: list[tuple[int, str]] = []
    val: list[tuple[int, str]] = []
    val_n = dict.fromkeys(use, 0)
    # Training first, for every class (rarest first, so a rare class's few parts go where
    # they are needed); then validation from the parts left, skipping parts whose classes are
    # all at their cap so they stay free for classes that still need examples.
    for c in sorted(use, key=lambda c: counts[c]):
        for p in [p for p in parts if p in by_part and any(v == c for _, v in by_part[p])]:
            if need[c] <= 0:
                break
            for sid, v in by_part.pop(p):
                if need.get(v, 0) > 0:
                    train.append((sid, v))
                    need[v] -= 1
    for c in sorted(use, key=lambda c: counts[c]):
        for p in [p for p in parts if p in by_part and any(v == c for _, v in by_part[p])]:
            if val_n[c] >= cap:
                break
            for sid, v in by_part.pop(p):
                if v in val_n and val_n[v] < cap:
                    val.append((sid, v))
                    val_n[v] += 1
    missing_val = [c for c in use if val_n[c] == 0]
    if missing_val:
        raise AdaptError(
            f"class {', '.join(missing_val)}: its examples all come from the parts that training "
            f"needs for K={k}; label examples on another part or lower K"
        )
    short_train = [f"{c} ({k - need[c]})" for c in use if need[c] > 0]
    if short_train:
        raise AdaptError(
            f"not enough training examples on parts kept out of validation: {', '.join(short_train)}"
        )
    return Plan(label_set, task_for(label_set), tuple(use), k, tuple(train), tuple(val), counts, skipped)


def submit(
    store: Store,
    label_set: str,
    k: int,
    *,
    base_model: str,
    operator: str | None = None,
    settings: LoraSettings | None = None,
    seed: int = 0,
    classes: Sequence[str] | None = None,
) -> int:
    """Plan and queue a run; returns its id (the worker picks it up)."""
    plan = plan_run(store, label_set, k, classes=classes, seed=seed)
    hp = {
        "k": k,
        "seed": seed,
        "task": plan.task,
        "classes": list(plan.classes),
        "skipped_classes": list(plan.skipped),
        "lora": (settings or LoraSettings()).to_dict(),
    }
    return store.create_run(
        label_set, base_model=base_model, samples=plan.snapshot(), hyperparameters=hp, operator=operator
    )


def cancel(store: Store, run_id: int) -> None:
    """Cancel a queued or running run (a running one stops at its next step)."""
    run = store.get_run(run_id)
    if run.status not in ("queued", "running"):
        raise AdaptError(f"run {run_id} is {run.status}; only a queued or running run can be cancelled")
    store.update_run(run_id, status="cancelled", error="cancelled by the operator")


# -- execution ----------------------------------------------------------------------------------


def adapters_dir(data_dir: str | Path) -> Path:
    d = Path(data_dir) / ADAPTERS
    d.mkdir(parents=True, exist_ok=True)
    return d


def recover(store: Store) -> dict:
    """After a worker stopped: fail the runs it left running, remove half-written adapter
    folders and any folder no adapter row names (moved in just before a crash, never
    registered). Call with the worker lock held."""
    failed = store.fail_interrupted_runs("interrupted: the worker stopped before the run finished")
    root = adapters_dir(store.data_dir)
    registered = {Path(a.path).name for a in store.adapters()}
    removed = []
    for d in root.iterdir():
        if d.is_dir() and (d.name.startswith(PARTIAL_PREFIX) or d.name not in registered):
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d.name)
    return {"failed_runs": failed, "removed": removed}


def adapter_name(run_id: int, label_set: str) -> str:
    """A run's adapter folder name: safe whatever the label set is called (no separators, no
    leading dot, bounded)."""
    slug = re.sub(r"[^A-Za-z0-9_-]+", "-", label_set).strip("-_")[:60] or "labels"
    return f"run{run_id}-{slug}"


def _fsync_tree(path: Path) -> None:
    for f in path.rglob("*"):
        if f.is_file():
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
    fsync_dir(path)


def sample_images(
    store: Store, sample_id: int
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """A stored sample's ``(rgb, tactile, background)`` images (each ``None`` where it has none;
    a background only with its tactile image). A blob that is not a readable image raises
    :class:`VitaTouchError` naming the sample; a sample with no image at all raises one too."""
    from vitatouch.imageio import load_rgb

    s = store.get_sample(sample_id)

    def read(sha: str | None, what: str):
        return load_rgb(store.image(sha), what=f"sample {sample_id} {what}") if sha else None

    rgb, tac = read(s.rgb_sha, "RGB image"), read(s.tactile_sha, "tactile image")
    if rgb is None and tac is None:
        raise VitaTouchError(f"sample {sample_id} has no image")
    bg = read(s.background_sha, "tactile background") if tac is not None else None
    return rgb, tac, bg


def _load_items(store: Store, ids_labels: Sequence[tuple[int, str]]):
    return [(sid, label, *sample_images(store, sid)) for sid, label in ids_labels]


class Runner:
    """Executes runs for one base model: a loaded engine (for before/after, as chat answers),
    and a clean copy of the LLM that adapters are trained from."""

    def __init__(self, store: Store, checkpoint: str | Path | None = None, engine=None) -> None:
        from vitatouch.inference import Engine

        self.store = store
        self.engine = engine or Engine.load(checkpoint, default_adapter=False)
        if self.engine.adapter_id is not None or self.engine._peft is not None:
            raise VitaTouchError("the runner needs an engine that never had an adapter on")
        self.clean_llm = copy.deepcopy(self.engine.model.llm)
        self.base_model = str(self.engine.meta.get("id"))

    def _activate_current(self) -> None:
        """The engine as the station answers now: the active adapter, if any."""
        active = self.store.active_adapter(self.base_model)
        if active is None:
            self.engine.set_adapter(None)
        else:
            self.engine.set_adapter(
                self.store.data_dir / active.path, adapter_id=active.name, sha256=active.sha256
            )

    def execute(self, run_id: int, *, on_progress: Callable[[dict], None] | None = None) -> dict:
        """Run one queued run to its end; returns the run's final metrics (raises on failure,
        after marking the run failed)."""
        from finetune.evaluation import evaluate_examples, plot_confusion

        store = self.store
        run = store.get_run(run_id, with_samples=True)
        if run.status != "queued":
            raise AdaptError(f"run {run_id} is {run.status}, not queued")
        if run.base_model != self.base_model:
            raise AdaptError(f"run {run_id} is for {run.base_model}; this worker runs {self.base_model}")
        if not store.claim_run(run_id, os.getpid()):
            raise AdaptError(f"run {run_id} was taken or cancelled before it started")
        partial = adapters_dir(store.data_dir) / f"{PARTIAL_PREFIX}run{run_id}-{os.getpid()}"
        t0 = time.perf_counter()
        last = [0.0]

        def progress(info: dict, force: bool = False) -> None:
            info = {**info, "elapsed_s": round(time.perf_counter() - t0, 1)}
            if on_progress:
                on_progress(info)
            now = time.perf_counter()
            if force or now - last[0] > 0.5:
                last[0] = now
                with contextlib.suppress(StorageError):
                    store.update_run(run_id, progress=info)

        def cancelled() -> bool:
            try:
                return store.get_run(run_id).status == "cancelled"
            except StorageError:
                return False

        moved: Path | None = None
        try:
            hp = run.hyperparameters
            settings = LoraSettings.from_dict(hp.get("lora", {}))
            task, classes = hp["task"], list(hp["classes"])
            train_ids = [(sid, label) for sid, split, label in run.samples if split == "train"]
            val_ids = [(sid, label) for sid, split, label in run.samples if split == "val"]
            progress({"phase": "encoding", "step": 0, "total": len(run.samples)}, force=True)
            model = self.engine.model
            items = _load_items(store, train_ids + val_ids)
            examples = encode_examples(
                model, items, progress=lambda d, n: progress({"phase": "encoding", "step": d, "total": n})
            )
            train, val = examples[: len(train_ids)], examples[len(train_ids) :]
            if cancelled():
                raise Cancelled()
            self._activate_current()
            before, _, _ = evaluate_examples(self.engine, val, task, classes)
            store.update_run(run_id, metrics_before=before)
            if partial.exists():
                shutil.rmtree(partial)
            original_llm = model.llm
            model.llm = self.clean_llm  # train from the base LLM, whatever adapter is active
            try:
                result = train_lora(
                    model,
                    train,
                    val,
                    task,
                    classes,
                    partial,
                    settings,
                    on_step=progress,
                    should_stop=cancelled,
                )
            finally:
                model.llm = original_llm
            # Calibrate and judge the adapter as chat will load it.
            self.engine.set_adapter(partial, adapter_id=f"run{run_id}")
            after, raw, truth = evaluate_examples(self.engine, val, task, classes)
            temperature = fit_temperature(raw, truth)
            write_task_info(
                partial,
                task=task,
                classes=classes,
                temperature=temperature,
                label_set=run.label_set,
                run_id=run_id,
            )
            after = {
                **after,
                "temperature": temperature,
                "train_n": len(train),
                "best_epoch": result.best_epoch,
                "epochs": len(result.history) - 1,
                "stopped": result.stopped,
                "history": result.history,
                "wall_s": round(time.perf_counter() - t0, 1),
            }
            plot_confusion(after, partial / "confusion.png", f"{run.label_set}: run {run_id}, validation")
            self._activate_current()  # back to what the station runs: activation is explicit
            from vitatouch.checkpoint import folder_sha256

            _fsync_tree(partial)
            name = adapter_name(run_id, run.label_set)
            final = adapters_dir(store.data_dir) / name
            if final.exists():  # left by a crash between the move and the commit (run ids are unique)
                shutil.rmtree(final)
            sha = folder_sha256(partial)
            os.replace(partial, final)
            moved = final
            fsync_dir(final.parent)
            try:
                adapter_id = store.complete_run(
                    run_id,
                    name=name,
                    path=f"{ADAPTERS}/{name}",
                    sha256=sha,
                    metrics_after=after,
                    progress={
                        "phase": "done",
                        "step": result.steps,
                        "total": result.steps,
                        "elapsed_s": after["wall_s"],
                    },
                )
            except StorageError:
                if cancelled():
                    raise Cancelled() from None
                raise
            moved = None  # registered: the folder is the adapter's now
            return {
                "run_id": run_id,
                "adapter_id": adapter_id,
                "adapter": name,
                "before": before,
                "after": after,
            }
        except (Cancelled, KeyboardInterrupt) as exc:
            self._discard(partial, moved)
            with contextlib.suppress(StorageError):
                if store.get_run(run_id).status == "running":  # Ctrl-C: the operator's cancel
                    store.update_run(run_id, status="cancelled", error="interrupted")
            with contextlib.suppress(Exception):
                self._activate_current()
            if isinstance(exc, KeyboardInterrupt):
                raise
            raise AdaptError(f"run {run_id} was cancelled") from None
        except BaseException as exc:
            self._discard(partial, moved)
            message = one_line(exc) or type(exc).__name__
            with contextlib.suppress(StorageError):
                if store.get_run(run_id).status == "running":
                    store.update_run(run_id, status="failed", error=message[:2000])
            with contextlib.suppress(Exception):
                self._activate_current()
            if isinstance(exc, Exception):
                raise AdaptError(f"run {run_id} failed: {message}") from None
            raise

    def _discard(self, partial: Path, moved: Path | None) -> None:
        """Remove what this run wrote: its hidden folder, and the moved one if no row names it."""
        shutil.rmtree(partial, ignore_errors=True)
        if moved is not None and moved.name not in {Path(a.path).name for a in self.store.adapters()}:
            shutil.rmtree(moved, ignore_errors=True)


# -- the worker process -------------------------------------------------------------------------


@contextlib.contextmanager
def worker_lock(data_dir: str | Path, *, blocking: bool = False):
    """The one-worker-per-data-dir lock (an flock on ``adapters/.worker.lock``); yields whether
    it was obtained. The kernel drops it when the process dies, however it dies."""
    import fcntl

    path = adapters_dir(data_dir) / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
            got = True
        except BlockingIOError:
            got = False
        yield got
    finally:
        os.close(fd)


def worker_running(data_dir: str | Path) -> bool:
    with worker_lock(data_dir) as got:
        return not got


def spawn_worker(
    data_dir: str | Path,
    *,
    db_url: str | None = None,
    checkpoint: str | Path | None = None,
    idle_exit_s: float = 600,
) -> subprocess.Popen | None:
    """Start a worker process for the data dir unless one runs; its output goes to
    ``logs/worker.log``. The database URL travels in the environment, not the command line."""
    if worker_running(data_dir):
        return None
    logs = Path(data_dir) / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable,
        "-m",
        "finetune.worker",
        "--data-dir",
        str(data_dir),
        "--idle-exit",
        str(idle_exit_s),
    ]
    if checkpoint:
        cmd += ["--checkpoint", str(checkpoint)]
    env = dict(os.environ)
    if db_url:
        env["VITATOUCH_DB_URL"] = db_url
    log = open(logs / "worker.log", "ab")
    try:
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    finally:
        log.close()


def serve(
    data_dir: str | Path,
    *,
    db_url: str | None = None,
    checkpoint: str | Path | None = None,
    poll_s: float = 1.0,
    idle_exit_s: float = 600,
    once: bool = False,
) -> int:
    """The worker loop: take the lock, recover, then run queued runs oldest first. A run queued
    while this worker was leaving (it still held the lock, so none was started) is not
    stranded: after letting the lock go the queue is looked at again."""
    while True:
        rc = _serve_locked(data_dir, db_url, checkpoint, poll_s, idle_exit_s, once)
        with Store(data_dir, db_url) as store:
            pending = store.next_queued_run() is not None
        if rc != 0 or once or not pending or worker_running(data_dir):
            return rc


def _serve_locked(data_dir, db_url, checkpoint, poll_s: float, idle_exit_s: float, once: bool) -> int:
    with worker_lock(data_dir) as got:
        if not got:
            print("vitatouch worker: another worker runs for this data dir", file=sys.stderr)
            return 0
        store = Store(data_dir, db_url)
        try:
            print(f"vitatouch worker: recovered {recover(store)}", flush=True)
            runner = None
            idle_since = time.monotonic()
            while True:
                run = store.next_queued_run()
                if run is None:
                    if once or time.monotonic() - idle_since > idle_exit_s:
                        return 0
                    time.sleep(poll_s)
                    continue
                runner = runner or Runner(store, checkpoint)
                if run.base_model != runner.base_model:
                    store.update_run(
                        run.id, status="failed", error=f"no worker for base model {run.base_model}"
                    )
                    continue
                try:
                    out = runner.execute(run.id)
                    print(f"vitatouch worker: run {run.id} succeeded: adapter {out['adapter']}", flush=True)
                except Exception as exc:  # one run's failure never stops the queue
                    print(f"vitatouch worker: {one_line(exc)}", flush=True)
                idle_since = time.monotonic()
        finally:
            store.close()


def format_progress(info: dict) -> str:
    """One line of progress for a terminal."""
    phase = info.get("phase", "")
    parts = [f"{phase:10s}"]
    if "step" in info and "total" in info:
        parts.append(f"{info['step']}/{info['total']}")
    if info.get("epoch"):
        parts.append(f"epoch {info['epoch']}")
    if info.get("loss") is not None:
        parts.append(f"loss {info['loss']:.3f}")
    if info.get("val_loss") is not None and not math.isnan(info["val_loss"]):
        parts.append(f"val {info['val_loss']:.3f}")
    if info.get("eta_s") is not None:
        parts.append(f"eta {info['eta_s']:.0f}s")
    return "  ".join(parts)
