"""Routing by meaning (vitatouch.routing) with the real MiniLM the model ships with: everyday
phrasings reach their task, a question about something else is answered in free text, a
sorting question is a defect question, and an unsure reading is said."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vitatouch.prompts import HELD_OUT_INSTRUCTIONS, TASKS, TRAIN_INSTRUCTIONS
from vitatouch.routing import ROUTING_EXAMPLES, SORT_EXAMPLES, Router, Routing, reading_words

DATA = Path(__file__).resolve().parents[1] / "data" / "routing"


@pytest.fixture(scope="module")
def router():
    from transformers import AutoModel, AutoTokenizer

    from vitatouch.encoders import minilm_folder

    folder = minilm_folder()
    return Router(AutoTokenizer.from_pretrained(folder), AutoModel.from_pretrained(folder).eval())


def _rows(name: str) -> list[dict]:
    return [json.loads(line) for line in (DATA / name).read_text().splitlines() if line.strip()]


def test_the_measured_phrasings_are_never_anchors():
    anchors = {q.lower() for t in TASKS for q in (*TRAIN_INSTRUCTIONS[t], *ROUTING_EXAMPLES[t])}
    anchors |= {q.lower() for q in SORT_EXAMPLES}
    measured = [r["q"].lower() for name in ("colloquial.jsonl", "dev.jsonl") for r in _rows(name)]
    measured += [q.lower() for qs in HELD_OUT_INSTRUCTIONS.values() for q in qs]
    assert len(_rows("colloquial.jsonl")) >= 40
    assert not anchors & set(measured)


def test_held_out_paraphrases_route_to_their_task(router):
    for task, questions in HELD_OUT_INSTRUCTIONS.items():
        for q in questions:
            assert router.route(q).task == task, q


def test_colloquial_phrasings_route_to_their_task(router):
    """The colloquial set kept out of the anchors (tests/data/routing/colloquial.jsonl): at
    least 95% to the right task; the keyword rules alone found a quarter of them."""
    rows = _rows("colloquial.jsonl")
    right = [router.route(r["q"]).task == r["task"] for r in rows]
    assert sum(right) / len(rows) >= 0.95, [r["q"] for r, ok in zip(rows, right, strict=True) if not ok]
    for r in rows:
        if r["task"] == "other":
            assert router.route(r["q"]).task == "other", r["q"]  # free text, not a closed set


def test_how_easily_it_scratches_is_hardness_and_a_scratch_on_it_a_defect(router):
    """Issue 54, 5: "Would it scratch easily?" was read as a defect question."""
    for q in ("Can a coin scratch it?", "Does it get scratched easily?", "How easily does it scratch?"):
        assert router.route(q).task == "hardness", (q, router.route(q))
    for q in ("Is there a scratch on it?", "Is the part scratched?", "Any scratches or dents?"):
        assert router.route(q).task == "defect", (q, router.route(q))


def test_a_sorting_question_is_a_defect_question_for_the_sorter(router):
    for q in ("Pass or fail?", "Should it be rejected?", "Is it good to ship?"):
        r = router.route(q)
        assert (r.task, r.intent) == ("defect", "sort"), (q, r)
    # Without a defect task there is no sorter to ask: about something else.
    assert router.route("Pass or fail?", ["hardness", "roughness", "material"]).task != "defect"


def test_an_unsure_reading_is_said_and_a_sure_one_is_not(router):
    sure = router.route("Is it hard or soft?")
    assert sure.sure and reading_words(sure) is None
    unsure = Routing("hardness", 0.5, 0.01, False, runner_up="roughness")
    assert reading_words(unsure) == "Reading this as a hardness question"
    assert reading_words(unsure.to_dict()) == "Reading this as a hardness question"
    assert reading_words(Routing("defect", 0.5, 0.01, False, "sort")) == "Reading this as a sorting question"
    assert reading_words(None) is None


def test_routing_is_cached(router):
    first = router.route("Is the widget springy at all?")
    assert router.route("Is the widget springy at all?") is first


def test_the_shipped_engine_routes_by_meaning_and_says_how(tmp_path):
    """The shipped default's text encoder is MiniLM: its engine routes by meaning; an answer
    carries how its question was read (None where the task was given)."""
    import numpy as np

    from vitatouch.inference import Engine

    engine = Engine.load(None, default_adapter=False)
    assert engine.route("Does it give when you press on it?") == "hardness"  # no keyword for it
    assert engine.route("What time is it?") == "other"
    rng = np.random.default_rng(0)
    ctx = engine.encode(None, rng.integers(0, 255, (240, 320, 3), dtype=np.uint8))
    ans = engine.ask(ctx, "Is the surface bumpy?")
    assert ans.task == "roughness" and ans.label in engine.tasks["roughness"]
    assert ans.to_dict()["routing"]["task"] == "roughness"
    assert engine.ask(ctx, "Is the surface bumpy?", task="roughness").routing is None


def test_the_router_reads_with_the_first_layers_and_leaves_the_model_whole(router):
    from vitatouch.routing import READER_LAYERS

    assert len(router.encoder.encoder.layer) == READER_LAYERS
    # A second router on the full six layers reads the measured phrasings the same way.
    from transformers import AutoModel, AutoTokenizer

    from vitatouch.encoders import minilm_folder

    folder = minilm_folder()
    model = AutoModel.from_pretrained(folder).eval()
    six = Router(AutoTokenizer.from_pretrained(folder), model, layers=6)
    assert len(model.encoder.layer) == 6 and six.encoder is model
    two = Router(six.tokenizer, model)
    assert len(model.encoder.layer) == 6  # the model's own encoder keeps its six layers
    assert two.encoder.embeddings is model.embeddings  # shared weights, not a copy
    rows = _rows("colloquial.jsonl")
    agree = sum(two.route(r["q"]).task == six.route(r["q"]).task for r in rows)
    assert agree >= len(rows) - 2
