"""Onboarding a new sensor from unlabelled captures (issue 48): the base model's closed-set
scores re-centred on the sensor's own captures, so its ranking decides, not its bias."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from vitatouch.errors import VitaTouchError
from vitatouch.onboarding import Onboarding, fit_onboarding, onboarding_path


class _Biased:
    """An engine whose hardness scores rank the captures right (harder ones score harder) and
    read all of them soft: a new sensor's shift, as the shipped model read PhysiCLeAR's presses."""

    def __init__(self) -> None:
        self.tasks = {"hardness": ["Hard", "Soft"]}
        self.meta = {"id": "ckpt-1"}
        self.revision = "ckpt-1.m0"
        self.adapter_id = None
        self.onboarding = None

    def class_scores(self, ctx, task, question, classes):
        logit_hard = ctx.hardness - 3.0  # every capture under the boundary: all read Soft
        probs = torch.softmax(torch.tensor([logit_hard, 0.0]), dim=0)
        if self.onboarding is not None:
            probs = self.onboarding.adjust(task, classes, probs)
        return probs, probs


def _captures(n_hard: int, n_soft: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    caps = [SimpleNamespace(modalities=("tactile",), hardness=float(rng.normal(1.0, 0.6)), label="Hard")
            for _ in range(n_hard)]  # fmt: skip
    caps += [SimpleNamespace(modalities=("tactile",), hardness=float(rng.normal(-1.0, 0.6)), label="Soft")
             for _ in range(n_soft)]  # fmt: skip
    return caps


def _balanced(engine, caps) -> float:
    pred = [
        ["Hard", "Soft"][int(engine.class_scores(c, "hardness", "q", ["Hard", "Soft"])[0].argmax())]
        for c in caps
    ]
    recalls = [
        np.mean([p == c.label for p, c in zip(pred, caps, strict=True) if c.label == k])
        for k in ("Hard", "Soft")
    ]
    return float(np.mean(recalls))


def test_onboarding_on_unlabelled_captures_lifts_a_biased_sensor_above_chance(tmp_path):
    engine, caps = _Biased(), _captures(60, 20)  # more hard parts than soft, as PhysiCLeAR's
    assert _balanced(engine, caps) == 0.5  # every one read soft
    ob = fit_onboarding(engine, caps)
    assert ob.captures == 80 and ob.shares["hardness"]["Soft"] == 1.0
    assert ob.offsets["hardness"]["Hard"] > 0 > ob.offsets["hardness"]["Soft"]
    engine.onboarding = ob
    assert _balanced(engine, caps) > 0.75
    # Saved and read back by the station; another base model's offsets are not this one's.
    path = ob.save(onboarding_path(tmp_path, "ckpt-1"))
    assert Onboarding.load(path).offsets == ob.offsets
    other = Onboarding.load(path).adjust("roughness", ["Smooth", "Rough"], torch.tensor([0.3, 0.7]))
    assert other.tolist() == pytest.approx([0.3, 0.7])


def test_onboarding_refuses_too_few_captures_an_active_adapter_and_a_damaged_file(tmp_path):
    engine = _Biased()
    with pytest.raises(VitaTouchError, match="at least 20 captures with a touch"):
        fit_onboarding(engine, _captures(5, 5))
    engine.adapter_id = "run3"
    with pytest.raises(VitaTouchError, match="deactivate the adapter"):
        fit_onboarding(engine, _captures(30, 30))
    bad = tmp_path / "bad.json"
    bad.write_text('{"offsets": {"hardness": {"Hard": "NaN"}}}')
    with pytest.raises(VitaTouchError, match="not finite"):
        Onboarding.load(bad)


def test_the_engine_applies_the_onboarding_of_its_own_base_model_only(test_model):
    from vitatouch.inference import Engine

    engine = Engine(test_model, {"id": "base-a", "tasks": {"hardness": ["Hard", "Soft"]}})
    ctx = engine.encode(None, np.full((64, 64, 3), 120, np.uint8))
    plain, _ = engine.class_scores(ctx, "hardness", "Is it hard or soft?", ["Hard", "Soft"])
    # Fitted on the same weights under another meta.json (a refit calibration): its offsets were
    # measured on other answers, so they are not used.
    engine.onboarding = Onboarding("base-a", {"hardness": {"Hard": 2.0, "Soft": -2.0}}, 40)
    same, _ = engine.class_scores(ctx, "hardness", "Is it hard or soft?", ["Hard", "Soft"])
    assert torch.allclose(same, plain)
    engine.onboarding = Onboarding(engine.revision, {"hardness": {"Hard": 2.0, "Soft": -2.0}}, 40)
    moved, _ = engine.class_scores(ctx, "hardness", "Is it hard or soft?", ["Hard", "Soft"])
    assert float(moved[0]) > float(plain[0])
    engine.onboarding = Onboarding("base-b", {"hardness": {"Hard": 2.0, "Soft": -2.0}}, 40)
    same, _ = engine.class_scores(ctx, "hardness", "Is it hard or soft?", ["Hard", "Soft"])
    assert torch.allclose(same, plain)
