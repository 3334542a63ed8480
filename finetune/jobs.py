"""Adaptation runs from the store: plan, queue, execute, cancel, recover.

A run is planned from a label set's current labels (K examples per class, every one of them to
train the adapter; the run measures itself by cross-validation over their parts,
:mod:`finetune.crossval`), queued as a row with its immutable snapshot of sample ids, the checkpoint it adapts
and the station that queued it, and executed by a worker process (``python -m finetune.worker``),
one run at a time per data dir, whatever base model each run adapts. Progress (phase, step,
loss, ETA) is written to the run's row, where the app reads it. Cancelling is a status change
that the worker sees between steps. The adapter is written to a hidden folder, moved into
``adapters/`` when complete, and registered together with the run's success in one
transaction; a worker killed at any point leaves no adapter registered, and the next worker
marks the run failed and removes what it left. Activating an adapter is always an explicit,
separate action.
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

from finetune.lora import Cancelled, LoraSettings, encode_examples, task_for
from storage.blobs import fsync_dir
from storage.errors import NotFound, StorageError
from storage.repository import Store
from vitatouch.checkpoint import PARTIAL_PREFIX
from vitatouch.errors import VitaTouchError, one_line

ADAPTERS = "adapters"
#: What a run's before and after figures are measured on (``held_out`` in its metrics).
HELD_OUT = "cross-validated"
LOCK_NAME = ".worker.lock"
STATION_ID = "station-id"


class AdaptError(VitaTouchError):
    """An adaptation that cannot run, with the reason in one line."""


@dataclass(frozen=True)
class Plan:
    """What a run will train on: K examples a class, every one of them (issue 48, "K means
    K"); the run measures itself by cross-validation over their parts
    (:mod:`finetune.crossval`)."""

    label_set: str
    task: str
    classes: tuple[str, ...]
    k: int
    train: tuple[tuple[int, str], ...]  # (sample id, label)
    counts: dict[str, int] = field(default_factory=dict)  # labelled examples per class
    parts: dict[str, int] = field(default_factory=dict)  # parts the chosen examples are on
    # Classes whose K examples are on fewer than three parts: the cross-validation holds out
    # their examples, not their parts, so their figures say how the adapter repeats what it saw
    # on those parts, not how it finds them on new ones (the sorter holds such an adapter).
    same_parts: tuple[str, ...] = ()

    def snapshot(self) -> list[tuple[int, str]]:
        return [(sid, "train") for sid, _ in self.train]


#: The smallest K: cross-validation holds one example of each class out, and trains on another.
MIN_K = 2


def val_per_class(k: int) -> int:
    """Validation examples per class of the benchmarks' fixed splits (``bench adapt``), beside
    their K: the station's own runs validate by cross-validation instead."""
    return min(max(3, k // 2), 15)


def plan_run(
    store: Store,
    label_set: str,
    k: int,
    *,
    classes: Sequence[str] | None = None,
    seed: int = 0,
) -> Plan:
    """K examples of each class, all of them to train the adapter, spread over as many of the
    class's parts as there are (a part at a time, in an order the seed shuffles; samples
    without a part count as parts of their own), so the run's cross-validation over parts has
    parts to hold out. ``classes`` adapts to some of the set's classes; by default every class
    of the set, and each needs its K examples. Classes whose K examples are on fewer than three
    parts are named (:attr:`Plan.same_parts`). Raises :class:`AdaptError` with what to do (what
    to label, or which K) when it cannot be done."""
    if not isinstance(k, int) or isinstance(k, bool) or k < 1:
        raise AdaptError(f"K must be a whole number of at least 1, got {k!r}")
    if k < MIN_K:
        raise AdaptError(
            f"K={k} leaves nothing to measure the adapter by: cross-validation holds an example of "
            f"each class out and trains on the rest, so K must be at least {MIN_K}"
        )
    try:
        ls = store.label_set(label_set)
    except NotFound:
        known = ", ".join(v.name for v in store.label_sets()) or "none yet"
        raise AdaptError(f"no label set {label_set!r} (known: {known})") from None
    if ls.open_vocabulary:
        raise AdaptError(f"label set {label_set!r} is free text; adaptation needs a closed set of classes")
    wanted = list(dict.fromkeys(classes)) if classes is not None else list(ls.classes)
    unknown = [c for c in wanted if c not in ls.classes]
    if unknown:
        raise AdaptError(f"label set {label_set!r} has no class {', '.join(map(repr, unknown))}")
    if len(wanted) < 2:
        raise AdaptError(
            f"label set {label_set!r}: choose at least two classes to adapt to (got {len(wanted)})"
        )
    rows = store.labelled_samples(label_set, wanted)
    if not rows:
        raise AdaptError(f"label set {label_set!r} has no labelled examples yet; label some first")
    tally = _tally(rows)
    counts = {c: tally.get(c, (0, 0))[0] for c in wanted}
    parts = {c: tally.get(c, (0, 0))[1] for c in wanted}
    short = [c for c in wanted if counts[c] < k]
    if short:
        unlabelled = classes is None and any(counts[c] == 0 for c in wanted)
        most = min(counts[c] for c in wanted)
        raise AdaptError(
            f"K={k} needs {k} examples per class (every one trains the adapter); too few: "
            + ", ".join(f"{c} ({_on_parts(counts[c], parts[c])}: label {k - counts[c]} more)" for c in short)
            + (f"; or lower K to {most}" if most >= MIN_K else "")
            + ("; or leave out the classes nobody has labelled (choose the classes)" if unlabelled else "")
        )
    rng = random.Random(seed)
    train: list[tuple[int, str]] = []
    on_parts: dict[str, int] = {}
    for c in wanted:
        chosen, on_parts[c] = spread_over_parts(
            [(sid, _part_key(sid, part)) for sid, part, value in rows if value == c], k, rng
        )
        train += [(sid, c) for sid in sorted(chosen)]
    from finetune.heads import MIN_PARTS

    same = tuple(c for c in wanted if on_parts[c] < MIN_PARTS)
    return Plan(label_set, task_for(label_set), tuple(wanted), k, tuple(train), counts, on_parts, same)


def spread_over_parts(items: Sequence[tuple], k: int, rng: random.Random) -> tuple[list, int]:
    """``k`` of ``items`` ((key, part) pairs of one class), a part at a time, one example from
    each in turn, parts and examples in an order ``rng`` shuffles: K spread over as many parts
    as the class has, so a cross-validation over parts has parts to hold out. Returns (the
    chosen keys, the number of parts they are on). ``items`` must hold at least ``k``."""
    by_part: dict = defaultdict(list)
    for key, part in items:
        by_part[part].append(key)
    order = sorted(by_part, key=str)
    rng.shuffle(order)
    for p in order:
        rng.shuffle(by_part[p])
    chosen: list = []
    used: set = set()
    while len(chosen) < k:
        for p in order:
            if by_part[p] and len(chosen) < k:
                chosen.append(by_part[p].pop())
                used.add(p)
    return chosen, len(used)


def class_parts(store: Store, label_set: str) -> dict[str, tuple[int, int]]:
    """Each labelled class of the set: (examples, parts they are on), what :func:`plan_run`
    splits by."""
    return _tally(store.labelled_samples(label_set, None))


def _part_key(sample_id: int, part: str | None) -> str:
    """The part a sample is split with: its part, or itself when it has none."""
    return part if part else f"sample:{sample_id}"


def _tally(rows) -> dict[str, tuple[int, int]]:
    """{class: (examples, parts)} of (sample id, part, class) rows."""
    seen: dict[str, list] = defaultdict(lambda: [0, set()])
    for sid, part, value in rows:
        seen[value][0] += 1
        seen[value][1].add(_part_key(sid, part))
    return {c: (n, len(ps)) for c, (n, ps) in seen.items()}


def plan_words(
    store: Store, label_set: str, k: int, *, classes: Sequence[str] | None = None, seed: int = 0
) -> str:
    """What a run at this K would train and how it is measured, in a sentence, or why it cannot
    run and what to label (the Adapt tab shows it before *Adapt* is pressed)."""
    try:
        plan = plan_run(store, label_set, k, classes=classes, seed=seed)
    except AdaptError as exc:
        return f"K={k} cannot run: {one_line(exc)}"
    fewest = min(plan.parts.values())
    words = (
        f"K={k}: all {len(plan.train)} examples train the adapter; its figures come from "
        f"cross-validation, each example scored by a model trained without its part "
        f"({fewest} part{'s' if fewest != 1 else ''} for the class on fewest)"
    )
    if plan.same_parts:
        one = len(plan.same_parts) == 1
        words += (
            f"; {', '.join(plan.same_parts)} {'is' if one else 'are'} on fewer than 3 parts, so "
            f"{'its' if one else 'their'} examples are held out one by one, not by part: the "
            "figure will not say how new parts fare, and the sorter will hold this adapter's "
            "verdicts (label them on a third part to measure them)"
        )
    return words + "."


def _on_parts(n: int, parts: int) -> str:
    return f"{n} example{'s' if n != 1 else ''} on {parts} part{'s' if parts != 1 else ''}"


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
    checkpoint: str | Path | None = None,
    product: str | None = None,
) -> int:
    """Plan and queue a run; returns its id (the worker picks it up). ``product``: the product
    line its examples come from, in words, recorded with the adapter and named by the verdict
    it gives. The run records the
    checkpoint folder it adapts (without one, the worker's own) and the station that queued it,
    so whichever worker of this data dir takes it loads that base model, and a station that
    shares the database never takes it."""
    plan = plan_run(store, label_set, k, classes=classes, seed=seed)
    station = station_of(store.data_dir)
    # The same run asked twice (a double click, a second operator) is one run: the second
    # would train the same adapter again behind it.
    for other in store.open_runs(base_model, station=station):
        hp_other = other.hyperparameters or {}
        if (
            other.label_set == label_set
            and hp_other.get("k") == k
            and sorted(hp_other.get("classes") or ()) == sorted(plan.classes)
        ):
            raise AdaptError(
                f"run {other.id} ({label_set}, K={k}, the same classes) is already {other.status}; "
                "cancel it to queue it again"
            )
    hp = {
        "k": k,
        "seed": seed,
        "task": plan.task,
        "classes": list(plan.classes),
        "lora": (settings or LoraSettings()).to_dict(),
        "checkpoint": str(Path(checkpoint).resolve()) if checkpoint else None,
        "station": station,
        "same_parts": list(plan.same_parts),
    }
    if product and product.strip():
        hp["product"] = " ".join(product.split())[:120]
    return store.create_run(
        label_set, base_model=base_model, samples=plan.snapshot(), hyperparameters=hp, operator=operator
    )


def cancel(store: Store, run_id: int) -> None:
    """Cancel a queued or running run (a running one stops at its next step)."""
    run = store.get_run(run_id)
    if run.status not in ("queued", "running"):
        raise AdaptError(f"run {run_id} is {run.status}; only a queued or running run can be cancelled")
    try:
        store.update_run(run_id, status="cancelled", error="cancelled by the operator")
    except StorageError:  # it finished between the look and the change
        now = store.get_run(run_id).status
        raise AdaptError(f"run {run_id} is {now}; only a queued or running run can be cancelled") from None


def station_of(data_dir: str | Path) -> str:
    """This station's name for its runs: an id kept in the data dir (``station-id``), made once.
    Stations may share a database, never a data dir; the id survives a new hostname or mount
    point (a container recreated on the same volume is the same station)."""
    import uuid

    path = Path(data_dir) / STATION_ID
    try:
        return path.read_text().strip()
    except FileNotFoundError:
        pass
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{STATION_ID}.{os.getpid()}")
    tmp.write_text(f"station-{uuid.uuid4().hex[:16]}\n")
    try:
        os.link(tmp, path)  # the first writer wins; a racing one reads its id
    except FileExistsError:
        pass
    finally:
        tmp.unlink(missing_ok=True)
    return path.read_text().strip()


# -- execution ----------------------------------------------------------------------------------


def adapters_dir(data_dir: str | Path) -> Path:
    d = Path(data_dir) / ADAPTERS
    d.mkdir(parents=True, exist_ok=True)
    return d


def recover(store: Store) -> dict:
    """After a worker stopped: fail the runs it left running, remove half-written adapter
    folders and any folder no adapter row names (moved in just before a crash, never
    registered). Call with the worker lock held."""
    failed = store.fail_interrupted_runs(
        "interrupted: the worker stopped before the run finished", station=station_of(store.data_dir)
    )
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


def sample_clip(store: Store, sample_id: int) -> tuple[object | None, dict | None]:
    """A stored sample's press clip (:class:`vitatouch.tactile.clip.Clip`) and what the store
    records of it, or (None, None) where it has none. A clip that cannot be read raises
    :class:`VitaTouchError` naming the sample."""
    from vitatouch.tactile.clip import read_clip

    found = store.sample_clip(sample_id)
    if found is None:
        return None, None
    data, info = found
    return read_clip(data, what=f"sample {sample_id}'s tactile clip"), info


def _load_items(store: Store, ids_labels: Sequence[tuple[int, str]], *, clips: bool = False):
    """Adaptation items (id, label, rgb, tactile, background[, clip]); ``clips``: with each
    sample's press clip, for a model that reads clips."""
    return [
        (sid, label, *sample_images(store, sid), *((sample_clip(store, sid)[0],) if clips else ()))
        for sid, label in ids_labels
    ]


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
        # The station's sensor onboarding: the run's "before" is the model as the station runs it.
        from vitatouch.onboarding import Onboarding, onboarding_path

        path = onboarding_path(store.data_dir, self.base_model)
        if path.is_file():
            with contextlib.suppress(VitaTouchError):
                self.engine.onboarding = Onboarding.load(path)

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
        from finetune.evaluation import classification_metrics, evaluate_examples, no_gain, plot_confusion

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
            # Every example of the snapshot trains the adapter (a run queued before runs were
            # cross-validated had validation and test splits: they train it too).
            ids = [(sid, label) for sid, _, label in run.samples]
            progress({"phase": "encoding", "step": 0, "total": len(ids)}, force=True)
            model = self.engine.model

            def encoding(done: int, total: int) -> None:
                if done % 16 == 0 and cancelled():
                    raise Cancelled()
                progress({"phase": "encoding", "step": done, "total": total})

            items = _load_items(store, ids, clips=model.cfg.tactile.frames > 1)
            examples = encode_examples(model, items, progress=encoding)
            # The folds keep a part's examples together; a class on too few parts to hold one
            # out has its examples held out one by one (the plan named it).
            few = set(hp.get("same_parts") or ())
            parts = {sid: _part_key(sid, part) for sid, part, _ in store.labelled_samples(run.label_set)}
            for e in examples:
                e.part = parts.get(e.key, _part_key(e.key, None))
                e.group = f"{e.part}#{e.key}" if e.label in few else e.part
            if cancelled():
                raise Cancelled()
            self._activate_current()

            def evaluating(total: int):
                def report(done: int, _n: int) -> None:
                    if done % 8 == 0 and cancelled():
                        raise Cancelled()
                    progress({"phase": "evaluating", "step": done, "total": total})

                return report

            # Before: the model as the station answers now, on every example (it saw none).
            progress({"phase": "evaluating", "step": 0, "total": len(examples)}, force=True)
            before, _, _ = evaluate_examples(self.engine, examples, task, classes, evaluating(len(examples)))
            before["held_out"] = HELD_OUT
            store.update_run(run_id, metrics_before=before)
            if cancelled():
                raise Cancelled()
            if partial.exists():
                shutil.rmtree(partial)

            span = {"offset": 0, "fold": None, "last": 0}

            def training(info: dict) -> None:
                # The LoRAs' steps run on across folds, so the bar and the loss curve go one
                # way; the total counts the runs still to come as long as the current one.
                if info.get("fold") and info.get("phase") in ("training", "validating") and info.get("total"):
                    if info["fold"] != span["fold"]:
                        span["offset"] += span["last"]
                        span["fold"] = info["fold"]
                    span["last"] = info["total"]
                    step = span["offset"] + info["step"]
                    total = span["offset"] + info["total"] * (info["folds"] - info["fold"] + 1)
                    left = info["total"] - info["step"]  # this LoRA's: its ETA gives the pace
                    if info.get("eta_s") is not None and left > 0:
                        info = {**info, "eta_s": round(info["eta_s"] / left * (total - step), 1)}
                    info = {**info, "step": step, "total": total}
                progress(info)

            from finetune.crossval import adapt

            done = adapt(
                self.engine, self.clean_llm, examples, task, classes, partial, settings,
                adapter_id=f"run{run_id}", on_step=training, should_stop=cancelled,
                extra={"label_set": run.label_set, "run_id": run_id,
                       **({"product": hp["product"]} if hp.get("product") else {})},
            )  # fmt: skip
            result, heads = done.result, done.heads
            if cancelled():
                raise Cancelled()
            # After: the fusion out of fold, weights nested: each example scored by heads, a
            # LoRA and weights that never saw its part (or, for a class on too few parts, it).
            after = classification_metrics([e.label for e in examples], done.predictions(classes), classes)
            after = {
                **after,
                "held_out": HELD_OUT,
                "cv_folds": done.folds,
                "cv_by": done.by,
                "same_parts": list(hp.get("same_parts") or []),
                "temperature": done.temperature,
                "product": hp.get("product"),
                "fusion": heads.weights,
                "components": heads.report,
                "train_n": len(examples),
                "epochs": len(result.history) - 1,
                "fold_history": done.fold_history,
                "stopped": result.stopped,
                "history": result.history,
                "wall_s": round(time.perf_counter() - t0, 1),
            }
            # An adapter that reads nothing, or is no better than the model without it, says so
            # and is not offered for activation without an override.
            after["no_gain"] = no_gain(before, after, heads.report, len(classes))
            plot_confusion(after, partial / "confusion.png", f"{run.label_set}: run {run_id}, {HELD_OUT}")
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
            pending = store.next_queued_run(station=station_of(data_dir)) is not None
        if rc != 0 or once or not pending or worker_running(data_dir):
            return rc


def _serve_locked(data_dir, db_url, checkpoint, poll_s: float, idle_exit_s: float, once: bool) -> int:
    with worker_lock(data_dir) as got:
        if not got:
            print("vitatouch worker: another worker runs for this data dir", file=sys.stderr)
            return 0
        store = Store(data_dir, db_url)
        station = station_of(data_dir)
        try:
            print(f"vitatouch worker: recovered {recover(store)}", flush=True)
            runner: Runner | None = None
            idle_since = time.monotonic()
            while True:
                run = store.next_queued_run(station=station)
                if run is None:
                    if once or time.monotonic() - idle_since > idle_exit_s:
                        return 0
                    time.sleep(poll_s)
                    continue
                try:
                    if runner is None or runner.base_model != run.base_model:
                        runner = None  # one base model in memory at a time
                        runner = _load_runner(store, run, checkpoint)
                    out = runner.execute(run.id)
                    print(f"vitatouch worker: run {run.id} succeeded: adapter {out['adapter']}", flush=True)
                except Exception as exc:  # one run's failure never stops the queue
                    message = one_line(exc) or type(exc).__name__
                    with contextlib.suppress(StorageError):
                        if store.get_run(run.id).status == "queued":  # failed before it started
                            store.update_run(run.id, status="failed", error=message[:2000])
                    print(f"vitatouch worker: {message}", flush=True)
                idle_since = time.monotonic()
        finally:
            store.close()


def _load_runner(store: Store, run, fallback: str | Path | None) -> Runner:
    """A runner for the base model a run adapts, from the checkpoint the run names (runs queued
    before runs named one: the worker's own)."""
    recorded = run.hyperparameters.get("checkpoint") or fallback
    try:
        loaded = Runner(store, recorded)
    except VitaTouchError as exc:
        raise AdaptError(f"run {run.id}: cannot load its base model: {one_line(exc)}") from None
    if loaded.base_model != run.base_model:
        where = recorded or "the shipped checkpoint"
        raise AdaptError(f"run {run.id} adapts {run.base_model}, but {where} is {loaded.base_model}")
    return loaded


def follow_run(
    store: Store,
    run_id: int,
    *,
    db_url: str | None = None,
    checkpoint: str | Path | None = None,
    on_progress: Callable[[dict], None] | None = None,
    poll_s: float = 0.5,
) -> dict:
    """Wait for a run another process executes, passing its progress on; returns what
    :meth:`Runner.execute` returns, or raises :class:`AdaptError` when it fails or is
    cancelled. While it is queued with no worker alive (one left just as it was queued) a
    worker is started, one at a time; when started workers keep ending with the run still
    queued, it says so and points to the worker's log. Ctrl-C cancels the run."""
    seen: dict | None = None
    proc: subprocess.Popen | None = None
    tries = 0
    try:
        while True:
            run = store.get_run(run_id)
            if run.status == "succeeded":
                adapter = store.get_adapter(run.adapter_id)
                return {
                    "run_id": run_id,
                    "adapter_id": run.adapter_id,
                    "adapter": adapter.name,
                    "before": run.metrics_before,
                    "after": run.metrics_after,
                }
            if run.status in ("failed", "cancelled"):
                raise AdaptError(f"run {run_id} {run.status}: {run.error or 'no reason recorded'}")
            if run.progress and run.progress != seen and on_progress:
                seen = run.progress
                on_progress(seen)
            starting = proc is not None and proc.poll() is None
            if run.status == "queued" and not starting and not worker_running(store.data_dir):
                if tries >= 3:
                    log = Path(store.data_dir) / "logs" / "worker.log"
                    raise AdaptError(
                        f"run {run_id} is still queued: {tries} workers started for it ended "
                        f"without taking it (see {log})"
                    )
                proc = spawn_worker(store.data_dir, db_url=db_url, checkpoint=checkpoint)
                tries += proc is not None
            elif run.status == "running":
                tries = 0
            time.sleep(poll_s)
    except KeyboardInterrupt:
        try:
            cancel(store, run_id)
        except AdaptError as exc:  # it ended meanwhile
            raise AdaptError(f"interrupted: {exc}") from None
        raise AdaptError(f"run {run_id} cancelled (interrupted); nothing was registered") from None


def format_progress(info: dict) -> str:
    """One line of progress for a terminal."""
    phase = info.get("phase", "")
    parts = [f"{phase:10s}"]
    if info.get("fold") and info.get("folds"):  # cross-validation's LoRAs, then the final one
        last = info["fold"] == info["folds"]
        parts.append("final run" if last else f"fold {info['fold']}/{info['folds'] - 1}")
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
