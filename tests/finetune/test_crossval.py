"""Cross-validation over parts (issue 48, "K means K"): every example trains the adapter, and
every figure comes from models that never saw the part they score."""

from __future__ import annotations

import copy
import json

import pytest

from finetune import crossval
from finetune.jobs import _load_items, plan_run
from finetune.lora import LoraSettings, encode_examples
from storage.repository import Store
from tests.finetune.test_adapt import CLASSES, _populate
from vitatouch.inference import Engine

FAST = LoraSettings(top_layers=1, max_epochs=2, min_epochs=1, batch_size=4, lr=5e-3)


@pytest.fixture
def examples(tmp_path, test_checkpoint):
    store = Store(tmp_path / "d")
    _populate(store, per_class=6, parts_per_class=3)
    engine = Engine.load(test_checkpoint, default_adapter=False)
    plan = plan_run(store, "defect", 6)
    found = encode_examples(engine.model, _load_items(store, plan.train))
    part = {sid: store.get_sample(sid).part for sid, _ in plan.train}
    for e in found:
        e.group = part[e.key]
    store.close()
    return engine, found


def test_each_fold_trains_without_the_parts_it_scores_and_the_final_on_all(examples, tmp_path, monkeypatch):
    engine, found = examples
    real, calls = crossval.train_lora, []

    def spy(model, train, val, *a, **kw):
        calls.append(([e.key for e in train], [e.key for e in val], kw.get("early_stop")))
        return real(model, train, val, *a, **kw)

    monkeypatch.setattr(crossval, "train_lora", spy)
    steps = []
    clean = copy.deepcopy(engine.model.llm)
    done = crossval.adapt(
        engine, clean, found, "defect", CLASSES, tmp_path / "a", FAST, adapter_id="a", on_step=steps.append
    )
    part = {e.key: e.group for e in found}
    *fold_calls, final = calls
    assert len(fold_calls) == done.folds == crossval.LLM_FOLDS and done.by == "part"
    held = [k for _, val, _ in fold_calls for k in val]
    assert sorted(held) == sorted(part)  # every example held out exactly once
    for train, val, early in fold_calls:
        assert not {part[k] for k in train} & {part[k] for k in val}  # no part on both sides
        assert early is False  # the held-out part chose no weights
    assert sorted(final[0]) == sorted(part) and final[1] == [] and final[2] is False
    assert {s["fold"] for s in steps} == {1, 2, 3, 4} and {s["folds"] for s in steps} == {4}
    # The scratch folders of the folds are gone; the adapter is written and on the engine.
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith("a.")]
    assert (tmp_path / "a" / "vitatouch_task.json").exists() and engine.adapter_id == "a"
    assert done.fused.shape == (len(found), len(CLASSES)) and len(done.llm_scores) == len(found)
    report = done.heads.report
    assert report["llm"]["cv_folds"] == 3 and "cv_accuracy" in report["fused"]
    assert len(done.predictions(CLASSES)) == len(found)
    # Nothing was held out of the final run: its history has no validation loss, said as None
    # (a NaN would be refused by PostgreSQL's JSON when the run's metrics are stored).
    assert all(h["val_loss"] is None for h in done.result.history)
    json.dumps(done.result.history, allow_nan=False)


def test_a_class_folded_over_its_examples_counts_its_parts_not_its_examples(examples):
    """The fusion's report counts physical parts (no_gain judges noise by it): a class on too
    few parts is folded over its examples, each a group, but those are not parts."""
    import numpy as np
    import torch

    from finetune.heads import fit_fusion_cv, folds

    _, found = examples
    for e in found:  # as Runner.execute sets them for a class on too few parts
        e.part, e.group = e.group, f"{e.group}#{e.key}"
    y = np.array([CLASSES.index(e.label) for e in found])
    outer, _ = folds(y, [e.group for e in found], 0, max_folds=3)
    scores = [torch.zeros(len(CLASSES)) for _ in found]
    heads, _ = fit_fusion_cv(found, CLASSES, scores, outer)
    assert heads.report["selection"]["parts"] == len({e.part for e in found}) == 9


def test_too_few_examples_to_hold_one_out_is_refused(examples, tmp_path):
    from vitatouch.errors import VitaTouchError

    engine, found = examples
    one_each = [next(e for e in found if e.label == c) for c in CLASSES]
    with pytest.raises(VitaTouchError, match="cross-validation needs at least 2 of each"):
        crossval.adapt(
            engine, engine.model.llm, one_each, "defect", CLASSES, tmp_path / "a", FAST, adapter_id="a"
        )
