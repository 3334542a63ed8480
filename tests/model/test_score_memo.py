"""A pair's closed-set property asked again, in other words: scored once, the same answer."""

from __future__ import annotations

import numpy as np
import pytest

from vitatouch.inference import Engine


def test_the_same_property_asked_again_runs_no_llm_pass_and_answers_the_same(test_checkpoint):
    engine = Engine.load(test_checkpoint, default_adapter=False)
    rng = np.random.default_rng(0)
    rgb, tactile = ((rng.random((240, 320, 3)) * 255).astype(np.uint8) for _ in range(2))
    ctx = engine.encode(rgb, tactile)
    first = engine.ask(ctx, "is it hard?", task="hardness")
    calls = []
    llm = engine.model.llm
    original = llm.forward
    llm.forward = lambda *a, **kw: calls.append(1) or original(*a, **kw)
    try:
        again = engine.ask(ctx, "would it scratch easily?", task="hardness")
        assert not calls  # scored on the task's fixed wording, once
        other = engine.ask(ctx, "and the surface?", task="roughness")
        assert calls  # another property is scored on its own
    finally:
        llm.forward = original
    assert again.label == first.label and again.confidence == pytest.approx(first.confidence)
    fresh = engine.ask(engine.encode(rgb, tactile), "?", task="roughness")
    assert other.label == fresh.label and other.confidence == pytest.approx(fresh.confidence, abs=1e-6)
