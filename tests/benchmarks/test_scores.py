"""The benchmarks' scores are scikit-learn's, with the edge cases a small real set hits."""

from __future__ import annotations

import math

import pytest

from benchmarks.familiarity import auroc
from benchmarks.real import balanced_accuracy
from finetune.evaluation import balanced, classification_metrics


def test_balanced_accuracy_is_the_mean_recall_of_the_classes_the_truth_has():
    truth = ["Hard", "Hard", "Hard", "Soft"]
    pred = ["Hard", "Soft", "Hard", "Soft"]
    assert balanced_accuracy(truth, pred, ["Hard", "Soft"]) == pytest.approx((2 / 3 + 1) / 2)
    # a class only predicted (never true) counts as wrong answers, not as a class of its own
    assert balanced_accuracy(["Hard", "Hard"], ["Hard", "Soft"], ["Hard", "Soft"]) == pytest.approx(0.5)
    assert math.isnan(balanced_accuracy([], [], ["Hard"]))


def test_the_run_metrics_give_the_same_balanced_accuracy_and_their_confusion_matrix():
    truth = ["Normal", "Scratch", "Scratch", "Dent", "Normal"]
    pred = ["Normal", "Scratch", "Dent", "Dent", "Scratch"]
    m = classification_metrics(truth, pred, ["Normal", "Scratch", "Dent"])
    assert m["confusion"]["matrix"] == [[1, 1, 0], [0, 1, 1], [0, 0, 1]] and m["accuracy"] == 0.6
    assert balanced(m) == pytest.approx(balanced_accuracy(truth, pred, []))
    assert classification_metrics([], [], ["A", "B"])["accuracy"] is None
    with pytest.raises(ValueError, match="not among the classes"):
        classification_metrics(["A"], ["C"], ["A", "B"])


def test_auroc_counts_a_tie_half_and_needs_both_kinds():
    assert auroc([0.1, 0.2], [0.3, 0.4]) == 1.0
    assert auroc([0.5], [0.5]) == 0.5
    assert auroc([0.1, 0.5], [0.5, 0.9]) == pytest.approx((1 + 0.5 + 1 + 1) / 4)
    assert auroc([], [0.3]) is None
