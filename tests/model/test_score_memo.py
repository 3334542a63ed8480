"""A pair's closed-set follow-ups: scored once, with the first question, and the same answers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vitatouch.inference import SCORED_AS, Engine


def _pair(seed: int):
    rng = np.random.default_rng(seed)
    return [(rng.random((240, 320, 3)) * 255).astype(np.uint8) for _ in range(2)]


def _reference(engine: Engine, rgb, tactile, task: str):
    """The task's LLM scores and answer from a pass of its own on a fresh pair (nothing shared)."""
    ctx = engine.encode(rgb, tactile)
    original = Engine._score_alike
    try:
        Engine._score_alike = lambda self, ctx, task, key: None
        scores = engine.score(ctx, SCORED_AS[task], engine.tasks[task], task=task)
        return scores, engine.ask(engine.encode(rgb, tactile), "?", task=task)
    finally:
        Engine._score_alike = original


def test_the_first_closed_question_scores_the_others_in_one_pass_and_they_answer_the_same(test_checkpoint):
    engine = Engine.load(test_checkpoint, default_adapter=False)
    closed = [t for t in ("hardness", "roughness") if t in engine.tasks]
    assert len(closed) == 2, engine.tasks
    rgb, tactile = _pair(0)
    ctx = engine.encode(rgb, tactile)
    first = engine.ask(ctx, "is it hard?", task="hardness")
    assert len(ctx.scores) == 2  # both tasks scored by the first question's pass
    calls = []
    llm = engine.model.llm
    original_forward = llm.forward
    llm.forward = lambda *a, **kw: calls.append(1) or original_forward(*a, **kw)
    try:
        follow = engine.ask(ctx, "and the surface?", task="roughness")
        again = engine.ask(ctx, "hard or soft, really?", task="hardness")
    finally:
        llm.forward = original_forward
    assert not calls  # the follow-ups ran no LLM pass
    assert again.label == first.label and again.confidence == pytest.approx(first.confidence)
    for task, answer in (("hardness", first), ("roughness", follow)):
        ref, alone = _reference(engine, rgb, tactile, task)
        got = ctx.scores[next(k for k in ctx.scores if k[1] == SCORED_AS[task])]
        assert torch.allclose(got, ref, atol=1e-4), (task, got, ref)
        assert answer.label == alone.label and answer.confidence == pytest.approx(alone.confidence, abs=1e-4)
