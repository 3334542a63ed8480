"""The store's service API, on SQLite and on PostgreSQL."""

from __future__ import annotations

import datetime as dt

import pytest

from storage.errors import NotFound, StorageError
from storage.repository import SampleFilter
from tests.storage.conftest import png_bytes


def _sample(store, seed=0, **kw):
    kw.setdefault("part", "P1")
    return store.add_sample(rgb=png_bytes(seed), tactile=png_bytes(seed + 1000), **kw)[0]


def test_sample_with_either_modality(store) -> None:
    a, _ = store.add_sample(rgb=png_bytes(1), part="A")
    b, _ = store.add_sample(tactile=png_bytes(2), background=png_bytes(3), part="A")
    va, vb = store.get_sample(a), store.get_sample(b)
    assert va.rgb_sha and va.tactile_sha is None
    assert vb.rgb_sha is None and vb.tactile_sha and vb.background_sha
    assert store.image(vb.tactile_sha) == png_bytes(2)
    with pytest.raises(StorageError, match="needs an RGB image, a tactile image, or both"):
        store.add_sample(part="A")


def test_identical_images_stored_once_and_imports_dedupe(store) -> None:
    a, created_a = store.add_sample(rgb=png_bytes(5), tactile=png_bytes(6), source="import", part="X")
    b, created_b = store.add_sample(rgb=png_bytes(5), tactile=png_bytes(6), source="import", part="X")
    c, created_c = store.add_sample(rgb=png_bytes(5), tactile=png_bytes(6), source="upload", part="X")
    assert created_a and not created_b and a == b
    assert created_c and c != a  # live captures may repeat
    assert len(store.referenced_blobs()) == 2


def test_bad_image_is_refused_and_nothing_is_stored(store) -> None:
    with pytest.raises(StorageError, match="not an image"):
        store.add_sample(rgb=b"hello, not a png", part="A")
    with pytest.raises(StorageError, match="truncated"):
        store.add_sample(rgb=png_bytes(1)[:60], part="A")
    assert store.page_samples().total == 0
    assert store.referenced_blobs() == set()


def test_labels_are_append_only_with_history(store) -> None:
    store.create_label_set("defect", ["Normal", "Scratch", "Dent"])
    sid = _sample(store)
    assert store.set_label(sid, "defect", "Scratch", operator="ana")
    assert not store.set_label(sid, "defect", "Scratch", operator="ana")  # unchanged: no row
    assert store.set_label(sid, "defect", "Dent", operator="bob", reason="deeper than a scratch")
    assert store.set_label(sid, "defect", None, operator="bob", reason="withdrawn")
    assert store.current_labels(sid) == {}
    assert store.set_label(sid, "defect", "Normal", source="model")
    history = store.label_history(sid, "defect")
    assert [(e.value, e.operator, e.source) for e in history] == [
        ("Scratch", "ana", "operator"),
        ("Dent", "bob", "operator"),
        (None, "bob", "operator"),
        ("Normal", None, "model"),
    ]
    assert history[1].reason == "deeper than a scratch"
    assert store.current_labels(sid) == {"defect": "Normal"}


def test_unknown_labels_are_refused(store) -> None:
    store.create_label_set("defect", ["Normal", "Scratch"])
    sid = _sample(store)
    with pytest.raises(StorageError, match="unknown class 'Bubble' in label set 'defect'"):
        store.set_label(sid, "defect", "Bubble")
    with pytest.raises(NotFound, match="unknown label set 'colour'"):
        store.set_label(sid, "colour", "red")
    with pytest.raises(NotFound, match="no sample"):
        store.set_label(sid + 999, "defect", "Normal")
    assert store.label_history(sid, "defect") == []


def test_new_defect_class_is_data(store) -> None:
    store.create_label_set("defect_v2", ["Normal", "Scratch"], description="line 4")
    view = store.add_class("defect_v2", "Porosity", description="casting pores", operator="eng")
    assert view.classes == ("Normal", "Scratch", "Porosity")
    with pytest.raises(StorageError, match="already has class"):
        store.add_class("defect_v2", "Porosity")
    sid = _sample(store)
    store.set_label(sid, "defect_v2", "Porosity")
    assert store.class_counts("defect_v2") == {"Normal": 0, "Scratch": 0, "Porosity": 1}
    with pytest.raises(StorageError, match="already exists"):
        store.create_label_set("defect_v2")


def test_corrections_keep_the_model_answer_and_every_step(store) -> None:
    store.create_label_set("defect", ["Normal", "Scratch", "Dent"])
    sid = _sample(store)
    conv = store.start_conversation(sid, operator="ana")
    t = store.record_turn(
        conv,
        question="Any defect?",
        answer="Normal",
        task="defect",
        label="Normal",
        confidence=0.55,
        latency_ms=310.0,
        model_id="vitatouch-default@1",
        adapter_id="defect-3cat@2",
    )
    c1 = store.correct_turn(t, "Scratch", operator="ana", new_label="Scratch", reason="visible")
    c2 = store.correct_turn(t, "Dent", operator="bob", new_label="Dent", reason="deeper")
    assert c2 > c1
    turn = store.get_turn(t)
    assert turn.model_answer == "Normal" and turn.answer == "Dent" and turn.corrected
    assert turn.label == "Dent"
    hist = store.corrections(t)
    assert [(h.old_answer, h.new_answer, h.operator) for h in hist] == [
        ("Normal", "Scratch", "ana"),
        ("Scratch", "Dent", "bob"),
    ]
    # The corrections also labelled the sample, linked to the turn.
    events = store.label_history(sid, "defect")
    assert [(e.value, e.turn_id) for e in events] == [("Scratch", t), ("Dent", t)]
    # The same correction again by the same operator (a double click) is the one already there;
    # another operator's, or the same with a reason, is a new step.
    assert store.correct_turn(t, "Dent", operator="bob", new_label="Dent", reason="deeper") == c2
    assert store.correct_turn(t, "Dent", operator="ana", new_label="Dent", reason="deeper") > c2
    assert len(store.corrections(t)) == 3
    assert len(store.label_history(sid, "defect")) == 2  # the label was Dent already
    with pytest.raises(StorageError, match="needs the right answer"):
        store.correct_turn(t, "  ", operator="ana")
    with pytest.raises(StorageError, match="confidence"):
        store.record_turn(conv, question="q", answer="a", task="other", confidence=1.5)


def test_review_queue_disliked_first_then_least_confident(store) -> None:
    sid = _sample(store)
    conv = store.start_conversation(sid)
    turns = {
        c: store.record_turn(conv, question="q", answer="a", task="hardness", confidence=c)
        for c in (0.9, 0.2, 0.6, 0.4)
    }
    store.set_feedback(turns[0.9], liked=False)  # disliked: first despite its confidence
    store.set_feedback(turns[0.6], liked=True)  # liked: out of the queue
    store.correct_turn(turns[0.4], "b", operator="ana")  # corrected: done
    queue = store.review_queue()
    assert [q.id for q in queue] == [turns[0.9], turns[0.2]]
    assert store.review_queue(task="roughness") == []


def test_filters_and_pages(store) -> None:
    store.create_label_set("defect", ["Normal", "Scratch"])
    ids = []
    for i in range(25):
        sid = _sample(store, seed=i, part="A" if i % 2 else "B", operator="ana" if i < 10 else "bob")
        ids.append(sid)
        if i % 5 == 0:
            store.set_label(sid, "defect", "Scratch")
        elif i % 5 == 1:
            store.set_label(sid, "defect", "Normal")
    page1 = store.page_samples(per_page=10)
    page3 = store.page_samples(per_page=10, page=3)
    assert page1.total == 25 and len(page1.items) == 10 and len(page3.items) == 5
    assert page1.items[0].id == ids[-1]  # newest first
    assert store.page_samples(SampleFilter(part="A")).total == 12
    assert store.page_samples(SampleFilter(operator="ana")).total == 10
    assert store.page_samples(SampleFilter(label_set="defect")).total == 10
    scratched = store.page_samples(SampleFilter(label_set="defect", label_value="Scratch"))
    assert scratched.total == 5
    assert all(s.labels == {"defect": "Scratch"} for s in scratched.items)
    # Relabelling moves a sample between filters: the current value counts, not the history.
    store.set_label(ids[0], "defect", "Normal")
    assert store.page_samples(SampleFilter(label_set="defect", label_value="Scratch")).total == 4
    future = dt.datetime.now(dt.UTC) + dt.timedelta(hours=1)
    assert store.page_samples(SampleFilter(since=future)).total == 0
    assert store.page_samples(SampleFilter(until=future)).total == 25
    with pytest.raises(StorageError):
        store.page_samples(page=0)


def test_run_snapshot_is_immutable(store) -> None:
    store.create_label_set("defect", ["Normal", "Scratch"])
    a, b = _sample(store, 1), _sample(store, 2)
    store.set_label(a, "defect", "Normal")
    store.set_label(b, "defect", "Scratch")
    run = store.create_run(
        "defect",
        base_model="vitatouch-default@1",
        samples=[(a, "train"), (b, "val")],
        hyperparameters={"k": 5, "r": 16},
    )
    store.set_label(a, "defect", "Scratch")  # a later relabel does not rewrite history
    view = store.get_run(run, with_samples=True)
    assert view.status == "queued" and view.hyperparameters == {"k": 5, "r": 16}
    assert view.samples == ((a, "train", "Normal"), (b, "val", "Scratch"))
    c = _sample(store, 3)
    with pytest.raises(StorageError, match="has no 'defect' label"):
        store.create_run("defect", base_model="m", samples=[(c, "train")], hyperparameters={})
    store.update_run(run, status="running", progress={"step": 3, "total": 10, "loss": 0.7})
    assert store.fail_interrupted_runs() == [run]
    failed = store.get_run(run)
    assert failed.status == "failed" and "interrupted" in failed.error and failed.finished_at


def test_adapters_activate_and_roll_back(store) -> None:
    base = "vitatouch-default@1"
    assert store.active_adapter(base) is None
    a1 = store.register_adapter(name="defect-a", base_model=base, path="adapters/1", sha256="0" * 64)
    a2 = store.register_adapter(
        name="defect-b", base_model=base, path="adapters/2", sha256="1" * 64, metrics={"accuracy": 0.9}
    )
    store.activate_adapter(base, a1, operator="eng")
    store.activate_adapter(base, a2, operator="eng")
    assert store.active_adapter(base).id == a2
    store.activate_adapter(base, a1, operator="eng", reason="roll back")
    assert store.active_adapter(base).id == a1
    store.activate_adapter(base, None, operator="eng", reason="no adapter")
    assert store.active_adapter(base) is None
    assert [h[0] for h in store.activation_history(base)] == [a1, a2, a1, None]
    with pytest.raises(StorageError, match="exists"):
        store.register_adapter(name="defect-a", base_model=base, path="x", sha256="2" * 64)
    other = store.register_adapter(name="other", base_model="other@1", path="y", sha256="3" * 64)
    with pytest.raises(StorageError, match="trained on other@1"):
        store.activate_adapter(base, other)


def test_names_are_checked(store) -> None:
    with pytest.raises(StorageError, match="empty"):
        store.ensure_operator("   ")
    with pytest.raises(StorageError, match="control characters"):
        store.create_label_set("defect\x00")
    assert store.ensure_operator("ana", "engineer") == store.ensure_operator("ana")


def test_a_bad_second_image_leaves_no_orphan_file(store) -> None:
    with pytest.raises(StorageError, match="tactile image is truncated"):
        store.add_sample(rgb=png_bytes(1), tactile=png_bytes(2)[:60], part="A")
    assert list(store.blobs) == [] and store.check()["orphan_files"] == []


def test_audit_history_lists_every_change_newest_first(store) -> None:
    base = "vitatouch-default@1"
    store.create_label_set("defect", ["Normal", "Scratch"])
    sid = _sample(store, 3)
    store.set_label(sid, "defect", "Normal", operator="ana", reason="looks clean")
    store.add_class("defect", "Crack", description="hairline", operator="eng")
    conv = store.start_conversation(sid, "ana")
    turn = store.record_turn(conv, question="defect?", answer="Normal", task="defect", label="Normal")
    store.correct_turn(turn, "Scratch", operator="bob", new_label="Scratch", reason="look closer")
    run = store.create_run(
        "defect", base_model=base, samples=[(sid, "train")], hyperparameters={}, operator="eng"
    )
    a = store.register_adapter(name="defect-a", base_model=base, path="adapters/1", sha256="0" * 64)
    store.activate_adapter(base, a, operator="eng", reason="better")

    events = store.audit()
    assert events[0].action == "activation"
    by_action = {}
    for e in events:  # the newest event of each kind
        by_action.setdefault(e.action, e)
    assert set(by_action) == {"label", "new class", "correction", "adaptation", "activation"}
    assert by_action["new class"].operator == "eng" and by_action["new class"].detail == "Crack"
    assert by_action["correction"].detail == "Normal -> Scratch [Scratch]"
    assert by_action["correction"].reason == "look closer"
    # Each label and correction names the sample and its part, not a bare turn number.
    part = store.get_sample(sid).part
    assert by_action["correction"].target == f"turn {turn} of sample {sid} (part {part})"
    assert by_action["label"].target == f"sample {sid} (part {part}) / defect"
    assert by_action["adaptation"].target == f"run {run}"
    assert by_action["activation"].detail == "defect-a" and by_action["activation"].reason == "better"
    assert [e.when for e in events] == sorted((e.when for e in events), reverse=True)
    # The correction also set the sample's label: both are in the history, as two events.
    labels = [e for e in events if e.action == "label"]
    assert {e.operator for e in labels} == {"ana", "bob"}

    assert {e.operator for e in store.audit(operator="eng")} == {"eng"}
    assert len(store.audit(limit=2)) == 2
    future = dt.datetime.now(dt.UTC) + dt.timedelta(days=1)
    assert store.audit(since=future) == []
    with pytest.raises(StorageError, match="limit"):
        store.audit(limit=0)
    # Only some kinds of change: the others' tables are not read.
    some = store.audit(actions=["correction", "activation"])
    assert {e.action for e in some} == {"correction", "activation"}
    assert store.audit(actions=[]) == []
    with pytest.raises(StorageError, match="unknown audit action"):
        store.audit(actions=["labels"])
