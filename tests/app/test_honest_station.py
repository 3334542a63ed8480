"""An honest station (issue): an input unlike what the model learnt is said so everywhere at
once (chat, badge, verdict, robot API, review order), and the sorter's accuracy gate takes the
sample size into account."""

from __future__ import annotations

import pytest

from app.security import HOLD
from app.services import QUICK_QUESTIONS, wilson_lower
from app.ui.common import _answer_text
from tests.app.helpers import png, sim_pair, tiny_adapter
from tests.realdata import TAXIM


def test_an_unfamiliar_pair_is_said_held_and_reviewed_first(station, tiny_data, tmp_path):
    # A defect adapter measured well enough to sort on its own (its bound clears the bar).
    good = tiny_adapter(station, "good", 1, metrics={"accuracy": 0.97, "n": 200}, temperature=1e-4)
    station.activate("eve", good)
    rgb, tac, bg = sim_pair(tiny_data, 0)
    known = station.start("ana", rgb, tac, background_path=bg)
    # A real GelSight frame the model (trained on VitaSim only) never saw anything like.
    real = station.start("ana", png(tmp_path / "r.png", 3), str(TAXIM / "press_10.png"))

    ans, turn = station.ask("ana", real, "Is this object hard or soft?")
    assert ans.familiar is False and ans.confidence < 0.9  # never a confident badge on it
    text = _answer_text(ans)
    assert "touch image is unlike anything this model learnt" in text and "adapt" in text
    assert "unfamiliar input" in text  # on the badge too
    v = station.verdict("ana", real)
    assert v["sort"] == HOLD and v["familiar"] is False and "unlike anything" in v["why"]
    assert v["familiarity"]["images"]["tactile"]["score"] > 1

    ok, ok_turn = station.ask("ana", known, "Is this object hard or soft?")
    assert ok.familiar is True and "unlike" not in _answer_text(ok)
    w = station.verdict("ana", known)
    assert w["familiar"] is True and "unlike" not in w.get("why", "")

    # The robot API's answer (vitatouch ask's JSON) carries the score and the flag.
    robot, _ = station.ask_sample("ana", real.sample_id, QUICK_QUESTIONS["hardness"])
    d = robot.to_dict()
    assert d["familiar"] is False and d["familiarity"]["images"]["tactile"]["familiar"] is False

    # The review queue puts the answers about the unfamiliar pair first, however confident the
    # familiar one was not.
    queue = station.review_queue("eve")
    ids = [t.id for t in queue]
    assert ids.index(turn) < ids.index(ok_turn)
    assert next(t for t in queue if t.id == turn).familiar is False
    station.feedback("eve", ok_turn, False)  # disliked: still after the unfamiliar ones
    ids = [t.id for t in station.review_queue("eve")]
    assert ids.index(turn) < ids.index(ok_turn)
    station.feedback("eve", turn, True)  # a liked answer leaves the queue, unfamiliar or not
    assert turn not in [t.id for t in station.review_queue("eve")]


def test_the_sorter_gate_holds_a_part_a_point_estimate_would_pass(station, tiny_data):
    """20 right of 21 is 95%, over the 80% bar, but on 21 pairs it is only known to be at least
    77%: the part is held. The same accuracy measured on 200 pairs sorts."""
    assert wilson_lower(20 / 21, 21) == pytest.approx(0.773, abs=1e-3)
    rgb, tac, bg = sim_pair(tiny_data, 1)
    ins = station.start("ana", rgb, tac, background_path=bg)
    few = tiny_adapter(
        station, "few", 1, metrics={"accuracy": 20 / 21, "n": 21, "held_out": "test"}, temperature=1e-4
    )
    station.activate("eve", few)
    v = station.verdict("ana", ins)
    assert v["familiar"] is True
    assert v["sort"] == HOLD and "at least 77% (95% confidence)" in v["why"], v
    many = tiny_adapter(
        station, "many", 1, metrics={"accuracy": 20 / 21, "n": 200, "held_out": "test"}, temperature=1e-4
    )
    station.activate("eve", many)
    w = station.verdict("ana", ins)
    assert w["verdict"] == v["verdict"]
    if w["verdict"] != "uncertain":
        assert "why" not in w and w["sort"] != HOLD
    measured = station.adapter_measured("few")
    assert station.hold_reason({**measured, "n": None}, "few") is not None  # no n: no bound


def test_an_adapter_measured_on_its_training_parts_does_not_sort(station, tiny_data):
    """A class labelled on two parts is measured on examples of the parts it was trained on
    (finetune.jobs.plan_run's fallback): however well it did there, the sorter holds."""
    rgb, tac, bg = sim_pair(tiny_data, 1)
    ins = station.start("ana", rgb, tac, background_path=bg)
    adapter = tiny_adapter(
        station,
        "same",
        1,
        metrics={"accuracy": 1.0, "n": 500, "held_out": "test", "same_parts": ["Crack, edge"]},
        temperature=1e-4,
    )
    station.activate("eve", adapter)
    measured = station.adapter_measured("same")
    assert measured["same_parts"] == ["Crack, edge"]
    v = station.verdict("ana", ins)
    assert v["sort"] == HOLD and "trained on for Crack, edge" in v["why"], v


def test_a_sorting_question_gets_the_sorters_decision_in_words(station, tiny_data, monkeypatch):
    """ "Pass or fail?" read as a sorting question (vitatouch.routing, intent "sort") is answered
    with the verdict box's decision, the same one, in a sentence (issue: routing by meaning)."""
    from app.services import sort_words
    from vitatouch.routing import Routing

    rgb, tac, bg = sim_pair(tiny_data, 1)
    ins = station.start("ana", rgb, tac, background_path=bg)
    adapter = tiny_adapter(
        station, "sorter", 1, metrics={"accuracy": 0.99, "n": 900, "held_out": "test"}, temperature=1e-4
    )
    station.activate("eve", adapter)
    monkeypatch.setattr(station.engine, "routing", lambda q: Routing("defect", 0.9, 0.5, True, "sort"))
    ans, turn = station.ask("ana", ins, "Pass or fail?")
    v = station.verdict("ana", ins)
    assert ans.answer == sort_words(v) and ans.answer.lower().startswith(v["sort"])
    assert station.store.get_turn(turn).answer == ans.answer
    # The chat's path (issue 54, 1: it routed, then asked with the task, and the routing and
    # the sorter's words were lost) and the robot API's answer it the same way.
    *_, (chat, chat_turn) = station.stream("ana", ins, "Pass or fail?")
    assert chat.answer == ans.answer and chat.routing["intent"] == "sort"
    assert station.store.get_turn(chat_turn).answer == ans.answer
    robot, _ = station.ask_sample("ana", ins.sample_id, "Pass or fail?")
    assert robot.answer == ans.answer
    assert sort_words({"sort": "reject bin", "verdict": "defect", "label": "Scratch", "p_defect": 0.68}) == (
        "Reject bin: most likely Scratch (any defect 68%)."
    )
    held = sort_words({"sort": HOLD, "why": "the images are unlike anything the model learnt"})
    assert held == "Hold for manual inspection: the images are unlike anything the model learnt."


def test_how_sure_are_you_is_answered_with_the_last_answers_confidence(station, tiny_data):
    """Issue 54, 5: "How sure are you?" was answered as free text about the part ("metallic,
    knurled, grippy, grippy, grippy"); it is a question about the last answer."""
    rgb, tac, bg = sim_pair(tiny_data, 1)
    ins = station.start("ana", rgb, tac, background_path=bg)
    *_, (first, _) = station.stream("ana", ins, "How sure are you?")
    assert first.answer.startswith("There is no answer with a confidence yet")
    hard, _ = station.ask("ana", ins, "Is this object hard or soft?")
    *_, (sure, turn) = station.stream("ana", ins, "How sure are you?")
    assert sure.answer.startswith(f"{hard.label} (hardness), at {100 * hard.confidence:.0f}% confidence")
    assert "Read from the RGB image and the touch" in sure.answer and sure.label is None
    assert station.store.get_turn(turn).answer == sure.answer  # recorded as a turn of the chat
    again, _ = station.ask("ana", ins, "Are you sure?")  # the same through ask
    assert again.answer == sure.answer
