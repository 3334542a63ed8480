"""Stage 3's few-shot heads on the frozen features and the fusion that weighs them."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from finetune.heads import fit_fusion, fit_head
from finetune.lora import Example
from vitatouch.errors import VitaTouchError
from vitatouch.heads import HEADS_FILE, HeadSet, pool_tokens, read_fusion

CLASSES = ["Normal", "Scratch", "Dent"]


def _examples(n_per_class: int, seed: int, *, informative: str = "tactile_raw") -> list[Example]:
    """Pairs whose ``informative`` feature separates the classes and whose others are noise."""
    rng = np.random.default_rng(seed)
    centres = np.random.default_rng(99).normal(0, 1, (len(CLASSES), 64))
    out = []
    for ci, c in enumerate(CLASSES):
        for i in range(n_per_class):
            feats = {name: torch.from_numpy(rng.normal(0, 1, 64)).float() for name in ("vision", "shared")}
            feats[informative] = torch.from_numpy(centres[ci] + 0.3 * rng.normal(0, 1, 64)).float()
            out.append(
                Example((seed, ci, i), c, torch.zeros(2, 4), torch.zeros(4), ("vision", "tactile"), feats)
            )
    return out


def test_pooling_is_mean_then_max():
    tokens = torch.tensor([[[1.0, 4.0], [3.0, 0.0]]])
    assert pool_tokens(tokens).tolist() == [[2.0, 2.0, 3.0, 4.0]]


def test_a_head_learns_a_separable_feature_and_a_missing_class_gets_no_probability():
    train = _examples(5, 0)
    x = torch.stack([e.features["tactile_raw"] for e in train]).numpy()
    y = np.array([CLASSES.index(e.label) for e in train])
    head = fit_head(x, y, 3, c=1.0)
    test = _examples(4, 1)
    xt = torch.stack([e.features["tactile_raw"] for e in test])
    pred = head.log_probs(xt).argmax(1).tolist()
    assert pred == [CLASSES.index(e.label) for e in test]
    # Two classes seen, three asked: the unseen one is never the answer.
    two = y != 2
    head2 = fit_head(x[two], y[two], 3, c=1.0)
    assert float(head2.log_probs(xt).exp()[:, 2].max()) < 1e-6
    # The binary form sklearn returns, turned into two rows: the two seen classes read right.
    seen = [i for i, e in enumerate(test) if CLASSES.index(e.label) < 2]
    assert head2.log_probs(xt[seen]).argmax(1).tolist() == [CLASSES.index(test[i].label) for i in seen]


def test_the_fusion_weighs_what_helps_on_validation_and_gives_noise_no_weight():
    train, val = _examples(5, 0), _examples(3, 1)
    # The LLM's scores on validation: no better than chance.
    llm = [torch.randn(3) for _ in val]
    heads = fit_fusion(train, val, CLASSES, llm)
    assert heads.weights["tactile_raw"] > 0
    assert heads.weights["vision"] == 0 and heads.weights["shared"] == 0 and heads.weights["llm"] == 0
    assert heads.used == ["tactile_raw"] and set(heads.heads) == {"tactile_raw"}
    report = heads.report
    assert report["tactile_raw"]["val_accuracy"] == 1.0 and report["tactile_raw"]["weight"] > 0
    assert report["vision"]["val_accuracy"] < 0.9 and report["vision"]["weight"] == 0
    assert report["fused"]["val_accuracy"] == 1.0
    # A pair that lacks the chosen component is not scored by the fusion (the LLM answers).
    assert heads.logits(torch.randn(3), {"vision": torch.zeros(64)}) is None


def test_nothing_that_helps_means_no_weight_at_all():
    train = _examples(4, 0, informative="nothing")
    val = _examples(3, 1, informative="nothing")
    heads = fit_fusion(train, val, CLASSES, None)
    assert heads.used == []
    assert heads.logits(None, val[0].features) is None


def test_heads_save_and_reload_with_the_same_scores(tmp_path):
    train, val = _examples(5, 0), _examples(3, 1)
    heads = fit_fusion(train, val, CLASSES, [torch.randn(3) for _ in val])
    assert "tactile_raw" in heads.heads
    info = {"task": "defect", "classes": CLASSES, "temperature": 1.0, "fusion": heads.save(tmp_path)}
    (tmp_path / "vitatouch_task.json").write_text(json.dumps(info))
    back = read_fusion(tmp_path)
    assert back.weights == heads.weights and back.classes == CLASSES
    for e in _examples(2, 5):
        scores = torch.randn(3)
        assert torch.allclose(heads.logits(scores, e.features), back.logits(scores, e.features))
    # A fusion that names a head whose file is gone is refused in one line.
    (tmp_path / HEADS_FILE).unlink()
    with pytest.raises(VitaTouchError, match="missing"):
        read_fusion(tmp_path)
    with pytest.raises(VitaTouchError, match="negative"):
        HeadSet.load(tmp_path, {"classes": CLASSES, "weights": {"llm": -1.0}})


def test_the_fusion_scores_only_pairs_like_those_it_was_fitted_on():
    train, val = _examples(5, 0), _examples(3, 1)
    heads = fit_fusion(train, val, CLASSES, None)
    assert heads.modalities == ("vision", "tactile") and heads.needs() == {"tactile_raw"}
    pair = _examples(1, 7)[0]
    both = ("vision", "tactile")
    assert heads.covers(both, pair.features) and heads.logits(None, pair.features, both) is not None
    # A weighted head's feature missing (a pair without touch): not covered, the LLM answers.
    no_touch = {k: v for k, v in pair.features.items() if k != "tactile_raw"}
    assert not heads.covers(("vision",), no_touch) and heads.logits(None, no_touch, ("vision",)) is None
    # The shared-space head reads a pair's joint embedding: one image's embedding is not covered.
    shared = fit_fusion(_examples(5, 0, informative="shared"), _examples(3, 1, informative="shared"),
                        CLASSES, None)  # fmt: skip
    assert shared.needs() == {"shared"}
    assert shared.covers(both, pair.features) and not shared.covers(("vision",), pair.features)


def test_heads_that_do_not_fit_their_classes_or_hold_non_finite_values_are_refused(tmp_path):
    heads = fit_fusion(_examples(5, 0), _examples(3, 1), CLASSES, None)
    info = heads.save(tmp_path)
    with pytest.raises(VitaTouchError, match="negative or undefined"):
        HeadSet.load(tmp_path, {**info, "weights": {"tactile_raw": float("inf")}})
    with pytest.raises(VitaTouchError, match="one output per class"):
        HeadSet.load(tmp_path, {**info, "classes": CLASSES[:2]})
    from safetensors.torch import load_file, save_file

    t = load_file(str(tmp_path / HEADS_FILE))
    t["tactile_raw.bias"][0] = float("nan")
    save_file(t, str(tmp_path / HEADS_FILE))
    with pytest.raises(VitaTouchError, match="not finite"):
        HeadSet.load(tmp_path, info)


def _parts(n_parts: int, touches: int, seed: int) -> list[Example]:
    """Parts of the three classes, several touches each: the photo (``vision``) is the same
    part's every time and says nothing of the class; the touch (``tactile_raw``) says a little."""
    rng = np.random.default_rng(seed)
    centres = np.random.default_rng(99).normal(0, 1, (len(CLASSES), 64))
    out = []
    for p in range(n_parts):
        ci = p % len(CLASSES)
        look = rng.normal(0, 1, 64)  # this part's photo, whatever its class
        for t in range(touches):
            feats = {
                "vision": torch.from_numpy(look + 0.01 * rng.normal(0, 1, 64)).float(),
                "tactile_raw": torch.from_numpy(0.5 * centres[ci] + rng.normal(0, 1, 64)).float(),
            }
            part = (seed, p)
            out.append(
                Example(
                    (part, t),
                    CLASSES[ci],
                    torch.zeros(2, 4),
                    torch.zeros(4),
                    ("vision", "tactile"),
                    feats,
                    group=part,
                )
            )
    return out


def test_the_folds_keep_a_parts_touches_together_so_knowing_a_part_by_sight_earns_nothing():
    train, val = _parts(15, 3, 0), _parts(6, 3, 1)
    heads = fit_fusion(train, val, CLASSES, None)
    assert heads.report["vision"]["cv_by"] == "part"
    # Out of part, the photo is chance: it gets no weight; the touch does.
    assert heads.report["vision"]["cv_accuracy"] < 0.6 and heads.weights["vision"] == 0
    assert heads.weights["tactile_raw"] > 0
    # The same examples with no part known are folded over examples: the photo then reads each
    # part's label back from its other touches, and looks like the best head there is.
    for e in [*train, *val]:
        e.group = None
    flattered = fit_fusion(train, val, CLASSES, None)
    assert flattered.report["vision"]["cv_by"] == "example"
    assert flattered.report["vision"]["cv_accuracy"] > 0.8


def test_a_class_on_fewer_than_three_parts_is_folded_over_examples():
    train = [e for e in _parts(12, 3, 0) if e.label != "Dent" or e.group in {(0, 2), (0, 5)}]
    val = _parts(3, 3, 1)
    # Dent on three parts (two in training, one in validation): folded by part.
    assert fit_fusion(train, val, CLASSES, None).report["tactile_raw"]["cv_by"] == "part"
    # On two: each fold's heads would learn Dent from one part; folded over examples instead.
    val = [e for e in val if e.label != "Dent"]
    assert fit_fusion(train, val, CLASSES, None).report["tactile_raw"]["cv_by"] == "example"


def test_a_component_the_refit_leaves_with_next_to_no_weight_gets_none(monkeypatch):
    import finetune.heads as fitting

    def weigh(parts, y, penalty=fitting.PENALTY):  # as a fit can leave it: one head at 1e-5
        return {n: (1e-5 if n == "vision" else 2.0) for n in parts}

    monkeypatch.setattr(fitting, "fit_weights", weigh)
    heads = fit_fusion(_examples(5, 0), _examples(3, 1), CLASSES, None)
    assert heads.weights["vision"] == 0 and "vision" not in heads.heads and "vision" not in heads.needs()
    assert heads.report["vision"]["weight"] == 0 and heads.weights["tactile_raw"] == 2.0


def _log_probs(y: torch.Tensor, right: float, seed: int) -> torch.Tensor:
    """A component's log-probabilities (N, 3) that put ``right`` on the true class of a random
    share ``right`` of the examples and spread the rest: about ``right`` accurate."""
    g = torch.Generator().manual_seed(seed)
    p = torch.full((len(y), 3), 1e-3)
    hit = torch.rand(len(y), generator=g) < right
    guess = torch.where(hit, y, (y + 1 + torch.randint(0, 2, (len(y),), generator=g)) % 3)
    p[torch.arange(len(y)), guess] = 0.8
    return torch.log(p / p.sum(1, keepdim=True))


def test_the_heads_are_weighed_together_and_a_useless_one_gets_exactly_nothing():
    from finetune.heads import MAX_WEIGHT, fit_weights

    y = torch.arange(60) % 3
    good, fair = _log_probs(y, 0.95, 1), _log_probs(y, 0.8, 2)
    flat = torch.full((60, 3), -np.log(3.0))  # a head that learnt nothing: chance everywhere
    w = fit_weights({"good": good, "fair": fair, "flat": flat}, y)
    assert w["flat"] == 0.0  # its price is never paid back: exactly 0, not a small number
    assert w["good"] > w["fair"] > 0.0 and w["good"] <= MAX_WEIGHT
    assert fit_weights({}, y) == {}


def test_a_head_of_noise_beside_a_good_one_gets_exactly_nothing():
    from finetune.heads import fit_weights

    y = torch.arange(600) % 3
    g = torch.Generator().manual_seed(5)
    noise = torch.log_softmax(torch.randn(600, 3, generator=g), dim=1)
    w = fit_weights({"good": _log_probs(y, 0.9, 4), "noise": noise}, y)
    assert w["noise"] == 0.0 and w["good"] > 0.0


def test_the_fusion_survives_log_probabilities_of_minus_infinity():
    from finetune.heads import fit_weights

    y = torch.arange(30) % 3
    sure = _log_probs(y, 1.0, 6)
    broken = torch.full((30, 3), float("-inf"))
    broken[:, 0] = 0.0  # always class 0, with certainty
    w = fit_weights({"sure": sure, "broken": broken}, y)
    assert all(np.isfinite(v) for v in w.values()) and w["broken"] == 0.0 and w["sure"] > 0


def test_the_price_holds_a_separable_splits_weight_back():
    from finetune.heads import fit_weights

    y = torch.arange(60) % 3
    # The price holds a separable split's weight back: the same fit without it goes further.
    sure = _log_probs(y, 1.0, 3)
    assert fit_weights({"good": sure}, y)["good"] < fit_weights({"good": sure}, y, penalty=0.0)["good"]


# -- issue 48: nested selection over parts, and a run that changes nothing says so -------------


def test_nested_selection_scores_every_example_out_of_its_part_and_the_best_component_carries_it(monkeypatch):
    """On real presses the fusion's price left every head at 0 (the LLM alone, at chance) while
    the touch head's cross-validation by part said 0.83. Each rule is judged by nested
    cross-validation over parts; where the price leaves nothing, the best component alone wins
    and carries the weight."""
    import finetune.heads as fitting

    train, val = _parts(15, 3, 0), _parts(6, 3, 1)
    monkeypatch.setattr(fitting, "_stack", lambda parts, y: {})  # a price no head paid: nothing
    heads = fit_fusion(train, val, CLASSES, None)
    sel = heads.report["selection"]
    assert sel["by"] == "part" and sel["rule"] == "best" and sel["n"] == len(train) + len(val)
    assert sel["nested"]["stack"]["cv_balanced"] == pytest.approx(1 / 3, abs=0.01)  # no weight: chance
    assert sel["nested"]["best"]["cv_balanced"] > 0.6
    assert heads.used == ["tactile_raw"]  # the touch, not the photo that knows each part by sight


def test_the_nested_figures_come_from_heads_that_never_saw_the_scored_part():
    from finetune.heads import nested_selection

    pool = _parts(18, 3, 0)
    for e in pool:  # the label can only be read back from the part itself
        e.features = {"vision": e.features["vision"]}
    from finetune.heads import fit_heads

    _, oof, _, _ = fit_heads(pool, CLASSES, components=["vision"])
    nested = nested_selection(pool, CLASSES, oof)
    assert nested["by"] == "part"
    assert nested["figures"]["best"]["cv_balanced"] < 0.6  # knowing a part earns nothing out of it


def test_a_run_that_reads_nothing_or_does_no_better_than_before_says_so():
    from finetune.evaluation import beats_chance, no_gain

    half = {"per_class_recall": {"Hard": 0.5, "Soft": 0.5}}
    good = {"per_class_recall": {"Hard": 0.9, "Soft": 0.8}, "val_n": 10}
    report = {"selection": {"rule": "best", "n": 30, "nested": {"best": {"cv_balanced": 0.55}}},
              "llm": {"val_accuracy": 0.6}}  # fmt: skip
    found = no_gain(half, {**half, "val_n": 10}, report, 2)
    assert "better than chance on parts it did not see" in found["why"]
    assert "does not beat before" in found["why"]
    assert any("more parts" in a for a in found["advice"]) and any("force" in a for a in found["advice"])
    skilled = {**report, "selection": {**report["selection"], "nested": {"best": {"cv_balanced": 0.85}}}}
    assert no_gain(half, good, skilled, 2) is None
    assert "does not beat before" in no_gain(good, {**half, "val_n": 10}, skilled, 2)["why"]
    assert not beats_chance(0.6, 20, 2) and beats_chance(0.75, 30, 2) and not beats_chance(None, 30, 2)


def test_an_adapter_fitted_before_the_imprint_grew_reads_its_first_features_and_others_stay_exact():
    """The imprint's list only grows (issue 48 added its shape): an adapter a station registered
    before reads the first features, which keep their meaning; another feature of a width its
    head was not fitted on is not covered (the LLM answers) rather than crashing."""
    from vitatouch.press import CONTACT_FEATURES

    old = _examples(6, 0, informative="imprint")
    for e in old:
        e.features["imprint"] = e.features["imprint"][:8]  # the list as it was
    heads = fit_fusion(old[:12], old[12:], CLASSES, None)
    assert heads.needs() == {"imprint"} and heads.heads["imprint"].mean.shape == (8,)
    pair = _examples(1, 7, informative="imprint")[0]
    grown = torch.cat([pair.features["imprint"][:8], torch.randn(len(CONTACT_FEATURES) - 8)])
    was = heads.logits(None, {"imprint": pair.features["imprint"][:8]}, ("vision", "tactile"))
    now = heads.logits(None, {"imprint": grown}, ("vision", "tactile"))
    assert now is not None and torch.allclose(was, now)
    # A head that is not of a growing list and a feature of another width: not covered.
    raw = fit_fusion(_examples(5, 0), _examples(3, 1), CLASSES, None)
    wide = {**pair.features, "tactile_raw": torch.randn(65)}
    assert (
        not raw.covers(("vision", "tactile"), wide) and raw.logits(None, wide, ("vision", "tactile")) is None
    )
