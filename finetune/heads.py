"""Fitting an adapter's few-shot heads and the fusion that weighs them (stage 3 beyond LoRA).

Each feature component (:data:`vitatouch.heads.FEATURES`) gets an L2-regularised multinomial
logistic regression on its standardised features of the training examples, its strength chosen
by the validation split's log-loss. The fusion then adds components one at a time, as long as
the validation log-loss of ``softmax(sum_c w_c log p_c)`` falls by a margin, with non-negative
weights refitted at each step; what never helped keeps a weight of 0. Every component's own
validation accuracy and log-loss are recorded with the weights chosen.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from finetune.lora import Example
from vitatouch.heads import FEATURES, HeadSet, LinearHead

STRENGTHS = (0.01, 0.1, 1.0)  # sklearn's C (inverse L2 strength) tried on each head
MIN_GAIN = 0.01  # nats per validation example a component must take off the log-loss to be added
MAX_WEIGHT = 8.0


def _matrix(examples: Sequence[Example], name: str) -> np.ndarray | None:
    if not examples or any(name not in e.features for e in examples):
        return None
    return torch.stack([e.features[name].float() for e in examples]).numpy()


def fit_head(x: np.ndarray, y: np.ndarray, n_classes: int, c: float, seed: int = 0) -> LinearHead:
    """A logistic head on standardised ``x``; a class absent from ``y`` gets a large negative bias."""
    from sklearn.linear_model import LogisticRegression

    mean = x.mean(axis=0)
    scale = x.std(axis=0) + 1e-6
    # Per-feature standardising, then one overall scale so the strength means the same for a
    # head of 2,560 features and one of 256.
    z = (x - mean) / scale / math.sqrt(x.shape[1])
    present = np.unique(y)
    weight = np.zeros((n_classes, x.shape[1]), np.float32)
    bias = np.full(n_classes, -30.0, np.float32)
    if len(present) == 1:
        bias[present[0]] = 0.0
    else:
        lr = LogisticRegression(C=c, max_iter=2000, random_state=seed)
        lr.fit(z, y)
        coef, icpt = lr.coef_, lr.intercept_
        if len(present) == 2 and coef.shape[0] == 1:  # sklearn's binary form: one row
            coef, icpt = np.vstack([-coef / 2, coef / 2]), np.array([-icpt[0] / 2, icpt[0] / 2])
        for row, cls in enumerate(lr.classes_):
            weight[cls], bias[cls] = coef[row], icpt[row]
    weight = weight / math.sqrt(x.shape[1])  # fold the overall scale into W
    return LinearHead(
        torch.from_numpy(mean.astype(np.float32)),
        torch.from_numpy(scale.astype(np.float32)),
        torch.from_numpy(weight),
        torch.from_numpy(bias),
    )


def _nll(logp: torch.Tensor, y: torch.Tensor) -> float:
    return float(torch.nn.functional.cross_entropy(logp, y))


def _accuracy(logp: torch.Tensor, y: torch.Tensor) -> float:
    return float((logp.argmax(dim=1) == y).float().mean())


def fit_weights(parts: Mapping[str, torch.Tensor], y: torch.Tensor) -> dict[str, float]:
    """Non-negative weights of the given log-probabilities (N, C) minimising the log-loss of
    their weighted sum, bounded so a separable validation split cannot run them away."""
    names = list(parts)
    stack = torch.stack([parts[n] for n in names])  # (M, N, C)
    raw = torch.zeros(len(names), requires_grad=True)
    opt = torch.optim.LBFGS([raw], lr=0.5, max_iter=100)

    def weights() -> torch.Tensor:
        return MAX_WEIGHT * torch.sigmoid(raw)

    def closure():
        opt.zero_grad()
        logits = (weights()[:, None, None] * stack).sum(0)
        loss = torch.nn.functional.cross_entropy(logits, y) + 1e-3 * (weights() ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return {n: round(float(w), 5) for n, w in zip(names, weights().detach(), strict=True)}


def fit_fusion(
    train: Sequence[Example],
    val: Sequence[Example],
    classes: Sequence[str],
    llm_val_scores: Sequence[torch.Tensor] | None,
    *,
    components: Sequence[str] = FEATURES,
    seed: int = 0,
) -> HeadSet:
    """Fit a head per feature component on ``train`` and the fusion weights on ``val``.

    ``llm_val_scores``: the adapted LLM's raw class scores of each validation example (the
    ``llm`` component), or None to fuse the heads alone.
    """
    classes = list(classes)
    index = {c: i for i, c in enumerate(classes)}
    y_tr = np.array([index[e.label] for e in train])
    y_va = torch.tensor([index[e.label] for e in val])
    heads: dict[str, LinearHead] = {}
    val_logp: dict[str, torch.Tensor] = {}
    report: dict[str, dict] = {}
    for name in components:
        x_tr, x_va = _matrix(train, name), _matrix(val, name)
        if x_tr is None or x_va is None:
            continue
        best = None
        for c in STRENGTHS:
            head = fit_head(x_tr, y_tr, len(classes), c, seed)
            logp = head.log_probs(torch.from_numpy(x_va))
            nll = _nll(logp, y_va)
            if best is None or nll < best[0] - 1e-6:
                best = (nll, c, head, logp)
        nll, c, head, logp = best
        heads[name], val_logp[name] = head, logp
        report[name] = {"val_accuracy": round(_accuracy(logp, y_va), 4), "val_nll": round(nll, 4), "C": c}
    if llm_val_scores is not None and len(llm_val_scores) == len(val):
        logp = torch.log_softmax(torch.stack([torch.as_tensor(s).float() for s in llm_val_scores]), dim=1)
        val_logp["llm"] = logp
        report["llm"] = {
            "val_accuracy": round(_accuracy(logp, y_va), 4),
            "val_nll": round(_nll(logp, y_va), 4),
        }
    # Forward selection: the chance log-loss (uniform over the classes) is the bar to beat.
    chosen: dict[str, float] = {}
    current = math.log(len(classes))
    while True:
        best_gain, best = 0.0, None
        for name in val_logp:
            if name in chosen:
                continue
            trial = [*chosen, name]
            w = fit_weights({n: val_logp[n] for n in trial}, y_va)
            logits = sum(w[n] * val_logp[n] for n in trial)
            gain = current - _nll(logits, y_va)
            if gain > best_gain + 1e-9:
                best_gain, best = gain, (name, w, current - gain)
        if best is None or best_gain < MIN_GAIN:
            break
        name, chosen, current = best
    weights = {n: float(chosen.get(n, 0.0)) for n in val_logp}
    for name in report:
        report[name]["weight"] = weights.get(name, 0.0)
    if chosen:
        fused = sum(chosen[n] * val_logp[n] for n in chosen)
        report["fused"] = {"val_accuracy": round(_accuracy(fused, y_va), 4), "val_nll": round(current, 4)}
    return HeadSet(classes, {n: h for n, h in heads.items() if weights.get(n, 0) > 0}, weights, report)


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
    from finetune.evaluation import evaluate_examples
    from finetune.lora import LoraSettings, fit_temperature, train_lora, write_task_info

    model = engine.model
    engine.set_adapter(None)
    served, model.llm = model.llm, clean_llm
    try:
        result = train_lora(model, train, val, task, classes, folder, settings or LoraSettings())
    finally:
        model.llm = served
    engine.set_adapter(folder, adapter_id=str(folder))
    _, raw, truth = evaluate_examples(engine, val, task, classes)
    temperature = fit_temperature(raw, truth)
    heads = fit_fusion(train, val, classes, raw, seed=getattr(settings, "seed", 0)) if val else None
    fusion = {"fusion": heads.save(folder)} if heads is not None else {}
    write_task_info(folder, task=task, classes=classes, temperature=temperature, **fusion, **(extra or {}))
    engine.set_adapter(folder, adapter_id=str(folder))
    return result, temperature, heads
