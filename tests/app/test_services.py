"""The station's services as the UI handlers call them: inspect, ask, correct, label, roles."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from app.security import Access, AccessDenied
from app.services import QUICK_QUESTIONS, Station
from tests.app.helpers import png as _png
from tests.app.helpers import run_adapter, sim_pair, tiny_adapter
from vitatouch.errors import VitaTouchError


def test_inspect_ask_correct_and_feedback(station, tmp_path):
    ins = station.start("ana", _png(tmp_path / "r.png", 1), _png(tmp_path / "t.png", 2), part="P-7")
    sample = station.store.get_sample(ins.sample_id)
    assert sample.part == "P-7" and sample.rgb_sha and sample.tactile_sha and sample.operator == "ana"
    ans, turn = station.ask("ana", ins, "Is this object hard or soft?")
    assert ans.task == "hardness" and ans.label in ("Hard", "Soft") and 0 <= ans.confidence <= 1
    stored = station.store.get_turn(turn)
    # The model's full revision (weights and meta.json), under the weights' id.
    assert stored.label == ans.label and stored.model_id == station.engine.revision
    assert stored.model_id.startswith(station.base_model + ".m")
    # A follow-up keeps the context (the history goes to the engine).
    pieces = list(station.stream("ana", ins, "Describe the material and surface properties in five words."))
    final_answer, final_turn = pieces[-1]
    assert len(ins.history) == 2 and final_answer.task == "material"
    other = "Soft" if ans.label == "Hard" else "Hard"
    cid = station.correct("ana", turn, other, new_label=other, reason="pressed it")
    assert station.store.corrections(turn)[0].id == cid
    assert station.store.current_labels(ins.sample_id)["hardness"] == other
    with pytest.raises(VitaTouchError, match="not a class"):
        station.correct("ana", turn, "Squishy", new_label="Squishy")
    station.feedback("ana", final_turn, False)
    assert station.store.review_queue()[0].id == final_turn  # disliked first


def test_roles_are_enforced_on_the_server(station, tmp_path):
    assert station.access.login("ana", "op-pass") and not station.access.login("ana", "wrong")
    assert not station.access.login("mallory", "op-pass")
    with pytest.raises(AccessDenied, match="may not adapt"):
        station.adapt("ana", "defect", 5)
    with pytest.raises(AccessDenied, match="may not activate"):
        station.activate("ana", None)
    with pytest.raises(AccessDenied, match="please log in"):
        station.start(None, _png(tmp_path / "r.png", 1), None)
    station.activate("eve", None)  # an engineer may
    assert station.store.runs() == []


@pytest.mark.parametrize(
    ("content", "message"),
    [(b"", "empty"), (b"not an image at all", "not an image"), (None, "upload an RGB image")],
)
def test_bad_uploads_give_one_line_and_store_nothing(station, tmp_path, content, message):
    path = None
    if content is not None:
        path = tmp_path / "bad.png"
        path.write_bytes(content)
    with pytest.raises(VitaTouchError, match=message) as info:
        station.start("ana", str(path) if path else None, None)
    assert "\n" not in str(info.value)
    assert station.store.page_samples().total == 0


def test_auth_file_errors_are_one_line(tmp_path):
    bad = tmp_path / "u.json"
    bad.write_text(
        json.dumps({"users": [{"name": "x", "role": "boss", "password_hash": "pbkdf2_sha256$1$00$00"}]})
    )
    with pytest.raises(VitaTouchError, match="unknown role 'boss'"):
        Access(bad)
    bad.write_text(json.dumps({"users": [{"name": "x", "role": "operator", "password_hash": "plain"}]}))
    with pytest.raises(VitaTouchError, match="pbkdf2"):
        Access(bad)
    with pytest.raises(VitaTouchError, match="unreadable"):
        Access(tmp_path / "missing.json")


def test_labels_classes_and_verdict_without_a_defect_adapter(station, tmp_path):
    ins = station.start("ana", _png(tmp_path / "r.png", 3), _png(tmp_path / "t.png", 4))
    station.add_class("ana", "defect", "Crack, edge", "a fissure at the rim")
    assert "Crack, edge" in station.store.label_set("defect").classes
    station.set_label("ana", ins.sample_id, "defect", "Crack, edge", reason="seen under the lamp")
    hist = station.store.label_history(ins.sample_id, "defect")
    assert hist[-1].value == "Crack, edge" and hist[-1].operator == "ana"
    v = station.verdict("ana", ins)
    assert v["verdict"] is None and "no defect adapter" in v["why"]
    # Both changes are in the audit history, which an operator may read and a stranger may not.
    events = station.audit("ana")
    assert [(e.action, e.operator) for e in events[:2]] == [("label", "ana"), ("new class", "ana")]
    assert events[0].reason == "seen under the lamp"
    with pytest.raises(AccessDenied, match="please log in"):
        station.audit(None)


def test_activate_roll_back_and_the_verdict(station, tmp_path, tiny_data):
    a = tiny_adapter(station, "a", 1, metrics={"accuracy": 0.95, "n": 100})
    b = tiny_adapter(station, "b", 2)
    with pytest.raises(VitaTouchError, match="nothing to roll back to"):
        station.roll_back("eve")
    assert station.activate("eve", a) == "a" and station.activate("eve", b) == "b"
    assert station.roll_back("eve") == "a"  # back to the one before
    with pytest.raises(VitaTouchError, match="nothing to roll back to"):
        station.roll_back("eve")  # ... and not to and fro
    assert station.engine.adapter_id == "a" and station.store.active_adapter(station.base_model).id == a
    # A tampered adapter is refused and the active one stays.
    (station.data_dir / "adapters" / "b" / "vitatouch_task.json").write_text("{}")
    with pytest.raises(VitaTouchError, match="recorded hash"):
        station.activate("eve", b)
    assert station.store.active_adapter(station.base_model).id == a and station.engine.adapter_id == "a"
    # The verdict decides on P(defect) = 1 - P(Normal), holding parts near 50% (a pair like
    # those the model learnt from: an unfamiliar one is held whatever, tests/app/test_honest_station.py).
    rgb, tac, bg = sim_pair(tiny_data, 0)
    ins = station.start("ana", rgb, tac, background_path=bg)
    v = station.verdict("ana", ins)
    assert v["verdict"] in ("defect", "normal", "uncertain") and 0.5 <= v["confidence"] <= 1
    expected = {
        "defect": "reject bin",
        "normal": "pass to the next station",
        "uncertain": "hold for manual inspection",
    }
    assert v["sort"] == expected[v["verdict"]] and "why" not in v
    assert v["adapter_measured"] == {
        "accuracy": 0.95, "n": 100, "accuracy_before": None, "held_out": None, "product": None,
        "same_parts": [],
    }  # fmt: skip
    # The chat's defect answer, after other questions, is the verdict's: the same scores.
    for q in ("Is this object hard or soft?", "Is the surface smooth or rough?"):
        station.ask("ana", ins, q)
    ans, _ = station.ask("ana", ins, QUICK_QUESTIONS["defect"])  # the Defect button's question
    assert ans.task == "defect" and 1.0 - ans.scores["Normal"] == pytest.approx(v["p_defect"], abs=1e-9)
    # One figure, rounded once: the chat's "any defect" and the verdict's P(defect) agree.
    from app.ui.common import _answer_text, _verdict_html

    shown = re.search(r"any defect (\d+)%", _answer_text(ans)).group(1)
    assert f"P(defect) {shown}%" in _verdict_html(v)
    # ... and so is a defect question typed in other words: one answer about one part.
    typed, turn = station.ask("ana", ins, "Are there any defects on it?")
    assert typed.task == "defect" and typed.scores == ans.scores
    assert station.store.get_turn(turn).question == "Are there any defects on it?"  # as asked
    robot, _ = station.ask_sample("ana", ins.sample_id, "Is there a defect on the part?")
    assert robot.task == "defect" and robot.scores == ans.scores  # the robot API's too
    # Clearing the chat starts a new conversation about the same pair.
    station.ask("ana", ins, "Is this object hard or soft?")
    first = ins.conversation_id
    station.new_conversation("ana", ins)
    assert ins.conversation_id != first and ins.history == [] and ins.turns == []


def test_the_sorter_acts_only_on_an_adapter_measured_good_enough(
    station, tmp_path, test_checkpoint, tiny_data
):
    """A verdict from an adapter that measured below the station's minimum (or never measured)
    is shown, but the sorter holds the part for a person, and says why."""
    rgb, tac, bg = sim_pair(tiny_data, 0)
    ins = station.start("ana", rgb, tac, background_path=bg)
    measured = {"accuracy": 0.5714, "n": 21, "accuracy_before": 0.52, "held_out": "test", "product": None}
    weak = tiny_adapter(station, "weak", 1, metrics=measured, temperature=1e-4)  # a decided verdict
    station.activate("eve", weak)
    v = station.verdict("ana", ins)
    assert v["verdict"] in ("defect", "normal") and v["sort"] == "hold for manual inspection"
    assert v["adapter_measured"] == {**measured, "same_parts": []}
    assert v["why"] == (
        "the defect adapter weak was right on 57.1% of 21 test pairs, under the 80% this "
        "station needs to sort on its own"
    )
    unmeasured = tiny_adapter(station, "unmeasured", 1, temperature=1e-4)  # the same weights
    station.activate("eve", unmeasured)
    u = station.verdict("ana", ins)
    assert u["verdict"] == v["verdict"] and u["sort"] == "hold for manual inspection"
    assert u["adapter_measured"] is None and "has no held-out measurement" in u["why"]
    # Stored figures that are no accuracy (NaN, out of range, a string, a bool, no dict) count as
    # no measurement: the part is held, never sorted on them.
    bad = [{"accuracy": float("nan")}, {"accuracy": 1.7}, {"accuracy": "0.9"}, {"accuracy": True}, [0.9]]
    for i, metrics in enumerate(bad):
        tiny_adapter(station, f"bad{i}", 1, metrics=metrics, temperature=1e-4)
        station.activate("eve", station.store.adapters(station.base_model)[0].id)
        b = station.verdict("ana", ins)
        assert b["adapter_measured"] is None and b["sort"] == "hold for manual inspection", metrics
    # A run's adapter: "without it" comes from the run's own before-adapting measurement.
    good = run_adapter(
        station, "good", unmeasured, before={"accuracy": 0.4}, after={"accuracy": 0.95, "n": 120}
    )
    station.activate("eve", good)
    g = station.verdict("ana", ins)
    assert g["adapter_measured"] == {
        "accuracy": 0.95, "n": 120, "accuracy_before": 0.4, "held_out": None, "product": None,
        "same_parts": [],
    }  # fmt: skip
    assert g["verdict"] == v["verdict"] and "why" not in g
    assert g["sort"] == {"defect": "reject bin", "normal": "pass to the next station"}[g["verdict"]]
    # A station told to act on every verdict (0) sorts on the weak one too.
    station.close()
    lax = Station(station.data_dir, checkpoint=test_checkpoint, spawn_workers=False, min_sort_accuracy=0)
    try:
        lax.activate(None, weak)
        w = lax.verdict(None, lax.start(None, rgb, tac, background_path=bg))
        assert w["verdict"] == v["verdict"] and "why" not in w and w["sort"] == g["sort"]
    finally:
        lax.close()
    with pytest.raises(VitaTouchError, match="between 0 and 1"):
        Station(station.data_dir, checkpoint=test_checkpoint, spawn_workers=False, min_sort_accuracy=80)


def test_an_activation_made_elsewhere_is_followed_before_the_next_question(station, tmp_path):
    """`vitatouch adapt --activate`, or another station on the same database, changes the
    active adapter in the store: the running station answers with it from the next question."""
    adapter = tiny_adapter(station, "from-the-cli")
    ins = station.start("ana", _png(tmp_path / "r.png", 1), _png(tmp_path / "t.png", 2))
    assert station.engine.adapter_id is None
    station.store.activate_adapter(station.base_model, adapter, reason="another process")
    station._synced_at = 0.0  # as if a second had passed
    ans, _ = station.ask("ana", ins, "Is the component acceptable, or does it have a defect?")
    assert station.engine.adapter_id == "from-the-cli" and ans.model["adapter"] == "from-the-cli"
    station.store.activate_adapter(station.base_model, None, reason="another process")
    station._synced_at = 0.0
    station.ask("ana", ins, "Is this object hard or soft?")
    assert station.engine.adapter_id is None


def test_a_run_left_running_by_a_dead_worker_is_failed_when_looked_at(station, tmp_path):
    """A killed worker leaves its run 'running'; the UI's progress poll must not wait on it
    for ever: with no worker holding the data dir, looking at the run fails it."""
    from finetune import jobs

    station.store.create_label_set("defect", ["Normal", "Scratch"], exist_ok=True)
    for i, cls in enumerate(["Normal"] * 4 + ["Scratch"] * 4):
        station.store.add_labelled_sample(
            rgb=Path(_png(tmp_path / f"r{i}.png", i)).read_bytes(),
            part=f"{cls}-{i}",
            labels={"defect": cls},
        )
    rid = jobs.submit(station.store, "defect", 2, base_model=station.base_model)
    assert station.store.claim_run(rid, worker_pid=999_999)  # a worker took it, then died
    assert not jobs.worker_running(station.data_dir)
    run = station.run("eve", rid)
    assert run.status == "failed" and "interrupted" in run.error


def test_cancel_without_a_run_id_takes_the_stations_running_run_else_its_newest_queued(station, tmp_path):
    """A page reloaded since its run was queued has no run id: Cancel still reaches the run."""
    import os

    from finetune import jobs

    station.store.create_label_set("defect", ["Normal", "Scratch"], exist_ok=True)
    for i, cls in enumerate(["Normal"] * 5 + ["Scratch"] * 5):
        station.store.add_labelled_sample(
            rgb=Path(_png(tmp_path / f"r{i}.png", i)).read_bytes(), part=f"{cls}-{i}", labels={"defect": cls}
        )
    with pytest.raises(VitaTouchError, match="no queued or running run to cancel"):
        station.cancel("eve", None)
    older, running, newest = (
        jobs.submit(station.store, "defect", k, base_model=station.base_model) for k in (2, 3, 4)
    )
    assert station.store.claim_run(running, worker_pid=os.getpid())
    assert station.cancel("eve", None) == running
    assert station.cancel("eve", None) == newest
    assert station.store.get_run(older).status == "queued"
    with pytest.raises(AccessDenied):
        station.cancel("ana", None)


def test_a_station_starts_a_worker_for_runs_queued_before_it_started(tmp_path, test_checkpoint, monkeypatch):
    from finetune import jobs

    data = tmp_path / "data"
    first = Station(data, checkpoint=test_checkpoint, spawn_workers=False)
    first.store.create_label_set("defect", ["Normal", "Scratch"], exist_ok=True)
    for i, cls in enumerate(["Normal"] * 4 + ["Scratch"] * 4):
        first.store.add_labelled_sample(
            rgb=Path(_png(tmp_path / f"r{i}.png", i)).read_bytes(), part=f"{cls}-{i}", labels={"defect": cls}
        )
    jobs.submit(first.store, "defect", 2, base_model=first.base_model)
    first.close()  # the station stops (a crash, a reboot) with the run still queued
    started = []
    monkeypatch.setattr(jobs, "spawn_worker", lambda data_dir, **kw: started.append((data_dir, kw)))
    again = Station(data, checkpoint=test_checkpoint, engine=None)
    try:
        assert len(started) == 1 and started[0][0] == data
        assert started[0][1]["checkpoint"] == test_checkpoint
    finally:
        again.close()


def test_the_progress_poll_starts_one_worker_while_it_is_starting(station, monkeypatch):
    """The Adapt tab looks at a queued run every second; a worker takes the lock seconds after
    it starts. One start, not one a second, until that worker has ended."""
    from finetune import jobs

    class Proc:
        rc = None

        def poll(self):
            return self.rc

    procs = []
    monkeypatch.setattr(jobs, "spawn_worker", lambda *a, **kw: procs.append(Proc()) or procs[-1])
    station.spawn_workers = True
    for _ in range(5):
        station._ensure_worker()
    assert len(procs) == 1
    procs[0].rc = 0  # it ended (idle, or the run done)
    station._ensure_worker()
    assert len(procs) == 2


@pytest.mark.slow  # the shipped checkpoint
def test_the_shipped_starter_knows_its_product_line_and_sorts_its_parts(tmp_path):
    """Out of the box the station runs the shipped starter, adapted to one product line and
    measured at 96% on its 50 test pairs: the verdict names the line, and the sorter acts on it."""
    from app.ui.common import _verdict_html
    from vitatouch.sim.writer import SimConfig, write_dataset

    station = Station(tmp_path / "data", spawn_workers=False)
    try:
        name = "defect-starter-machined"
        assert station.engine.adapter_id == name
        measured = station.adapter_measured(name)
        assert measured["n"] == 50 and measured["accuracy"] >= 0.9 and measured["held_out"] == "test"
        assert measured["product"] == "machined aluminium and steel blocks"
        assert station.hold_reason(measured, name) is None  # measured well enough to sort
        sim = tmp_path / "line"
        cfg = SimConfig(
            objects=3, pairs_per_object=1, seed=99, line="machined_aluminium", workers=1, baselines=False
        )
        write_dataset(sim, cfg, progress=False)
        pair = json.loads((sim / "pairs.jsonl").read_text().splitlines()[0])
        ins = station.start(
            None, str(sim / pair["rgb"]), str(sim / pair["tactile"]),
            background_path=str(sim / pair["tactile_background"]),
        )  # fmt: skip
        v = station.verdict(None, ins)
        assert v["adapter_measured"] == measured and "why" not in v
        assert v["label"] in station.engine.tasks["defect"]
        assert v["sort"] in ("reject bin", "pass to the next station") or v["verdict"] == "uncertain"
        assert "Adapter defect-starter-machined (knows machined aluminium and steel blocks)" in _verdict_html(
            v
        )
    finally:
        station.close()


def test_serve_refuses_a_minimum_sorting_accuracy_outside_0_to_1(tmp_path, test_checkpoint, capsys):
    from cli import main

    argv = ["serve", "--data-dir", tmp_path / "data", "--checkpoint", test_checkpoint]
    argv += ["--min-sort-accuracy", "80"]
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == 2 and err.strip().splitlines() == [
        "vitatouch serve: error: the minimum sorting accuracy must be between 0 and 1, not 80 "
        "(a fraction: 0.8 for 80%)"
    ]
    assert not (tmp_path / "data").exists()  # refused before the store is opened or created


def test_a_defect_can_be_corrected_to_any_class_of_the_stores_label_set(station, tmp_path, tiny_data):
    """The adapter knows Normal and Scratch; the store's defect set also holds Dent, Burr and a
    class an operator created, "Crack, edge": a correction offers all of them, and naming one
    (in words, as the chat's form sends a written class) labels the sample (issue: the
    operator's shift, 2)."""
    station.store.create_label_set("defect", ["Normal", "Scratch", "Dent", "Burr"], exist_ok=True)
    station.add_class("ana", "defect", "Crack, edge", "a hairline crack at an edge")
    station.activate("eve", tiny_adapter(station, "a", 1, metrics={"accuracy": 0.95, "n": 100}))
    rgb, tac, bg = sim_pair(tiny_data, 2)
    ins = station.start("ana", rgb, tac, background_path=bg)
    _, turn = station.ask("ana", ins, QUICK_QUESTIONS["defect"])
    classes = ins.turns[-1]["classes"]
    assert classes[:2] == ["Normal", "Scratch"]  # the model's own first
    assert {"Dent", "Burr", "Crack, edge"} <= set(classes)
    station.correct("ana", turn, "Crack, edge", new_label="Crack, edge")
    assert station.store.get_sample(ins.sample_id).labels["defect"] == "Crack, edge"
    with pytest.raises(VitaTouchError, match="not a class of defect"):
        station.correct("ana", turn, "Gouge", new_label="Gouge")


def test_a_material_question_names_the_material_and_is_correctable_like_a_label(station, tiny_data):
    """ "What is this made of?" names one of the materials the model knows (with its
    description), and a correction may name another, stored as the sample's material_name
    (issue: the operator's shift, 5)."""
    names = station.engine.classes_of("material")
    assert len(names) >= 5 and "cast iron" in names  # VitaSim's catalogue, the model's descriptions
    rgb, tac, bg = sim_pair(tiny_data, 0)
    ins = station.start("ana", rgb, tac, background_path=bg)
    ans, turn = station.ask("ana", ins, "What is this made of?", task="material")
    assert ans.label in names and ans.answer.lower().startswith(ans.label.lower() + ": ")
    assert 0 < ans.confidence <= 1
    assert ins.turns[-1]["classes"][: len(names)] == names
    other = next(n for n in names if n != ans.label)
    station.correct("ana", turn, other, new_label=other)
    assert station.store.current_labels(ins.sample_id).get("material_name") == other
    with pytest.raises(VitaTouchError, match="is not a class of material"):
        station.correct("ana", turn, "unobtainium", new_label="unobtainium")


def test_a_misread_question_is_corrected_and_shown_in_the_audit(station, tmp_path):
    """A question read as the wrong task is a correction too (issue: routing by meaning): the
    correction says which task the question asked about, and the audit shows it."""
    ins = station.start("ana", _png(tmp_path / "r.png", 1), _png(tmp_path / "t.png", 2))
    _, turn = station.ask("ana", ins, "Is it hard?", task="hardness")
    station.correct("ana", turn, "It is smooth", meant_task="roughness", reason="I meant the finish")
    (corr,) = station.store.corrections(turn)
    assert corr.reason == "read as a hardness question; it asked about roughness; I meant the finish"
    events = station.audit("ana", actions=["correction"])
    assert any("it asked about roughness" in (e.reason or "") for e in events)
    with pytest.raises(VitaTouchError, match="is not a task"):
        station.correct("ana", turn, "x", meant_task="colour")


def test_a_new_label_set_or_a_class_in_other_letters_is_asked_for_not_made(station):
    """Issue 54, 8: "defects" typed for "defect" silently made a new label set, and "chatter MARK"
    a second class beside "Chatter mark"."""
    station.add_class("eve", "defect", "Chatter mark", "rippled tool marks")  # a task's own set
    with pytest.raises(VitaTouchError, match=r"no label set 'defects' .*tick \*New label set\*"):
        station.add_class("eve", "defects", "Burr")
    with pytest.raises(VitaTouchError, match="no label set 'Defect'; did you mean 'defect'"):
        station.add_class("eve", "Defect", "Burr", new_set=True)
    from storage.errors import StorageError

    with pytest.raises(StorageError, match=r"already has class 'Chatter mark' \(the same name in other"):
        station.add_class("eve", "defect", "chatter MARK")
    assert [ls.name for ls in station.store.label_sets()] == ["defect"]
    assert station.store.label_set("defect").classes == ("Chatter mark",)
    station.add_class("eve", "surface_v2", "Pitted", new_set=True)  # asked for: made
    assert "surface_v2" in [ls.name for ls in station.store.label_sets()]


def test_a_background_of_another_sensor_is_said_with_the_verdict_and_its_own_is_not(station):
    """Issue 54, 8: the Inspect tab kept the background slot for the next part, and a real billet
    was read against a VitaSim background. The verdict (page and robot) now says to check it; the
    sensor's own frame at rest says nothing. Nothing is refused: the operator may know better."""
    from tests.realdata import REAL

    taxim, digit = REAL / "taxim_ball_presses", REAL / "digit_background"
    own = station.start(
        "ana", None, str(taxim / "press_00.png"), background_path=str(taxim / "background_f0.png")
    )
    assert own.warnings == [] and station.verdict("ana", own)["warnings"] == []
    other = station.start(
        "ana", None, str(taxim / "press_00.png"), background_path=str(digit / "bg_digit_240_320.jpg")
    )
    (said,) = station.verdict("ana", other)["warnings"]
    assert "another sensor's" in said and "capture the background again" in said and "\n" not in said
    from app.ui.common import _verdict_html

    assert "Check the images: the tactile background differs" in _verdict_html(station.verdict("ana", other))
