"""Adaptation runs from the store: plan, queue, execute, cancel, recover.

A run is planned from a label set's current labels (K examples per class for training; from
other parts, validation examples for early stopping and test examples for the before/after
figures), queued as a row with its immutable snapshot of sample ids, the checkpoint it adapts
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

from finetune.heads import finish_adapter, validation_scores
from finetune.lora import (
    Cancelled,
    LoraSettings,
    encode_examples,
    task_for,
    train_lora,
)
from storage.blobs import fsync_dir
from storage.errors import NotFound, StorageError
from storage.repository import Store
from vitatouch.checkpoint import PARTIAL_PREFIX
from vitatouch.errors import VitaTouchError, one_line

ADAPTERS = "adapters"
LOCK_NAME = ".worker.lock"
STATION_ID = "station-id"


class AdaptError(VitaTouchError):
    """An adaptation that cannot run, with the reason in one line."""


@dataclass(frozen=True)
class Plan:
    """What a run will train on, stop early on (validation) and report on (test)."""

    label_set: str
    task: str
    classes: tuple[str, ...]
    k: int
    train: tuple[tuple[int, str], ...]  # (sample id, label)
    val: tuple[tuple[int, str], ...]
    test: tuple[tuple[int, str], ...] = ()
    counts: dict[str, int] = field(default_factory=dict)  # labelled examples per class
    # Classes on too few parts to hold any out: their validation and test examples come from
    # parts that training has too, so their figures say how the adapter repeats what it saw,
    # not how it finds them on new parts (the sorter holds such an adapter's verdicts).
    same_parts: tuple[str, ...] = ()

    def snapshot(self) -> list[tuple[int, str]]:
        return (
            [(sid, "train") for sid, _ in self.train]
            + [(sid, "val") for sid, _ in self.val]
            + [(sid, "test") for sid, _ in self.test]
        )


def val_per_class(k: int) -> int:
    """Validation (and as many test) examples per class: enough to stop early and to compare
    before/after, few enough that a K=5 run stays quick."""
    return min(max(3, k // 2), 15)


def plan_run(
    store: Store,
    label_set: str,
    k: int,
    *,
    classes: Sequence[str] | None = None,
    seed: int = 0,
    max_val_per_class: int | None = None,
    same_parts: bool = True,
) -> Plan:
    """A balanced few-shot set, split by part (a part gives examples to one split only;
    samples without a part count as parts of their own): K training examples per class, then
    validation examples (early stopping, calibration) and test examples (the before/after
    figures the run reports, seen by nothing that shaped the adapter), at least one of each per
    class. ``classes`` adapts to some of the set's classes; by default every class of the set,
    and each needs its examples. Classes on too few parts to hold parts out: with
    ``same_parts`` (the default) their examples are split within their parts instead (the
    classes on fewest parts first, as few classes as will do), and the plan names them
    (:attr:`Plan.same_parts`). Raises :class:`AdaptError` with what to do (what to label, or
    which K) when it cannot be done."""
    if not isinstance(k, int) or isinstance(k, bool) or k < 1:
        raise AdaptError(f"K must be a whole number of at least 1, got {k!r}")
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
    by_part: dict[str, list[tuple[int, str]]] = defaultdict(list)
    for sid, part, value in rows:
        by_part[_part_key(sid, part)].append((sid, value))
    need_n = k + 2
    short = [c for c in wanted if counts[c] < need_n]
    if short:
        unlabelled = classes is None and any(counts[c] == 0 for c in wanted)
        most = min(counts[c] for c in wanted) - 2
        raise AdaptError(
            f"K={k} needs at least {need_n} examples per class ({k} to train, 1 to validate, "
            f"1 to test); too few: "
            + ", ".join(
                f"{c} ({_on_parts(counts[c], parts[c])}: label {need_n - counts[c]} more)" for c in short
            )
            + (f"; or lower K to {most}" if most >= 1 else "")
            + ("; or leave out the classes nobody has labelled (choose the classes)" if unlabelled else "")
        )
    cap = max_val_per_class if max_val_per_class is not None else val_per_class(k)
    rng = random.Random(seed)
    shuffled = sorted(by_part)
    rng.shuffle(shuffled)
    # The seed's shuffle first; when parts are few and uneven that can spend them badly (three
    # small parts on training where one big one would do), so then training takes the parts
    # richest in its class first, and then other shuffles, before saying it cannot be done.
    orders = [(shuffled, False), (shuffled, True)]
    for extra in range(1, 9):
        again = sorted(by_part)
        random.Random(seed * 1000 + extra).shuffle(again)
        orders.append((again, extra % 2 == 0))
    try:
        train, val, test = _first_split(by_part, orders, wanted, counts, k, cap)
        same: tuple[str, ...] = ()
    except AdaptError as exc:
        # Too few parts to hold one out for validation and another for test: rather than refuse,
        # split the examples of the classes with the fewest parts within their parts, one more
        # class at a time until a split is found (those classes are recorded, and said).
        if not same_parts:
            raise AdaptError(f"{exc}{_collect_hint(_fewest(wanted, parts), counts, parts)}") from None
        order = sorted(wanted, key=lambda c: (parts[c], counts[c]))
        for n in range(1, len(order) + 1):
            few = tuple(c for c in wanted if c in order[:n])
            split_up: dict[str, list[tuple[int, str]]] = defaultdict(list)
            for p, items in by_part.items():
                for sid, v in items:
                    split_up[f"{p}#{sid}" if v in few else p].append((sid, v))
            again_order = sorted(split_up)
            rng.shuffle(again_order)
            try:
                train, val, test = _first_split(
                    split_up, [(again_order, False), (again_order, True)], wanted, counts, k, cap
                )
                same = few
                break
            except AdaptError:
                continue
        else:  # not even every class split within its parts: K is too large for the examples
            raise AdaptError(f"{exc}{_collect_hint(_fewest(wanted, parts), counts, parts)}") from None
    return Plan(
        label_set, task_for(label_set), tuple(wanted), k, tuple(train), tuple(val), tuple(test), counts,
        same,
    )  # fmt: skip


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
    """What a run at this K would train, hold out and measure, in a sentence, or why it cannot
    run and what to label (the Adapt tab shows it before *Adapt* is pressed)."""
    try:
        plan = plan_run(store, label_set, k, classes=classes, seed=seed)
    except AdaptError as exc:
        return f"K={k} cannot run: {one_line(exc)}"
    words = (
        f"K={k}: {len(plan.train)} examples to train, {len(plan.val)} to validate and "
        f"{len(plan.test)} to test, held out by part"
    )
    if plan.same_parts:
        words += (
            f"; {', '.join(plan.same_parts)} {'is' if len(plan.same_parts) == 1 else 'are'} on too "
            "few parts to hold one out, so "
            f"{'its' if len(plan.same_parts) == 1 else 'their'} held-out examples come from parts "
            "training has: the figure will not say how new parts fare, and the sorter will hold "
            "this adapter's verdicts (label them on a third part to measure them)"
        )
    return words + "."


def _on_parts(n: int, parts: int) -> str:
    return f"{n} example{'s' if n != 1 else ''} on {parts} part{'s' if parts != 1 else ''}"


def _fewest(wanted: Sequence[str], parts: dict[str, int]) -> tuple[str, ...]:
    """The classes on fewer than 3 parts (a split by part needs one each for training,
    validation and test), or else those on the fewest."""
    few = tuple(c for c in wanted if parts[c] < 3)
    return few or tuple(c for c in wanted if parts[c] == min(parts[x] for x in wanted))


def _collect_hint(few: Sequence[str], counts: dict[str, int], parts: dict[str, int]) -> str:
    if not few:
        return ""
    return (
        "; to measure "
        + ", ".join(f"{c} ({_on_parts(counts[c], parts[c])})" for c in few)
        + (" on parts training never saw, label examples on at least 3 parts")
    )


def _first_split(by_part, orders, wanted, counts, k, cap):
    """The first of ``orders`` that :func:`_allocate` can split (its first refusal otherwise)."""
    first_error: AdaptError | None = None
    for order, richest_first in orders:
        try:
            return _allocate(
                {p: list(v) for p, v in by_part.items()}, order, wanted, counts, k, cap, richest_first
            )
        except AdaptError as exc:
            first_error = first_error or exc
    assert first_error is not None
    raise first_error


def _allocate(
    by_part: dict[str, list[tuple[int, str]]],
    parts: list[str],
    wanted: list[str],
    counts: dict[str, int],
    k: int,
    cap: int,
    richest_first: bool,
) -> tuple[list[tuple[int, str]], list[tuple[int, str]], list[tuple[int, str]]]:
    """One attempt at :func:`plan_run`'s split, parts taken in ``parts`` order (training takes
    the parts with most examples of its class first when ``richest_first``); consumes
    ``by_part``. Raises :class:`AdaptError` when a split is left without a class."""
    rarest_first = sorted(wanted, key=lambda c: counts[c])

    def parts_with(c: str) -> list[str]:
        return [p for p in parts if p in by_part and any(v == c for _, v in by_part[p])]

    # Training first, for every class (rarest first, so a rare class's few parts go where they
    # are needed).
    need = dict.fromkeys(wanted, k)
    train: list[tuple[int, str]] = []
    for c in rarest_first:
        candidates = parts_with(c)
        if richest_first:
            candidates.sort(key=lambda p: -sum(v == c for _, v in by_part[p]))  # stable: order breaks ties
        for p in candidates:
            if need[c] <= 0:
                break
            for sid, v in by_part.pop(p):
                if need[v] > 0:
                    train.append((sid, v))
                    need[v] -= 1
    short_train = [f"{c} ({k - need[c]})" for c in wanted if need[c] > 0]
    if short_train:
        raise AdaptError(
            f"not enough training examples on parts kept out of validation: {', '.join(short_train)}"
        )
    # Then the parts left go to validation and test in turn, per class, up to the cap; a part
    # whose classes are all at their cap is skipped so it stays free for classes still short.
    held: dict[str, list[tuple[int, str]]] = {"val": [], "test": []}
    n = {split: dict.fromkeys(wanted, 0) for split in held}
    for c in rarest_first:
        for p in parts_with(c):
            split = "val" if n["val"][c] <= n["test"][c] else "test"
            if n[split][c] >= cap:
                split = "test" if split == "val" else "val"
            if n[split][c] >= cap:
                break
            for sid, v in by_part.pop(p):
                if n[split][v] < cap:
                    held[split].append((sid, v))
                    n[split][v] += 1
    for split, what in (("val", "validation"), ("test", "the before/after test")):
        missing = [c for c in wanted if n[split][c] == 0]
        if missing:
            raise AdaptError(
                f"class {', '.join(missing)}: no part is left for {what} once training has the "
                f"parts it needs for K={k}; label examples on other parts or lower K"
            )
    return train, held["val"], held["test"]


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
        from finetune.evaluation import evaluate_examples, no_gain, plot_confusion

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
            ids = {
                split: [(sid, label) for sid, sp, label in run.samples if sp == split]
                for split in ("train", "val", "test")
            }
            # Before and after are judged on the test examples; a run queued before runs had
            # them reports on its validation examples, and says so.
            held_out = "test" if ids["test"] else "validation"
            progress({"phase": "encoding", "step": 0, "total": len(run.samples)}, force=True)
            model = self.engine.model

            def encoding(done: int, total: int) -> None:
                if done % 16 == 0 and cancelled():
                    raise Cancelled()
                progress({"phase": "encoding", "step": done, "total": total})

            items = _load_items(
                store, ids["train"] + ids["val"] + ids["test"], clips=model.cfg.tactile.frames > 1
            )
            examples = encode_examples(model, items, progress=encoding)
            parts = {sid: _part_key(sid, part) for sid, part, _ in store.labelled_samples(run.label_set)}
            for e in examples:  # the fusion's folds keep a part's examples together
                e.group = parts.get(e.key, _part_key(e.key, None))
            n_train, n_val = len(ids["train"]), len(ids["val"])
            train, val = examples[:n_train], examples[n_train : n_train + n_val]
            test = examples[n_train + n_val :] or val
            if cancelled():
                raise Cancelled()
            self._activate_current()

            def evaluating(total: int):
                def report(done: int, _n: int) -> None:
                    if done % 8 == 0 and cancelled():
                        raise Cancelled()
                    progress({"phase": "evaluating", "step": done, "total": total})

                return report

            progress({"phase": "evaluating", "step": 0, "total": len(test)}, force=True)
            before, _, _ = evaluate_examples(self.engine, test, task, classes, evaluating(len(test)))
            before["held_out"] = held_out
            store.update_run(run_id, metrics_before=before)
            if cancelled():
                raise Cancelled()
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
            # Calibrate on validation (scored as the run ended), then judge on test, the adapter
            # as chat will load it.
            self.engine.set_adapter(partial, adapter_id=f"run{run_id}")
            progress({"phase": "evaluating", "step": 0, "total": len(test)}, force=True)
            raw, truth = validation_scores(result, val, classes)
            # The heads on the frozen features, and the fusion of them with the adapted LLM,
            # fitted on validation; then the adapter is judged on test as chat will load it.
            # (A run queued before runs had a test split is judged on validation: no fusion is
            # fitted there, so that figure stays one no part of the adapter was fitted on.)
            temperature, heads = finish_adapter(
                self.engine, partial, train, val, raw, truth, task, classes,
                seed=settings.seed, fuse=bool(ids["test"]), adapter_id=f"run{run_id}",
                label_set=run.label_set, run_id=run_id,
                **({"product": hp["product"]} if hp.get("product") else {}),
            )  # fmt: skip
            after, _, _ = evaluate_examples(self.engine, test, task, classes, evaluating(len(test)))
            if cancelled():
                raise Cancelled()
            after = {
                **after,
                "held_out": held_out,
                "same_parts": list(hp.get("same_parts") or []),
                "val_n": len(val),
                "temperature": temperature,
                "product": hp.get("product"),
                "fusion": heads.weights if heads is not None else {"llm": 1.0},
                "components": heads.report if heads is not None else {},
                "train_n": len(train),
                "best_epoch": result.best_epoch,
                "epochs": len(result.history) - 1,
                "stopped": result.stopped,
                "history": result.history,
                "wall_s": round(time.perf_counter() - t0, 1),
            }
            # An adapter that reads nothing, or is no better than the model without it, says so
            # and is not offered for activation without an override.
            after["no_gain"] = no_gain(
                before, after, heads.report if heads is not None else None, len(classes)
            )
            plot_confusion(after, partial / "confusion.png", f"{run.label_set}: run {run_id}, {held_out}")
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
