"""Stage 3 from the store, end to end on the ``test`` preset: plan, run, reload, cancel, crash."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from finetune.jobs import (
    AdaptError,
    Runner,
    cancel,
    class_parts,
    plan_run,
    plan_words,
    recover,
    submit,
    worker_running,
)
from finetune.lora import LoraSettings
from storage.repository import Store
from vitatouch.errors import VitaTouchError
from vitatouch.inference import Engine

CLASSES = ("Normal", "Scratch", "Dent")
FAST = LoraSettings(top_layers=1, max_epochs=3, min_epochs=1, batch_size=4, lr=5e-3)


def _png(seed: int, tint: int) -> bytes:
    a = np.random.default_rng(seed).integers(0, 120, (40, 48, 3)).astype(np.uint8)
    a[..., tint % 3] += 120  # a class-dependent colour, so there is something to learn
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, "PNG")
    return buf.getvalue()


def _populate(store: Store, per_class: int = 6, parts_per_class: int = 3) -> None:
    store.create_label_set("defect", CLASSES, exist_ok=True)
    for ci, c in enumerate(CLASSES):
        for j in range(per_class):
            part = f"{c.lower()}-part{j % parts_per_class}"
            store.add_labelled_sample(
                rgb=_png(100 * ci + j, ci),
                tactile=_png(1000 + 100 * ci + j, ci),
                part=part,
                labels={"defect": c},
                operator="ana",
            )


@pytest.fixture
def store(tmp_path):
    s = Store(tmp_path / "data")
    _populate(s)
    yield s
    s.close()


def _two_halves(store: Store) -> tuple[list[tuple[int, str]], list[tuple[int, str]]]:
    """Two examples a class to train a LoRA on, two others to score it on."""
    chosen = plan_run(store, "defect", 4).train
    by = {c: [t for t in chosen if t[1] == c] for c in CLASSES}
    return [t for c in CLASSES for t in by[c][:2]], [t for c in CLASSES for t in by[c][2:]]


@pytest.fixture
def runner_factory(test_checkpoint):
    def make(store: Store) -> Runner:
        return Runner(store, test_checkpoint)

    return make


# -- planning --------------------------------------------------------------------------------


def test_plan_trains_on_all_k_of_each_class_spread_over_their_parts(store):
    """Issue 48, "K means K": every one of the K examples a class trains the adapter (no
    validation or test carve-out), drawn a part at a time so the run's cross-validation has
    parts to hold out."""
    plan = plan_run(store, "defect", 3, seed=1)
    assert plan.task == "defect" and plan.classes == CLASSES
    assert sorted(lab for _, lab in plan.train) == sorted(c for c in CLASSES for _ in range(3))
    part_of = {sid: store.get_sample(sid).part for sid, _ in plan.train}
    for c in CLASSES:  # three examples of each, on its three parts
        assert len({part_of[sid] for sid, lab in plan.train if lab == c}) == 3
    assert plan.parts == dict.fromkeys(CLASSES, 3) and plan.same_parts == ()
    assert plan_run(store, "defect", 3, seed=1) == plan  # the same seed, the same plan
    assert [split for _, split in plan.snapshot()] == ["train"] * 9
    assert len(plan_run(store, "defect", 6).train) == 18  # all six a class: K=6 needs only 6


def test_plan_refuses_a_class_nobody_labelled_unless_the_classes_are_chosen(store):
    store.add_class("defect", "Crack")  # a new class: no example yet
    with pytest.raises(AdaptError, match=r"too few: Crack \(0 examples on 0 parts: label 2 more\)"):
        plan_run(store, "defect", 2)
    plan = plan_run(store, "defect", 2, classes=["Normal", "Dent"])
    assert plan.classes == ("Normal", "Dent")
    assert {lab for _, lab in plan.train} == {"Normal", "Dent"}
    with pytest.raises(AdaptError, match="at least two classes"):
        plan_run(store, "defect", 2, classes=["Normal"])


def test_plan_names_the_one_class_that_is_short(store):
    with pytest.raises(
        AdaptError,
        match=(
            r"too few: Normal \(6 examples on 3 parts: label 1 more\), Scratch \(6 examples"
            r" on 3 parts: label 1 more\), Dent \(6 examples on 3 parts: label 1 more\); or lower K to 6$"
        ),
    ):
        plan_run(store, "defect", 7)
    for c in ("Normal", "Scratch"):
        store.add_labelled_sample(rgb=_png(7000 + 10 * len(c), 0), part=f"{c}-extra", labels={"defect": c})
    with pytest.raises(
        AdaptError,
        match=(
            r"needs 7 examples per class .*too few: Dent \(6 examples on 3 parts:"
            r" label 1 more\); or lower K to 6$"
        ),
    ):
        plan_run(store, "defect", 7)


@pytest.mark.parametrize("k", [-3, 0, True, 2.5])
def test_plan_refuses_a_k_that_is_not_a_positive_whole_number(store, k):
    with pytest.raises(AdaptError, match="K must be a whole number"):
        plan_run(store, "defect", k)


@pytest.mark.parametrize(
    ("label_set", "k", "message"),
    [
        ("nope", 2, "no label set 'nope'"),
        ("defect", 7, "needs 7 examples per class"),
        ("defect", 0, "K must be"),
        ("defect", 1, "K must be at least 2"),
        ("empty", 2, "no labelled examples"),
        (
            "one",
            2,
            r"too few: A \(1 example on 1 part: label 1 more\), B \(0 examples on 0 parts: label 2 more\)",
        ),
    ],
)
def test_plan_refuses_with_a_clear_message(store, label_set, k, message):
    store.create_label_set("empty", ["A", "B"])
    store.create_label_set("one", ["A", "B"])
    sid = store.page_samples().items[0].id
    store.set_label(sid, "one", "A", operator="ana")
    with pytest.raises(AdaptError, match=message):
        plan_run(store, label_set, k)
    with pytest.raises(AdaptError, match=message):
        submit(store, label_set, k, base_model="any")
    assert store.runs() == []  # nothing was queued


def test_a_class_on_too_few_parts_is_held_out_by_example_and_the_plan_says_so(tmp_path):
    """Six examples of a new class on two parts (as an operator collects them): no part can be
    held out and still leave it one to learn from, so its examples are held out one by one, and
    the plan, its words and the run record name the class whose figure is not one of new parts."""
    s = Store(tmp_path / "d")
    _populate(s, per_class=8, parts_per_class=8)
    s.add_class("defect", "Crack, edge")
    for j in range(6):
        s.add_labelled_sample(
            rgb=_png(9000 + j, 1), part=f"crack-part{j % 2}", labels={"defect": "Crack, edge"}
        )
    plan = plan_run(s, "defect", 4)
    assert plan.same_parts == ("Crack, edge",) and plan.parts["Crack, edge"] == 2
    assert sum(lab == "Crack, edge" for _, lab in plan.train) == 4  # all four train it
    words = plan_words(s, "defect", 4)
    assert "all 16 examples train the adapter" in words
    assert "Crack, edge is on fewer than 3 parts" in words and "sorter will hold" in words
    run_id = submit(s, "defect", 4, base_model="any")
    assert s.get_run(run_id).hyperparameters["same_parts"] == ["Crack, edge"]
    assert "cannot run" in plan_words(s, "defect", 7) and "label 1 more" in plan_words(s, "defect", 7)
    assert class_parts(s, "defect")["Crack, edge"] == (6, 2)
    s.close()


def test_each_class_on_a_single_part_still_plans(tmp_path):
    s = Store(tmp_path / "d")
    _populate(s, per_class=4, parts_per_class=1)  # each class on a single part
    plan = plan_run(s, "defect", 2)
    assert set(plan.same_parts) == set(CLASSES)
    s.close()


# -- a run -------------------------------------------------------------------------------------


def test_a_runs_heads_are_folded_by_the_parts_the_store_knows(tmp_path, runner_factory):
    s = Store(tmp_path / "d")
    _populate(s, per_class=8, parts_per_class=4)
    runner = runner_factory(s)
    # K=5 on 4 parts: a part gives two examples, so folding by part differs from by example
    run_id = submit(s, "defect", 5, base_model=runner.base_model, operator="ana", settings=FAST)
    runner.execute(run_id)
    components = s.get_run(run_id).metrics_after["components"]
    assert {m["cv_by"] for c, m in components.items() if "cv_by" in m} == {"part"}
    s.close()


def test_run_end_to_end_then_reload_gives_the_same_logits(store, runner_factory, test_checkpoint):
    runner = runner_factory(store)
    run_id = submit(store, "defect", 2, base_model=runner.base_model, operator="ana", settings=FAST)
    seen = []
    out = runner.execute(run_id, on_progress=seen.append)
    phases = {p["phase"] for p in seen}
    assert {"encoding", "evaluating", "preparing", "training", "validating"} <= phases
    evaluating = [p["step"] for p in seen if p["phase"] == "evaluating"]
    assert max(evaluating) > 0  # it moves while the held-out examples are asked
    run = store.get_run(run_id, with_samples=True)
    assert run.status == "succeeded" and run.adapter_id == out["adapter_id"]
    assert run.metrics_before["n"] == run.metrics_after["n"] > 0
    assert set(run.metrics_after["per_class_recall"]) == set(CLASSES)
    assert len(run.samples) == len(plan_run(store, "defect", 2).snapshot())
    adapter = store.get_adapter(out["adapter_id"])
    folder = store.data_dir / adapter.path
    assert (folder / "adapter_model.safetensors").is_file() and (folder / "confusion.png").is_file()
    # Portable: no path of this machine in the PEFT config, no hub model card.
    peft_cfg = json.loads((folder / "adapter_config.json").read_text())
    assert peft_cfg["base_model_name_or_path"].startswith("vitatouch:")
    assert not (folder / "README.md").exists()
    info = json.loads((folder / "vitatouch_task.json").read_text())
    assert info["task"] == "defect" and info["classes"] == list(CLASSES)
    # The run says what each component measured out of fold and the weight it was given.
    after = run.metrics_after
    assert after["held_out"] == "cross-validated" and after["train_n"] == after["n"] == 6
    heads = {"vision", "tactile", "tactile_raw", "tactile_frame", "shared", "shared_vision", "shared_tactile"}
    assert {*heads, "llm"} <= set(after["components"])
    assert after["components"]["selection"]["rule"] in ("stack", "best")  # how they were weighed
    for name, measured in after["components"].items():
        if name not in ("fused", "selection"):
            assert 0 <= measured["cv_accuracy"] <= 1 and measured["weight"] == after["fusion"][name]
    # K=2 puts each class's examples on two parts: too few to fold by, so over examples.
    assert {after["components"][h]["cv_by"] for h in heads} == {"example"}
    assert after["cv_folds"] == 2 and len(after["fold_history"]) == 2
    assert info["fusion"]["weights"] == after["fusion"]
    assert any(w > 0 for c, w in after["fusion"].items() if c != "llm"), after["components"]
    # What the run's examples look like is kept, so their sensor and product become familiar;
    # the run says how many of them the model found familiar before.
    assert (folder / "familiarity.safetensors").is_file()
    assert set(info["familiarity"]["references"]) == {"vision", "tactile"}
    assert run.metrics_before["familiar"] is None or 0 <= run.metrics_before["familiar"] <= 1
    # Nothing is active until someone activates it.
    assert store.active_adapter(runner.base_model) is None
    # The adapter as chat loads it (hash-checked, swapped in) gives the same class scores as a
    # fresh engine that loads it from disk.
    eng = runner.engine
    eng.set_adapter(folder, adapter_id=adapter.name, sha256=adapter.sha256)
    img = np.asarray(Image.open(io.BytesIO(_png(7, 1))))
    q = "Does this part have a defect?"
    swapped = eng.score(eng.encode(img, img), q, list(CLASSES), task="defect", exact=True)
    fresh = Engine.load(test_checkpoint, folder)
    assert fresh.adapter_familiarity is not None and set(fresh.adapter_familiarity.references) == {
        "vision",
        "tactile",
    }
    loaded = fresh.score(fresh.encode(img, img), q, list(CLASSES), task="defect", exact=True)
    assert torch.allclose(swapped, loaded, atol=1e-5)
    # And the fused closed-set answer (heads and LLM) is the same after a reload.
    p_swapped, _ = eng.class_scores(eng.encode(img, img), "defect", q, list(CLASSES))
    p_loaded, _ = fresh.class_scores(fresh.encode(img, img), "defect", q, list(CLASSES))
    assert torch.allclose(p_swapped, p_loaded, atol=1e-5)
    base = fresh.score(fresh.encode(img, img), q, list(CLASSES), task="hardness", exact=True)
    assert not torch.allclose(base, loaded)  # the adapter changed the defect answers only
    # A tampered adapter is refused.
    with open(folder / "vitatouch_task.json", "a") as f:
        f.write(" ")
    with pytest.raises(VitaTouchError, match="recorded hash"):
        eng.set_adapter(folder, sha256=adapter.sha256)


def test_split_forward_equals_the_full_model(test_model):
    """Training runs the frozen bottom once and the adapted top per step: together they must be
    exactly the LLM's own forward pass over the same right-padded batch."""
    from finetune.lora import _decoder, _lm_head, _pad, _run_layers

    llm = test_model.llm
    dec = _decoder(llm)
    torch.manual_seed(0)
    rows = [torch.randn(9, dec.config.hidden_size), torch.randn(6, dec.config.hidden_size)]
    x = _pad(rows)
    with torch.no_grad():
        full = llm(inputs_embeds=x).logits
        mid = _run_layers(dec, dec.layers[:1], x)
        split = _lm_head(llm)(dec.norm(_run_layers(dec, dec.layers[1:], mid)))
    assert torch.allclose(full[0], split[0], atol=1e-5)
    assert torch.allclose(full[1, :6], split[1, :6], atol=1e-5)  # the padding changes nothing
    with torch.no_grad():
        alone = llm(inputs_embeds=rows[1][None]).logits[0]
    assert torch.allclose(alone, split[1, :6], atol=1e-5)  # ... and equals the row on its own


def test_the_shared_chat_start_is_run_once_with_the_same_result(test_model):
    """The bottom pass runs the system text every chat starts with once and reuses its cache:
    each sequence's output must equal that of running it whole."""
    from finetune.lora import (
        Example,
        _decoder,
        _pad,
        _run_bottom,
        _run_layers,
        _run_shared_start,
        _shared_head,
        build_sequences,
        chat_head_length,
    )

    d = test_model.llm.get_input_embeddings().embedding_dim
    torch.manual_seed(1)
    exs = [
        Example(i, lab, torch.randn(n, d) * 0.1, torch.zeros(8), ("vision",))
        for i, (lab, n) in enumerate([("Normal", 4), ("Scratch, edge", 8), ("Dent", 8)])
    ]
    seqs = build_sequences(
        test_model, exs, "defect", ["Normal", "Scratch, edge", "Dent"], held_out=False, seed=0
    )
    head = chat_head_length(test_model)
    assert head > 0 and _shared_head(seqs, head) == head
    dec = _decoder(test_model.llm)
    with torch.no_grad():
        shared = _run_bottom(dec, dec.layers[:1], seqs, head)
        for s, got in zip(seqs, shared, strict=True):
            whole = _run_layers(dec, dec.layers[:1], s.embeds[None])[0]
            assert got.shape == whole.shape and torch.allclose(got, whole, atol=1e-5)
    # The top layers do the same in training (their cache slots are not the first), with the
    # gradient reaching the shared start.
    top = dec.layers[1:]
    start = shared[0][:head].clone().requires_grad_(True)
    _, rest = _run_shared_start(dec, top, start, _pad([h[head:] for h in shared]))
    for h, got in zip(shared, rest, strict=True):
        whole = _run_layers(dec, top, h[None].detach())[0][head:]
        assert torch.allclose(got[: whole.shape[0]], whole, atol=1e-5)
    rest.sum().backward()
    assert start.grad is not None and float(start.grad.abs().sum()) > 0
    # Sequences that do not share their start are run whole.
    seqs[1].embeds = seqs[1].embeds.clone()
    seqs[1].embeds[0] += 1.0
    assert _shared_head(seqs, head) == 0


def test_training_targets_are_the_label_tokens_shifted_by_one(test_model):
    from finetune.lora import Example, build_sequences

    d = test_model.llm.get_input_embeddings().embedding_dim
    ex = Example(1, "Scratch, edge", torch.zeros(5, d), torch.zeros(8), ("vision",))
    (seq,) = build_sequences(test_model, [ex], "defect", ["Normal", "Scratch, edge"], held_out=False, seed=0)
    where = (seq.targets != -100).nonzero().flatten()
    tok = test_model.tokenizer
    # the label, its end of turn (and the template's newline after it, as stage 2 trains it)
    assert tok.decode(seq.targets[where]).rstrip("\n") == "Scratch, edge<|im_end|>"
    # Each target sits one position before its token: the embedding there is the token's own.
    emb = test_model.llm.get_input_embeddings()
    for pos in where[:-1].tolist():
        assert torch.allclose(seq.embeds[pos + 1], emb(seq.targets[pos]))


def test_a_stored_sample_is_read_back_with_its_background_only_beside_touch(tmp_path):
    from finetune.jobs import sample_images

    s = Store(tmp_path / "data")
    try:
        both, _ = s.add_sample(rgb=_png(1, 0), tactile=_png(2, 1), background=_png(3, 2), part="p")
        rgb, tac, bg = sample_images(s, both)
        assert rgb.shape == tac.shape == bg.shape == (40, 48, 3)
        assert np.array_equal(bg, np.asarray(Image.open(io.BytesIO(_png(3, 2)))))
        vision_only, _ = s.add_sample(rgb=_png(4, 0), part="q")
        rgb, tac, bg = sample_images(s, vision_only)
        assert rgb.shape == (40, 48, 3) and tac is None and bg is None
    finally:
        s.close()


def test_recover_removes_half_written_and_unregistered_folders_only(store):
    from finetune.jobs import adapters_dir

    root = adapters_dir(store.data_dir)
    (root / ".partial-run3-123").mkdir()
    (root / "run9-defect").mkdir()  # moved in, never registered (killed before the commit)
    (root / "run2-defect").mkdir()
    store.register_adapter(name="run2-defect", base_model="m", path="adapters/run2-defect", sha256="0" * 64)
    report = recover(store)
    assert sorted(report["removed"]) == [".partial-run3-123", "run9-defect"]
    assert [p.name for p in root.iterdir() if p.is_dir()] == ["run2-defect"]


def test_cancel_and_kill_leave_the_store_consistent(store, runner_factory):
    runner = runner_factory(store)
    # A cancelled queued run never starts.
    rid = submit(store, "defect", 2, base_model=runner.base_model, settings=FAST)
    cancel(store, rid)
    assert store.get_run(rid).status == "cancelled"
    with pytest.raises(AdaptError, match="not queued"):
        runner.execute(rid)
    # Cancelled while running: stops at the next step, no adapter, previous one still active.
    first = runner.execute(submit(store, "defect", 2, base_model=runner.base_model, settings=FAST))
    store.activate_adapter(runner.base_model, first["adapter_id"], operator="ana")
    rid = submit(store, "defect", 2, base_model=runner.base_model, settings=FAST)

    def cancel_when_training(info):
        if info["phase"] == "training":
            store.update_run(rid, status="cancelled")

    with pytest.raises(AdaptError, match="cancelled"):
        runner.execute(rid, on_progress=cancel_when_training)
    assert store.get_run(rid).status == "cancelled" and store.get_run(rid).adapter_id is None
    assert store.active_adapter(runner.base_model).id == first["adapter_id"]
    assert sorted(p.name for p in (store.data_dir / "adapters").iterdir() if p.is_dir()) == [
        Path(store.get_adapter(first["adapter_id"]).path).name
    ]


@pytest.mark.slow
def test_killed_worker_leaves_no_adapter_and_the_run_fails_at_the_next_start(
    store, runner_factory, test_checkpoint
):
    runner = runner_factory(store)
    first = runner.execute(submit(store, "defect", 2, base_model=runner.base_model, settings=FAST))
    store.activate_adapter(runner.base_model, first["adapter_id"], operator="ana")
    slow = LoraSettings(
        top_layers=1, max_epochs=500, min_epochs=500, max_steps=100_000, batch_size=1, lr=1e-4
    )
    rid = submit(store, "defect", 2, base_model=runner.base_model, settings=slow)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "finetune.worker",
            "--data-dir",
            str(store.data_dir),
            "--checkpoint",
            str(test_checkpoint),
            "--once",
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            run = store.get_run(rid)
            if run.status == "running" and run.progress.get("phase") == "training":
                break
            assert proc.poll() is None, proc.stdout.read().decode()
            time.sleep(0.2)
        else:
            pytest.fail(f"the worker never started training: {run.status} {run.progress}")
        assert worker_running(store.data_dir)
        partial = [p for p in (store.data_dir / "adapters").iterdir() if p.name.startswith(".partial-")]
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert store.get_run(rid).status == "running"  # as the dead worker left it
    assert not worker_running(store.data_dir)  # the kernel released its lock
    report = recover(store)  # what the next worker does first
    assert report["failed_runs"] == [rid]
    run = store.get_run(rid)
    assert run.status == "failed" and "interrupted" in run.error and run.adapter_id is None
    assert store.active_adapter(runner.base_model).id == first["adapter_id"]
    assert not any(p.exists() for p in partial)
    assert store.check()["integrity_check"] == "ok"


def test_a_run_that_fails_is_marked_failed_with_the_reason(store, runner_factory):
    runner = runner_factory(store)
    rid = submit(store, "defect", 2, base_model=runner.base_model, settings=FAST)
    sid = store.get_run(rid, with_samples=True).samples[0][0]
    sha = store.get_sample(sid).rgb_sha
    path = next(p for p in (store.data_dir / "blobs").rglob("*") if p.is_file() and p.name in sha)
    path.write_bytes(b"not the image any more")
    with pytest.raises(AdaptError, match=f"run {rid} failed: "):
        runner.execute(rid)
    run = store.get_run(rid)
    assert run.status == "failed" and run.error and "\n" not in run.error
    assert not [p for p in (store.data_dir / "adapters").iterdir() if p.is_dir()]


@pytest.mark.slow
def test_the_background_worker_takes_queued_runs_and_exits_when_idle(store, test_checkpoint):
    from finetune.jobs import spawn_worker

    base = Engine.load(test_checkpoint).meta["id"]
    ids = [submit(store, "defect", k, base_model=base, settings=FAST) for k in (2, 3)]
    env_path = str(Path(__file__).resolve().parents[2])
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = env_path
    try:
        proc = spawn_worker(store.data_dir, checkpoint=test_checkpoint, idle_exit_s=1)
    finally:
        if old is None:
            os.environ.pop("PYTHONPATH")
        else:
            os.environ["PYTHONPATH"] = old
    assert proc is not None
    assert proc.wait(timeout=240) == 0, (store.data_dir / "logs" / "worker.log").read_text()
    for rid in ids:  # one at a time, oldest first, both done
        assert store.get_run(rid).status == "succeeded"
    first, second = (store.get_run(i) for i in ids)
    assert first.finished_at <= second.started_at
    assert second.progress["phase"] == "done"


def test_stations_sharing_a_database_keep_to_their_own_runs(store):
    """Runs name the station that queued them: a worker takes only its station's, and a
    worker's start fails only its station's interrupted runs."""
    from finetune.jobs import station_of

    mine = submit(store, "defect", 2, base_model="m")
    theirs = submit(store, "defect", 3, base_model="m")
    with store.session() as s:  # as the other station queued it
        from storage.models import AdaptationRun

        run = s.get(AdaptationRun, theirs)
        run.hyperparameters = {**run.hyperparameters, "station": "other-host:/srv/data"}
    here = station_of(store.data_dir)
    assert store.get_run(mine).hyperparameters["station"] == here
    assert store.next_queued_run(station=here).id == mine
    assert store.claim_run(mine, 1) and store.claim_run(theirs, 2)
    assert store.next_queued_run(station=here) is None
    assert recover(store)["failed_runs"] == [mine]
    assert store.get_run(theirs).status == "running"


def test_a_run_whose_checkpoint_is_another_model_fails_and_the_queue_goes_on(store, test_checkpoint):
    from finetune.jobs import serve

    wrong = submit(store, "defect", 2, base_model="a-model-that-is-not-there", checkpoint=test_checkpoint)
    serve(store.data_dir, checkpoint=test_checkpoint, once=True)
    run = store.get_run(wrong)
    assert run.status == "failed" and "adapts a-model-that-is-not-there, but" in run.error


def test_cancel_racing_the_end_of_the_run_says_so_in_one_line(store, monkeypatch):
    """The operator presses Cancel as the run finishes: the status read says running, the
    change then finds it failed; the answer is the run's state, not a storage error."""
    rid = submit(store, "defect", 2, base_model="m")
    store.claim_run(rid, 1)
    stale = store.get_run(rid)  # running, as the operator's click read it
    store.update_run(rid, status="failed", error="boom")  # the worker got there first
    real, calls = store.get_run, []

    def get_run(i, **kw):
        calls.append(i)
        return stale if len(calls) == 1 else real(i, **kw)

    monkeypatch.setattr(store, "get_run", get_run)
    with pytest.raises(AdaptError, match=f"^run {rid} is failed; only a queued or running run"):
        cancel(store, rid)


def test_the_saved_adapter_holds_the_best_epochs_weights(store, test_checkpoint, tmp_path, monkeypatch):
    """What training kept as its best (the weights validation chose) is what the folder holds,
    tensor for tensor: a reload cannot be compared only with another reload."""
    from safetensors.torch import load_file

    from finetune.jobs import _load_items
    from finetune.lora import encode_examples, train_lora

    engine = Engine.load(test_checkpoint, default_adapter=False)
    train_ids, val_ids = _two_halves(store)
    train = encode_examples(engine.model, _load_items(store, train_ids))
    val = encode_examples(engine.model, _load_items(store, val_ids))
    slow = LoraSettings(top_layers=1, max_epochs=4, min_epochs=4, batch_size=2, lr=5e-3)
    llm = engine.model.llm
    modules = [type(m) for m in llm.modules()]
    ids = torch.tensor([[1, 2, 3, 4]])
    logits = llm(ids).logits
    import copy

    real_deepcopy = copy.deepcopy

    def no_llm_copies(obj, *a, **kw):
        assert not isinstance(obj, torch.nn.Module), "train_lora copied the LLM"
        return real_deepcopy(obj, *a, **kw)

    monkeypatch.setattr(copy, "deepcopy", no_llm_copies)
    result = train_lora(engine.model, train, val, "defect", CLASSES, tmp_path / "a", slow)
    saved = load_file(tmp_path / "a" / "adapter_model.safetensors")
    assert result.state and set(saved) == set(result.state)
    assert all(torch.equal(saved[k], result.state[k]) for k in saved)
    assert any(v.abs().sum() > 0 for k, v in saved.items() if "lora_B" in k)  # it learnt something
    # LoRA was put into the LLM itself (no copy of it held) and taken out again: the same
    # modules, in eval mode, nothing trainable, the same logits.
    assert engine.model.llm is llm and [type(m) for m in llm.modules()] == modules
    assert not llm.training and not any(p.requires_grad for p in llm.parameters())
    assert torch.equal(llm(ids).logits, logits)


def test_a_cancelled_training_leaves_the_llm_as_it_was(store, test_checkpoint, tmp_path):
    from finetune.jobs import _load_items
    from finetune.lora import Cancelled, encode_examples, train_lora

    engine = Engine.load(test_checkpoint, default_adapter=False)
    plan = plan_run(store, "defect", 2)
    train = encode_examples(engine.model, _load_items(store, plan.train))
    llm = engine.model.llm
    modules = [type(m) for m in llm.modules()]
    steps = []
    with pytest.raises(Cancelled):
        train_lora(
            engine.model,
            train,
            train,
            "defect",
            CLASSES,
            tmp_path / "a",
            LoraSettings(top_layers=1, batch_size=2),
            on_step=steps.append,
            should_stop=lambda: any(s["phase"] == "training" for s in steps),
        )
    assert [type(m) for m in llm.modules()] == modules and not llm.training
    assert not (tmp_path / "a").exists()


@pytest.mark.parametrize("seed", range(6))
def test_plan_spreads_k_over_every_part_when_parts_are_few_and_uneven(tmp_path, seed):
    """Each class on three parts of 3, 1 and 1 examples, K=3: whatever the seed's shuffle, the
    three come one from each part (not all three from the big one), so the cross-validation can
    hold parts out."""
    s = Store(tmp_path / "d")
    s.create_label_set("defect", ["Normal", "Dent"])
    n_images = 0
    for c in ("Normal", "Dent"):
        for part, n in (("big", 3), ("a", 1), ("b", 1)):
            for _ in range(n):
                n_images += 1
                s.add_labelled_sample(rgb=_png(9000 + n_images, 0), part=f"{c}-{part}", labels={"defect": c})
    plan = plan_run(s, "defect", 3, seed=seed)
    assert len(plan.train) == 6 and plan.parts == {"Normal": 3, "Dent": 3} and plan.same_parts == ()
    s.close()


def test_a_station_keeps_its_id_in_its_data_dir(tmp_path):
    from finetune.jobs import station_of

    a, b = tmp_path / "a", tmp_path / "b"
    assert station_of(a) == station_of(a) != station_of(b)
    moved = tmp_path / "remounted"
    a.rename(moved)  # the same volume at another path (a recreated container): the same station
    assert station_of(moved) == (moved / "station-id").read_text().strip()
    assert station_of(moved) != station_of(b)


class _Proc:
    def __init__(self, rc):
        self.rc = rc

    def poll(self):
        return self.rc


def test_following_a_run_gives_up_when_started_workers_never_take_it(store, monkeypatch):
    from finetune import jobs

    rid = submit(store, "defect", 2, base_model="m")
    started = []
    monkeypatch.setattr(jobs, "spawn_worker", lambda *a, **kw: started.append(1) or _Proc(1))
    with pytest.raises(AdaptError, match=rf"run {rid} is still queued: 3 workers .*/logs/worker.log"):
        jobs.follow_run(store, rid, poll_s=0.01)
    assert len(started) == 3 and store.get_run(rid).status == "queued"


def test_the_same_run_asked_twice_is_queued_once(store):
    from finetune.jobs import AdaptError

    first = submit(store, "defect", 2, base_model="m", operator="ana", settings=FAST)
    with pytest.raises(
        AdaptError, match=f"run {first} \\(defect, K=2, the same classes\\) is already queued"
    ):
        submit(store, "defect", 2, base_model="m", operator="bob", settings=FAST)
    # Another K, other classes or another base model is another run.
    other_k = submit(store, "defect", 3, base_model="m", settings=FAST)
    fewer = submit(store, "defect", 2, base_model="m", settings=FAST, classes=["Normal", "Dent"])
    other_model = submit(store, "defect", 2, base_model="n", settings=FAST)
    assert len({first, other_k, fewer, other_model}) == 4
    # Once cancelled (or finished), it may be asked for again.
    cancel(store, first)
    assert submit(store, "defect", 2, base_model="m", settings=FAST) > other_model


@pytest.mark.parametrize(
    "relabel",
    [
        None,  # first tokens differ: the first token decides, as the engine scores it
        {"Normal": "Normal", "Scratch": "Scratch, centre", "Dent": "Scratch, edge"},  # shared start
    ],
)
def test_validation_scores_are_the_engines_with_the_adapter_on(store, test_checkpoint, tmp_path, relabel):
    """Training scores its validation examples from the frozen bottom it kept (no second pass
    through the LLM): the scores must be those the engine gives the same question with the
    saved adapter on, whole answers included where the candidates start alike."""
    import dataclasses

    from finetune.jobs import _load_items
    from finetune.lora import encode_examples, train_lora

    engine = Engine.load(test_checkpoint, default_adapter=False)
    train_ids, val_ids = _two_halves(store)
    train = encode_examples(engine.model, _load_items(store, train_ids))
    val = encode_examples(engine.model, _load_items(store, val_ids))
    classes = list(CLASSES)
    if relabel:
        train = [dataclasses.replace(e, label=relabel[e.label]) for e in train]
        val = [dataclasses.replace(e, label=relabel[e.label]) for e in val]
        classes = [relabel[c] for c in CLASSES]
    settings = LoraSettings(top_layers=1, max_epochs=2, min_epochs=2, batch_size=2, lr=5e-3)
    result = train_lora(engine.model, train, val, "defect", classes, tmp_path / "a", settings)
    assert len(result.val_scores) == len(val) == len(result.val_questions)
    engine.set_adapter(tmp_path / "a", adapter_id="a")
    for ex, q, got in zip(val, result.val_questions, result.val_scores, strict=True):
        ctx = engine.context(ex.prefix, ex.modalities, ex.embedding, task="defect")
        want = engine.score(ctx, q, classes, task="defect")
        assert got.shape == want.shape and torch.allclose(got, want, atol=1e-4), (got, want)
