"""Fitting an adapter's few-shot heads and the fusion that weighs them (stage 3 beyond LoRA).

Each feature component (:data:`vitatouch.heads.FEATURES`) gets an L2-regularised multinomial
logistic regression on its standardised features, its strength chosen by the out-of-fold
log-loss over every labelled example of the run. The fusion weighs all the heads at once:
non-negative weights minimising the out-of-fold log-loss of ``softmax(sum_c w_c log p_c)`` plus
an L1 price on every weight (:data:`PENALTY`), so a head that does not take more off the
log-loss than it costs gets a weight of exactly 0. Every component's own
accuracy and log-loss are recorded with the weights chosen. The folds are over parts
(:attr:`finetune.lora.Example.group`): a part's touches never fall on both sides of a fold, where
a head that knows the part by sight (its photo is the same in every touch) would read its label
back instead of the class. Where a class has fewer than three parts they are over examples.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from finetune.lora import Example
from vitatouch.familiarity import fit_familiarity
from vitatouch.fitting import fit_logistic
from vitatouch.fitting import fit_weights as _fit_weights
from vitatouch.heads import FEATURES, HeadSet, LinearHead

STRENGTHS = (0.1, 1.0)  # sklearn's C (inverse L2 strength) tried on each head
# The price of a unit of weight, in nats of log-loss per example: a component earns its weight
# only where it lowers the fused log-loss by more (the heads out of fold, and the LLM's refit
# on validation alike). How it was chosen: docs/adaptation.md#the-fusion.
PENALTY = 0.03
MIN_GAIN = 0.01  # nats per validation example the LLM must take off the log-loss to join
MAX_WEIGHT = 8.0
MIN_WEIGHT = 1e-3  # a weight under this after the refit is taken as none
MIN_PARTS = 3  # parts every class needs for the out-of-fold fits to be folded by part


def _matrix(examples: Sequence[Example], name: str) -> np.ndarray | None:
    if not examples or any(name not in e.features for e in examples):
        return None
    return torch.stack([e.features[name].float() for e in examples]).numpy()


def fit_head(x: np.ndarray, y: np.ndarray, n_classes: int, c: float, seed: int = 0) -> LinearHead:
    """A logistic head on standardised ``x`` (:func:`vitatouch.fitting.fit_logistic`, its
    strength the same at any width); a class absent from ``y`` gets a large negative bias."""
    mean, scale, weight, bias = fit_logistic(x, y, n_classes, c, seed=seed)
    return LinearHead(*(torch.from_numpy(np.asarray(v, np.float32)) for v in (mean, scale, weight, bias)))


def _nll(logp: torch.Tensor, y: torch.Tensor) -> float:
    return float(torch.nn.functional.cross_entropy(logp, y))


def _accuracy(logp: torch.Tensor, y: torch.Tensor) -> float:
    return float((logp.argmax(dim=1) == y).float().mean())


def fit_weights(
    parts: Mapping[str, torch.Tensor], y: torch.Tensor, penalty: float = PENALTY
) -> dict[str, float]:
    """The heads' weights: :func:`vitatouch.fitting.fit_weights` at the heads' price
    (:data:`PENALTY`) and bound (:data:`MAX_WEIGHT`)."""
    return _fit_weights(parts, y, penalty, max_weight=MAX_WEIGHT)


def folds(
    y: np.ndarray, groups: Sequence, seed: int, max_folds: int = 5
) -> tuple[list[tuple[np.ndarray, np.ndarray]], str]:
    """Out-of-fold splits of the examples (class indices ``y``, the part of each in ``groups``)
    and what they are over: grouped by part and stratified by class, as many folds (at most
    ``max_folds``) as the class on fewest parts allows; where a class has fewer than
    :data:`MIN_PARTS` parts, stratified over examples instead (as many as its fewest examples
    allow). No folds where neither gives two."""
    from sklearn.model_selection import StratifiedGroupKFold, StratifiedKFold

    if not len(y):
        return [], "none"
    codes = {g: i for i, g in enumerate(dict.fromkeys(groups))}
    g = np.array([codes[x] for x in groups])
    classes = np.unique(y)
    n = min(max_folds, min(len(np.unique(g[y == c])) for c in classes))
    # Two parts a class would leave each fold's heads one part to learn from, half the
    # examples: too few to judge a head by (a real billet set's heads all looked useless so),
    # and every example a part of its own is folding over examples anyway.
    if n >= MIN_PARTS and len(codes) < len(y):
        cv = StratifiedGroupKFold(n_splits=n, shuffle=True, random_state=seed)
        return list(cv.split(np.zeros(len(y)), y, g)), "part"
    n = min(max_folds, min(int((y == c).sum()) for c in classes))
    if n < 2:
        return [], "none"
    return list(
        StratifiedKFold(n_splits=n, shuffle=True, random_state=seed).split(np.zeros(len(y)), y)
    ), "example"


def _stack(parts: Mapping[str, torch.Tensor], y: torch.Tensor) -> dict[str, float]:
    """The heads' weights, all fitted at once (:func:`fit_weights`); those under
    :data:`MIN_WEIGHT` are left out."""
    if not parts:
        return {}
    return {n: w for n, w in fit_weights(parts, y).items() if w >= MIN_WEIGHT}


RULES = ("stack", "forward", "equal")


def weigh(oof: Mapping[str, torch.Tensor], y: torch.Tensor, rule: str = "stack") -> dict[str, float]:
    """The heads' fusion weights from their out-of-fold log-probabilities, by ``rule``:
    ``stack``, what adaptation uses (all at once with a price, :func:`_stack`); ``forward``, the
    rule before 2026-12-22 (added one at a time while the log-loss falls by :data:`MIN_GAIN`);
    ``equal``, every head alike (no fit: the reference a rule has to beat). For
    ``vitatouch bench fusion``, which holds them against each other."""
    if rule == "stack":
        return _stack(oof, y)
    if rule == "forward":
        if not oof:
            return {}
        chance = math.log(next(iter(oof.values())).shape[1])  # the bar: the log-loss of chance
        return _forward(oof, y, {}, chance, list(oof), penalty=0.0)[0]  # as it was: no price
    if rule == "equal":
        return {n: 1.0 for n in oof}
    raise ValueError(f"unknown fusion rule {rule!r}: {', '.join(RULES)}")


def _forward(
    parts: Mapping[str, torch.Tensor],
    y: torch.Tensor,
    start: dict,
    bar: float,
    names,
    penalty: float = PENALTY,
):
    """Add components of ``names`` to ``start`` while the log-loss falls by :data:`MIN_GAIN`,
    every weight refitted (at ``penalty``, :func:`fit_weights`) at each addition."""
    chosen, current = dict(start), bar
    while True:
        best_gain, best = 0.0, None
        for name in names:
            if name in chosen:
                continue
            trial = [*chosen, name]
            w = fit_weights({n: parts[n] for n in trial}, y, penalty)
            gain = current - _nll(sum(w[n] * parts[n] for n in trial), y)
            if gain > best_gain + 1e-9:
                best_gain, best = gain, (w, current - gain)
        if best is None or best_gain < MIN_GAIN:
            return chosen, current
        chosen, current = best


def fit_heads(
    pool: Sequence[Example],
    classes: Sequence[str],
    *,
    components: Sequence[str] = FEATURES,
    seed: int = 0,
    n_val: int = 0,
) -> tuple[dict[str, LinearHead], dict[str, torch.Tensor], dict[str, dict], torch.Tensor]:
    """A head per feature component on every example of ``pool`` (its last ``n_val`` are the
    run's validation examples, reported apart), its strength chosen by the out-of-fold log-loss.
    Returns the heads, each one's out-of-fold log-probabilities (N, C), the report of each
    (accuracies, log-loss, strength, what the folds were over) and the class index of every
    example."""
    classes = list(classes)
    index = {c: i for i, c in enumerate(classes)}
    y_pool = np.array([index[e.label] for e in pool])
    is_val = np.arange(len(pool)) >= len(pool) - n_val
    groups = [e.group if e.group is not None else ("example", i) for i, e in enumerate(pool)]
    folds_, folds_by = folds(y_pool, groups, seed)
    heads: dict[str, LinearHead] = {}
    oof: dict[str, torch.Tensor] = {}
    report: dict[str, dict] = {}
    for name in components:
        x = _matrix(pool, name)
        if x is None or not folds_:
            continue
        best = None
        for c in STRENGTHS:
            logp = torch.zeros(len(pool), len(classes))
            for tr, te in folds_:
                logp[te] = fit_head(x[tr], y_pool[tr], len(classes), c, seed).log_probs(
                    torch.from_numpy(x[te])
                )
            nll = _nll(logp, torch.from_numpy(y_pool))
            if best is None or nll < best[0] - 1e-6:
                best = (nll, c, logp)
        nll, c, logp = best
        heads[name] = fit_head(x, y_pool, len(classes), c, seed)
        oof[name] = logp
        report[name] = {
            **(
                {"val_accuracy": round(_accuracy(logp[is_val], torch.from_numpy(y_pool[is_val])), 4)}
                if n_val
                else {}
            ),
            "cv_accuracy": round(_accuracy(logp, torch.from_numpy(y_pool)), 4),
            "cv_balanced": round(_balanced(logp, torch.from_numpy(y_pool)), 4),
            "cv_nll": round(nll, 4),
            "cv_by": folds_by,  # what the out-of-fold figures were split over: part or example
            "C": c,
        }
    return heads, oof, report, torch.from_numpy(y_pool)


def _balanced(logp: torch.Tensor, y: torch.Tensor) -> float:
    """Balanced accuracy (the mean of the per-class recalls of the classes present)."""
    pred = logp.argmax(dim=1)
    recalls = [float((pred[y == c] == c).float().mean()) for c in torch.unique(y)]
    return sum(recalls) / len(recalls) if recalls else float("nan")


#: How the heads' weights may be chosen: all at once with a price (:func:`_stack`), or the one
#: component whose out-of-fold score is best, alone. Which rule a run uses is chosen by nested
#: cross-validation over parts (:func:`nested_selection`): the best alone where it is better.
SELECTION_RULES = ("stack", "best")


def _rule_weights(rule: str, oof: Mapping[str, torch.Tensor], y: torch.Tensor) -> dict[str, float]:
    """The heads' weights by ``rule`` from their out-of-fold log-probabilities: ``stack``, all
    at once with the L1 price; ``best``, the component with the best out-of-fold balanced
    accuracy (then log-loss) alone, its weight fitted without a price (its temperature)."""
    if not oof:
        return {}
    if rule == "stack":
        return _stack(oof, y)
    name = min(oof, key=lambda n: (-_balanced(oof[n], y), _nll(oof[n], y)))
    w = fit_weights({name: oof[name]}, y, penalty=0.0)[name]
    return {name: w} if w >= MIN_WEIGHT else {}


def nested_selection(
    pool: Sequence[Example],
    classes: Sequence[str],
    oof: Mapping[str, torch.Tensor],
    *,
    seed: int = 0,
) -> dict:
    """Which weighing rule (:data:`SELECTION_RULES`) the heads get, judged out of fold over
    parts at both levels: each head's log-probabilities of an example come from the head fitted
    without that example's part (``oof``, :func:`fit_heads`), and each rule's weights for the
    examples of a fold are fitted on the other folds' alone, by the same folds. So every example
    is scored by heads and weights that never saw its part, and the figure of the rule chosen is
    what the heads' fusion does on parts it did not see. (The heads' strengths are chosen on all
    folds: two values, a small freedom beside the weights'.)

    Returns ``{"rule", "by": "part"|"example"|"none", "figures": {rule: {"cv_accuracy",
    "cv_balanced", "cv_nll"}}}`` (rule ``stack`` with no figures where there are too few
    examples to fold)."""
    classes = list(classes)
    index = {c: i for i, c in enumerate(classes)}
    y = np.array([index[e.label] for e in pool])
    groups = [e.group if e.group is not None else ("example", i) for i, e in enumerate(pool)]
    folds_, by = folds(y, groups, seed)
    if not folds_ or not oof:
        return {"rule": "stack", "by": by if folds_ else "none", "figures": {}}
    yt = torch.from_numpy(y)
    fused = {rule: torch.zeros(len(pool), len(classes)) for rule in SELECTION_RULES}
    for tr, te in folds_:
        rest = {n: v[tr] for n, v in oof.items()}
        for rule in SELECTION_RULES:
            w = _rule_weights(rule, rest, yt[tr])
            if w:
                fused[rule][te] = sum(weight * oof[n][te] for n, weight in w.items())
    figures = {
        rule: {
            "cv_accuracy": round(_accuracy(lp, yt), 4),
            "cv_balanced": round(_balanced(lp, yt), 4),
            "cv_nll": round(_nll(torch.log_softmax(lp, dim=1), yt), 4),
        }
        for rule, lp in fused.items()
    }
    # The best component alone only where it reads more parts right: on a tie the weights stay
    # spread (a lone head that separates the training parts perfectly gets the largest weight
    # there is, and on real billets missed frames the spread weights read).
    rule = "best" if figures["best"]["cv_balanced"] > figures["stack"]["cv_balanced"] + 1e-9 else "stack"
    return {"rule": rule, "by": by, "figures": figures}


def fit_fusion(
    train: Sequence[Example],
    val: Sequence[Example],
    classes: Sequence[str],
    llm_val_scores: Sequence[torch.Tensor] | None,
    *,
    components: Sequence[str] = FEATURES,
    seed: int = 0,
) -> HeadSet:
    """Fit a head per feature component and the fusion's weights.

    The heads learn from every labelled example the run has (``train`` and ``val``): each
    component's strength and its worth are judged on out-of-fold predictions over them, the
    heads' weights are fitted on those all at once (:func:`_stack`), and the final heads are
    fitted on all of them. The LLM was trained on ``train``, so its honest scores are ``val``'s alone
    (``llm_val_scores``, or None to fuse the heads alone): it joins the heads, with every weight
    refitted, only where that lowers the log-loss on ``val``.
    """
    classes = list(classes)
    pool = [*train, *val]
    is_val = np.arange(len(pool)) >= len(train)
    heads, oof, report, y_all = fit_heads(pool, classes, components=components, seed=seed, n_val=len(val))
    # The heads, weighed on every example's out-of-fold prediction, by the rule that nested
    # cross-validation over parts found best (all at once, or the best component alone).
    nested = nested_selection(pool, classes, oof, seed=seed)
    chosen = _rule_weights(nested["rule"], oof, y_all)
    report["selection"] = {
        "rule": nested["rule"],
        "by": nested["by"],
        "n": len(pool),
        "parts": len({e.group if e.group is not None else ("example", i) for i, e in enumerate(pool)}),
        "nested": nested["figures"],
    }
    y_va = y_all[is_val]
    parts_val = {n: v[is_val] for n, v in oof.items()}
    if llm_val_scores is not None and len(llm_val_scores) == len(val) and len(val):
        logp = torch.log_softmax(torch.stack([torch.as_tensor(s).float() for s in llm_val_scores]), dim=1)
        parts_val["llm"] = logp
        report["llm"] = {
            "val_accuracy": round(_accuracy(logp, y_va), 4),
            "val_nll": round(_nll(logp, y_va), 4),
        }
    if len(val):
        # The LLM joins only if it helps on validation, where its scores are honest; the
        # weights are refitted there with it.
        bar = _nll(sum(chosen[n] * parts_val[n] for n in chosen), y_va) if chosen else math.log(len(classes))
        with_llm, _ = _forward(parts_val, y_va, chosen, bar, ["llm"] if "llm" in parts_val else [])
        # A refit on validation alone may gain by moving the heads' weights with the LLM's
        # left at 0: that is no reason to trade the out-of-fold weights for those.
        if with_llm.get("llm", 0.0) >= MIN_WEIGHT:
            chosen = with_llm
    # A refit can leave a component added earlier with a weight of next to nothing: it changes
    # no score, but a pair would need its feature and the run would name it. It gets none.
    chosen = {n: w for n, w in chosen.items() if w >= MIN_WEIGHT}
    weights = {n: float(chosen.get(n, 0.0)) for n in (*oof, *(["llm"] if "llm" in report else []))}
    for name in report:
        if name != "selection":
            report[name]["weight"] = weights.get(name, 0.0)
    if chosen and len(val):
        fused = sum(chosen[n] * parts_val[n] for n in chosen)
        report["fused"] = {
            "val_accuracy": round(_accuracy(fused, y_va), 4),
            "val_nll": round(_nll(fused, y_va), 4),
        }
    # The images the examples had (the fusion scores pairs like them; see HeadSet.covers).
    modalities = tuple(m for m in ("vision", "tactile") if all(m in e.modalities for e in pool))
    kept = {n: h for n, h in heads.items() if weights.get(n, 0) > 0}
    return HeadSet(classes, kept, weights, report, modalities)


def _llm_joins(
    heads_w: dict[str, float], parts: Mapping[str, torch.Tensor], y: torch.Tensor, n_classes: int
) -> dict[str, float]:
    """The heads' weights ``heads_w`` with the LLM's (``parts["llm"]``) added, every weight
    refitted, where that lowers the log-loss of ``parts`` by :data:`MIN_GAIN` an example;
    weights under :data:`MIN_WEIGHT` left out."""
    chosen = dict(heads_w)
    if "llm" in parts and len(y):
        bar = _nll(sum(chosen[n] * parts[n] for n in chosen), y) if chosen else math.log(n_classes)
        with_llm, _ = _forward(parts, y, chosen, bar, ["llm"])
        # A refit may gain by moving the heads' weights with the LLM's left at 0: that is no
        # reason to trade the out-of-fold weights for those.
        if with_llm.get("llm", 0.0) >= MIN_WEIGHT:
            chosen = with_llm
    return {n: w for n, w in chosen.items() if w >= MIN_WEIGHT}


def fit_fusion_cv(
    pool: Sequence[Example],
    classes: Sequence[str],
    llm_scores: Sequence[torch.Tensor],
    outer: Sequence[tuple[np.ndarray, np.ndarray]],
    *,
    components: Sequence[str] = FEATURES,
    seed: int = 0,
) -> tuple[HeadSet, torch.Tensor]:
    """The fusion of an adaptation whose every example trains it (issue 48, "K means K"): the
    heads on the frozen features out of fold over parts (:func:`fit_heads`), the adapted LLM's
    scores out of fold too (``llm_scores``: each example's raw class scores from a LoRA trained
    without its part, on the folds ``outer``), the heads' rule chosen by
    :func:`nested_selection`, and the LLM joining where it lowers the out-of-fold log-loss.
    Every weight is thus fitted on scores of models that never saw the part they score.

    Returns the :class:`HeadSet` (its heads fitted on every example) and the fused
    log-probabilities of each example with the weights nested: an example of outer fold ``f``
    is fused with weights fitted on the other folds' scores alone (the LLM's alone where no
    component has weight), so the run's "after" is that of parts no part of the fit saw."""
    classes = list(classes)
    heads, oof, report, y = fit_heads(pool, classes, components=components, seed=seed)
    nested = nested_selection(pool, classes, oof, seed=seed)
    rule = nested["rule"]
    # The physical parts (a class folded over its examples has a group an example, not a part):
    # the count no_gain judges the figures' noise by.
    parts_of = {
        e.part if e.part is not None else e.group if e.group is not None else ("example", i)
        for i, e in enumerate(pool)
    }
    report["selection"] = {
        "rule": rule,
        "by": nested["by"],
        "n": len(pool),
        "parts": len(parts_of),
        "nested": nested["figures"],
    }
    parts = dict(oof)
    llm = torch.log_softmax(torch.stack([torch.as_tensor(s).float() for s in llm_scores]), dim=1)
    parts["llm"] = llm
    report["llm"] = {
        "cv_accuracy": round(_accuracy(llm, y), 4),
        "cv_balanced": round(_balanced(llm, y), 4),
        "cv_nll": round(_nll(llm, y), 4),
        "cv_folds": len(outer),
    }

    def weights_on(idx: np.ndarray) -> dict[str, float]:
        sub = {n: v[idx] for n, v in parts.items()}
        heads_w = _rule_weights(rule, {n: v for n, v in sub.items() if n != "llm"}, y[idx])
        return _llm_joins(heads_w, sub, y[idx], len(classes))

    chosen = weights_on(np.arange(len(pool)))
    fused = torch.zeros(len(pool), len(classes))
    for tr, te in outer:
        w = weights_on(np.asarray(tr))
        fused[te] = sum(w[n] * parts[n][te] for n in w) if w else llm[te]
    weights = {n: float(chosen.get(n, 0.0)) for n in parts}
    for name in report:
        if name != "selection":
            report[name]["weight"] = weights.get(name, 0.0)
    report["fused"] = {
        "cv_accuracy": round(_accuracy(fused, y), 4),
        "cv_balanced": round(_balanced(fused, y), 4),
        "cv_nll": round(_nll(torch.log_softmax(fused, dim=1), y), 4),
    }
    modalities = tuple(m for m in ("vision", "tactile") if all(m in e.modalities for e in pool))
    kept = {n: h for n, h in heads.items() if weights.get(n, 0) > 0}
    return HeadSet(classes, kept, weights, report, modalities), fused


def fit_adapter(
    engine,
    clean_llm,
    train: Sequence[Example],
    val: Sequence[Example],
    task: str,
    classes: Sequence[str],
    folder,
    settings=None,
    *,
    extra: Mapping | None = None,
):
    """Outside the job runner (benchmarks): LoRA on the clean LLM, the temperature and the
    fusion fitted on ``val``, everything written to ``folder``, and the adapter left active on
    ``engine``. Returns (the LoRA run's result, the temperature, the :class:`HeadSet`)."""
    import shutil

    from finetune.lora import LoraSettings, train_lora

    model = engine.model
    engine.set_adapter(None)
    shutil.rmtree(folder, ignore_errors=True)  # nothing of an earlier fit in a reused folder
    served, model.llm = model.llm, clean_llm
    try:
        result = train_lora(model, train, val, task, classes, folder, settings or LoraSettings())
    finally:
        model.llm = served
    engine.set_adapter(folder, adapter_id=str(folder))
    raw, truth = validation_scores(result, val, classes)
    temperature, heads = finish_adapter(
        engine, folder, train, val, raw, truth, task, classes, seed=getattr(settings, "seed", 0),
        adapter_id=str(folder), **(extra or {}),
    )  # fmt: skip
    return result, temperature, heads


def validation_scores(result, val: Sequence[Example], classes: Sequence[str]):
    """The adapted LLM's raw class scores of the validation examples, as training scored them
    (:attr:`finetune.lora.TrainResult.val_scores`, the engine's scores without a second pass),
    and their true class indices: what :func:`finish_adapter` fits the temperature and the
    fusion on."""
    if len(result.val_scores) != len(val):
        raise ValueError("the training run scored other validation examples")
    return list(result.val_scores), [list(classes).index(e.label) for e in val]


def finish_adapter(
    engine,
    folder,
    train: Sequence[Example],
    val: Sequence[Example],
    raw: Sequence[torch.Tensor],
    truth: Sequence[int],
    task: str,
    classes: Sequence[str],
    *,
    seed: int = 0,
    fuse: bool = True,
    adapter_id: str,
    **extra,
):
    """After LoRA: the confidence temperature from the adapted LLM's validation scores (``raw``,
    ``truth``), the heads and their fusion (unless ``fuse`` is False or there is no validation),
    the familiarity references of the examples' images, ``vitatouch_task.json`` written with
    ``extra``, and the finished adapter put on ``engine``
    as chat will load it. Returns (the temperature, the :class:`HeadSet` or None)."""
    from finetune.lora import fit_temperature

    temperature = fit_temperature(raw, truth)
    heads = fit_fusion(train, val, classes, raw, seed=seed) if fuse and val else None
    write_adapter(
        engine, folder, [*train, *val], task, classes, temperature, heads, adapter_id=adapter_id, **extra
    )
    return temperature, heads


def write_adapter(
    engine,
    folder,
    examples: Sequence[Example],
    task: str,
    classes: Sequence[str],
    temperature: float,
    heads: HeadSet | None,
    *,
    adapter_id: str,
    **extra,
) -> None:
    """Write what goes beside the LoRA weights in ``folder``: the fusion (``heads``), the
    familiarity references of ``examples``' images, ``vitatouch_task.json`` with the temperature
    and ``extra``; then put the finished adapter on ``engine`` as chat will load it."""
    from finetune.lora import write_task_info

    saved = {"fusion": heads.save(folder)} if heads is not None else {}
    # What the adapter was fitted on, so its sensor and product become familiar (thresholds
    # out of fold: every labelled example is part of the fit).
    known = fit_familiarity([e.features for e in examples], source="adapter")
    if known is not None:
        saved["familiarity"] = known.save(folder)
    write_task_info(folder, task=task, classes=classes, temperature=temperature, **extra, **saved)
    engine.set_adapter(folder, adapter_id=adapter_id)
