"""Familiarity: how like what the model learnt an input is (issue: an honest station)."""

from __future__ import annotations

import json

import pytest
import torch

from tests.realdata import TAXIM
from vitatouch.errors import VitaTouchError
from vitatouch.familiarity import (
    FAMILIARITY_FILE,
    Familiarity,
    fit_familiarity,
    fit_reference,
    judge,
    temper,
    words,
)


def _cloud(n: int, seed: int, shift: float = 0.0, d: int = 64) -> torch.Tensor:
    """Features on a low-dimensional structure with noise, as pooled encoder features are."""
    g = torch.Generator().manual_seed(seed)
    mix = torch.randn(6, d, generator=torch.Generator().manual_seed(99))
    return torch.randn(n, 6, generator=g) @ mix + 0.1 * torch.randn(n, d, generator=g) + shift


def _auroc(neg: torch.Tensor, pos: torch.Tensor) -> float:
    """P(a positive scores above a negative), ties half."""
    return float(((pos[:, None] > neg[None]).float() + 0.5 * (pos[:, None] == neg[None]).float()).mean())


def test_held_out_data_of_the_fit_is_familiar_and_other_data_is_not():
    ref = fit_reference(_cloud(300, 0), _cloud(100, 1))
    same, other = ref.score(_cloud(400, 2)), ref.score(_cloud(200, 3, shift=0.8))
    assert float((same > 1).float().mean()) <= 0.05  # about 1 in 100 familiar inputs flagged
    assert float((other > 1).float().mean()) >= 0.95
    assert _auroc(same, other) >= 0.99
    # Off the fitted structure (noise in the directions the data never moves) is unfamiliar too,
    # although its distance from the mean is like the data's.
    g = torch.Generator().manual_seed(4)
    off = _cloud(200, 5) * 0 + torch.randn(200, 64, generator=g) * float(_cloud(300, 0).std())
    assert float((ref.score(off) > 1).float().mean()) >= 0.95


def test_a_few_examples_get_an_out_of_fold_threshold():
    """An adapter has 10-50 examples and no calibration split: the threshold comes out of fold,
    so new examples like them are mostly familiar and a feature that never varied is floored."""
    x = _cloud(20, 6)
    x[:, 0] = 3.0  # constant in the fit
    ref = fit_reference(x)
    new = _cloud(200, 7)
    new[:, 0] = 3.0 + 0.01 * torch.randn(200, generator=torch.Generator().manual_seed(8))
    assert float((ref.score(new) <= 1).float().mean()) >= 0.8
    assert float((ref.score(_cloud(100, 9, shift=1.0)) > 1).float().mean()) >= 0.95
    with pytest.raises(VitaTouchError, match="at least 3"):
        fit_reference(x[:2])


def test_judge_lets_the_adapter_judge_the_images_it_knows_and_says_who_knows_them():
    fit = [{"vision": v, "tactile": t} for v, t in zip(_cloud(60, 10), _cloud(60, 11, d=32), strict=True)]
    model = fit_familiarity(fit)
    shifted = [{"tactile": t} for t in _cloud(40, 12, shift=1.0, d=32)]
    adapter = fit_familiarity(shifted, source="adapter")
    assert set(model.references) == {"vision", "tactile"} and set(adapter.references) == {"tactile"}
    pair = {"vision": _cloud(1, 13)[0], "tactile": _cloud(1, 14, shift=1.0, d=32)[0]}
    alone = judge(pair, ("vision", "tactile"), model)
    assert alone["familiar"] is False and alone["images"]["vision"]["familiar"]
    assert not alone["images"]["tactile"]["familiar"] and alone["images"]["tactile"]["score"] > 1
    both = judge(pair, ("vision", "tactile"), model, adapter)  # adapted to this sensor: familiar
    assert both["familiar"] and both["images"]["tactile"]["by"] == "adapter"
    assert both["images"]["vision"]["by"] == "model"  # the adapter has no RGB reference
    # An image the model knows but the adapter (which has a reference of it) does not: the
    # adapter's answer is about something it never saw, however familiar to the model.
    known_to_model = {"vision": _cloud(1, 13)[0], "tactile": _cloud(1, 15, d=32)[0]}
    assert judge(known_to_model, ("vision", "tactile"), model)["familiar"]
    by_adapter = judge(known_to_model, ("vision", "tactile"), model, adapter)
    assert not by_adapter["familiar"] and by_adapter["images"]["tactile"]["by"] is None
    assert judge(pair, ("vision",), model)["images"].keys() == {"vision"}  # the images it has
    assert judge(pair, ("vision", "tactile"), None) is None  # no references: not judged


def test_an_unfamiliar_answer_never_shows_a_high_confidence_and_says_why():
    sure = torch.tensor([0.999, 0.001])
    odd = {"familiar": False, "images": {"tactile": {"score": 1.01, "familiar": False, "by": None}}}
    ok = {"familiar": True, "images": {"tactile": {"score": 0.4, "familiar": True, "by": "model"}}}
    assert float(temper(sure, odd).max()) < 0.9 and torch.allclose(temper(sure, odd).sum(), torch.tensor(1.0))
    assert int(temper(sure, odd).argmax()) == 0  # the label stays the model's
    assert torch.equal(temper(sure, ok), sure) and torch.equal(temper(sure, None), sure)
    assert "touch image is unlike anything this model learnt" in words(odd)
    assert "adapt" in words(odd) and words(ok) is None and words(None) is None


def test_references_save_reload_and_refuse_a_damaged_file(tmp_path):
    fit = [{"vision": v} for v in _cloud(40, 15)]
    known = fit_familiarity(fit)
    info = known.save(tmp_path)
    back = Familiarity.load(tmp_path, json.loads(json.dumps(info)))
    x = {"vision": _cloud(1, 16)[0]}
    assert back.scores(x) == pytest.approx(known.scores(x))
    assert Familiarity.load(tmp_path, None) is None
    (tmp_path / FAMILIARITY_FILE).write_bytes(b"not safetensors")
    with pytest.raises(VitaTouchError, match="unreadable"):
        Familiarity.load(tmp_path, info)
    bad = dict(info, references={"vision": {"resid": -1, "threshold": 1, "n": 3}})
    known.save(tmp_path)
    with pytest.raises(VitaTouchError, match="damaged"):
        Familiarity.load(tmp_path, bad)


def test_the_engine_flags_a_real_sensor_frame_and_keeps_vitasim_familiar(test_checkpoint, tiny_data):
    """The test checkpoint's references are fitted at pretraining: its own data's test pairs are
    familiar, a real GelSight frame (the Taxim presses) is not, and the answer about it carries
    the flag and no confident label."""
    from vitatouch.data import load_pairs, read_background
    from vitatouch.imageio import load_rgb
    from vitatouch.inference import Engine

    engine = Engine.load(test_checkpoint)
    meta = json.loads((test_checkpoint / "meta.json").read_text())
    assert meta["familiarity"]["references"].keys() == {"vision", "tactile"}
    test = load_pairs(tiny_data, splits=("test",))
    familiar = []
    for p in test:
        ctx = engine.encode(
            load_rgb(p.rgb), load_rgb(p.tactile), background=read_background(p.tactile_background)
        )
        familiar.append(engine.familiarity(ctx)["familiar"])
    assert sum(familiar) >= 0.7 * len(familiar)  # a tiny fit: most of its test pairs
    frame = load_rgb(TAXIM / "press_10.png")
    ctx = engine.encode(None, frame, background=load_rgb(TAXIM / "background_f0.png"))
    ans = engine.ask(ctx, "Is this object hard or soft?")
    assert ans.familiar is False and ans.confidence < 0.9
    d = ans.to_dict()
    assert d["familiar"] is False and d["familiarity"]["images"]["tactile"]["score"] > 1
