"""Before/after metrics of an adaptation: through the inference engine, as chat answers."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from finetune.lora import Example, instructions_for


def classification_metrics(truth: Sequence[str], pred: Sequence[str], classes: Sequence[str]) -> dict:
    """Accuracy, per-class recall and the confusion matrix (rows: truth, columns: prediction;
    scikit-learn's, over ``classes`` in their order)."""
    from sklearn.metrics import confusion_matrix

    classes = list(classes)
    if len(truth) != len(pred):
        raise ValueError(f"{len(truth)} truths for {len(pred)} predictions")
    unknown = set(truth) - set(classes) or set(pred) - set(classes)
    if unknown:
        raise ValueError(f"{sorted(unknown)} not among the classes {classes}")
    matrix = (
        confusion_matrix(truth, pred, labels=classes).tolist()
        if truth
        else [[0] * len(classes) for _ in classes]
    )
    recall = {c: (matrix[i][i] / sum(matrix[i]) if sum(matrix[i]) else None) for i, c in enumerate(classes)}
    n = len(truth)
    return {
        "accuracy": (sum(t == p for t, p in zip(truth, pred, strict=True)) / n) if n else None,
        "per_class_recall": recall,
        "confusion": {"classes": classes, "matrix": matrix},
        "n": n,
    }


@torch.no_grad()
def evaluate_examples(
    engine,
    examples: Sequence[Example],
    task: str,
    classes: Sequence[str],
    progress: Callable[[int, int], None] | None = None,
) -> tuple[dict, list[torch.Tensor], list[int]]:
    """Ask each example the task's held-out question through ``engine`` (whatever adapter it has
    on), and score the closed-set answer as chat does (an adapter's fusion of its heads and the
    LLM included). Returns the metrics (with ``familiar``: the share of the pairs within the
    familiarity references), the LLM's raw class scores and the true class indices
    (for the confidence temperature and the fusion, and :func:`llm_only_metrics`).
    ``progress(done, total)`` after each."""
    questions = instructions_for(task, classes, held_out=True)
    truth, pred, raws, idx, known = [], [], [], [], []
    for i, ex in enumerate(examples):
        if progress:
            progress(i, len(examples))
        ctx = engine.context(ex.prefix, ex.modalities, ex.embedding, task=task)
        ctx.features = ex.features
        probs, raw = engine.class_scores(ctx, task, questions[i % len(questions)], classes)
        best = int(torch.argmax(probs))
        truth.append(ex.label)
        pred.append(classes[best])
        raws.append(raw)
        idx.append(list(classes).index(ex.label))
        fam = engine.familiarity(ctx, task)
        if fam is not None:
            known.append(fam["familiar"])
    metrics = classification_metrics(truth, pred, classes)
    # The share of these pairs the answering model (and adapter) finds familiar.
    metrics["familiar"] = round(sum(known) / len(known), 4) if known else None
    return metrics, raws, idx


def llm_only_metrics(
    raws: Sequence[torch.Tensor], examples: Sequence[Example], classes: Sequence[str]
) -> dict:
    """The paper's LoRA-only stage 3 from an :func:`evaluate_examples` pass's raw LLM scores:
    the LLM's own answers, without a second pass through it."""
    classes = list(classes)
    pred = [classes[int(torch.argmax(r))] for r in raws]
    return classification_metrics([e.label for e in examples], pred, classes)


def prototype_metrics(train: Sequence[Example], test: Sequence[Example], classes: Sequence[str]) -> dict:
    """The prototypical-network baseline on the same frozen features: each class is the mean of
    its K shots' pooled shared-space embeddings; a test pair takes the nearest by cosine."""
    classes = list(classes)
    protos = []
    for c in classes:
        z = torch.stack([e.embedding for e in train if e.label == c])
        protos.append(torch.nn.functional.normalize(z.mean(0), dim=-1))
    protos = torch.stack(protos)
    pred = [classes[int(torch.argmax(protos @ e.embedding))] for e in test]
    return classification_metrics([e.label for e in test], pred, classes)


def plot_confusion(metrics: dict, path: str | Path, title: str) -> None:
    from vitatouch.report import plot_confusions

    plot_confusions({"run_confusion": metrics["confusion"]}, Path(path), title)


def balanced(metrics: dict | None) -> float | None:
    """Balanced accuracy (the mean per-class recall of the classes present) of
    :func:`classification_metrics`' figures, or None."""
    recalls = [r for r in ((metrics or {}).get("per_class_recall") or {}).values() if r is not None]
    return sum(recalls) / len(recalls) if recalls else None


def beats_chance(score: float | None, n: int, n_classes: int) -> bool:
    """Whether a balanced accuracy over ``n`` held-out examples is above chance (``1/C``) by more
    than its noise: one-sided, about 5% (1.64 standard errors of a coin of chance's odds)."""
    if score is None or n < 1 or n_classes < 2:
        return False
    p = 1.0 / n_classes
    return score > p + 1.64 * (p * (1 - p) / n) ** 0.5


def no_gain(before: dict, after: dict, heads_report: dict | None, n_classes: int) -> dict | None:
    """Why an adaptation changes nothing a station should act on, or None where it does: no
    component reads the classes better than chance on parts it did not see (the heads' nested
    cross-validation over parts, the adapted LLM's out-of-fold scores; for a run of the older
    kind, its validation), or the adapter is no better than the model without it (after, out of
    fold, against before on the same examples). Returns ``{"why": words, "advice": [what would
    help]}``, for ``adapt``, ``--json`` and the Adapt tab; such an adapter is not activated
    without an override."""
    report = heads_report or {}
    sel = report.get("selection") or {}
    nested = sel.get("nested") or {}
    rule = sel.get("rule")
    # Folded by part, a part's touches are alike: the noise is that of the parts. (Folded over
    # examples, where a class has too few parts, the examples count.)
    n_pool = int((sel.get("parts") if sel.get("by") == "part" else None) or sel.get("n") or 0)
    cv = nested.get(rule, {}).get("cv_balanced") if rule else None
    llm_report = report.get("llm") or {}
    if "cv_balanced" in llm_report:  # out of fold over the same examples as the heads
        llm, n_llm, llm_name = llm_report["cv_balanced"], n_pool, "LLM (out of fold)"
    else:
        llm, n_llm, llm_name = (
            llm_report.get("val_accuracy"),
            int(after.get("val_n") or 0),
            "LLM (validation)",
        )
    skill = beats_chance(cv, n_pool, n_classes) or beats_chance(llm, n_llm, n_classes)
    b, a = balanced(before), balanced(after)
    why = []
    if not skill:
        measured = (("heads (nested, by part)", cv), (llm_name, llm))
        seen = ", ".join(f"{name} {value:.2f}" for name, value in measured if value is not None)
        why.append(
            "no component reads the classes better than chance on parts it did not see"
            + (f" (balanced accuracy {seen}; chance {1 / n_classes:.2f})" if seen else "")
        )
    if a is not None and b is not None and a <= b:
        where = "out of fold" if after.get("held_out") == "cross-validated" else "on the held-out test"
        why.append(f"after ({a:.2f} balanced, {where}) does not beat before ({b:.2f})")
    if not why:
        return None
    advice = [
        "label more parts of each class (cross-validation holds whole parts out: 5 or more a class)",
        "press with a force record (a rig with a load cell: the press reader reads how the force rises)",
        "add another view (a press clip instead of one frame, an RGB photo beside the touch)",
    ]
    return {"why": "; ".join(why), "advice": advice}
