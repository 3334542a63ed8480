"""Before/after metrics of an adaptation: through the inference engine, as chat answers."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from finetune.lora import Example, instructions_for


def classification_metrics(truth: Sequence[str], pred: Sequence[str], classes: Sequence[str]) -> dict:
    """Accuracy, per-class recall and the confusion matrix (rows: truth, columns: prediction)."""
    classes = list(classes)
    matrix = [[0] * len(classes) for _ in classes]
    for t, p in zip(truth, pred, strict=True):
        matrix[classes.index(t)][classes.index(p)] += 1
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
    from vitatouch.evaluate import plot_confusions

    plot_confusions({"run_confusion": metrics["confusion"]}, Path(path), title)
