"""The evaluation metrics on hand-made cases."""

import pytest

from vitatouch.evaluate import (
    descriptor_recall,
    descriptors_in,
    expected_calibration_error,
    markdown_table,
    score_rows,
    semantic_similarity,
)

VOCAB = ("metallic", "polished", "reflective", "cold", "hard", "soft", "warm", "rough", "matte")


@pytest.mark.parametrize(
    ("prediction", "recall"),
    [
        ("metallic, polished, reflective, cold, hard", 1.0),
        ("hard, cold, reflective, polished, metallic", 1.0),  # order does not matter
        ("metallic, metallic, metallic, metallic, metallic", 0.2),  # duplicates count once
        ("metallic, shiny, gleaming, cold, hard", 0.6),  # words outside the vocabulary dropped
        ("Metallic and polished; cold.", 0.6),  # case and separators
        ("soft, warm, rough, matte", 0.0),
        ("", 0.0),
    ],
)
def test_descriptor_recall(prediction, recall):
    assert descriptor_recall(
        prediction, "metallic, polished, reflective, cold, hard", VOCAB
    ) == pytest.approx(recall)


def test_descriptors_in_keeps_order_and_drops_duplicates():
    assert descriptors_in("cold, hard, cold, blue", VOCAB) == ["cold", "hard"]


def test_semantic_similarity_orders_texts_sensibly():
    same, close, far = semantic_similarity(
        ["metallic, polished, reflective, cold, hard"] * 3,
        [
            "metallic, polished, reflective, cold, hard",
            "metallic, shiny, reflective, cool, hard",
            "soft, fuzzy, warm, woven, fabric",
        ],
    )
    assert same == pytest.approx(1.0, abs=1e-4)
    assert far < close < same


def test_score_rows_accuracy_confusion_and_mean():
    rows = [
        {"task": "hardness", "truth": "Hard", "prediction": "Hard"},
        {"task": "hardness", "truth": "Soft", "prediction": "Hard"},
        {"task": "roughness", "truth": "Rough", "prediction": "Rough"},
        {"task": "material", "truth": "cold, hard", "prediction": "cold, warm"},
    ]
    m = score_rows(rows, {"hardness": ["Hard", "Soft"], "roughness": ["Smooth", "Textured", "Rough"]})
    assert m["hardness_accuracy"] == 0.5 and m["roughness_accuracy"] == 1.0
    assert m["hardness_confusion"]["matrix"] == [[1, 0], [1, 0]]
    assert m["descriptor_recall"] == pytest.approx(0.5)
    assert m["mean_task_score"] == pytest.approx((0.5 + 1.0 + 0.5) / 3)
    table = markdown_table({"full": m})
    assert "| full |" in table and "50.00%" in table


def test_expected_calibration_error():
    assert expected_calibration_error([1.0, 1.0], [True, True]) == pytest.approx(0.0)
    assert expected_calibration_error([0.9, 0.9], [False, False]) == pytest.approx(0.9)


def test_the_llm_scores_descriptions_only_where_it_makes_more_choices_right():
    import torch

    from vitatouch.evaluate import _llm_only_if_it_helps

    # Three validation pairs, two candidates each; the truth is candidate 0 every time.
    target = torch.tensor([0, 0, 0])
    align = torch.tensor([[[1.0, 0.0], [1.0, 0.0]], [[0.0, 1.0], [0.0, 1.0]], [[1.0, 0.0], [1.0, 0.0]]])
    weights = {"llm": 0.5, "vision": 1.0, "tactile": 1.0}
    # The LLM turns the second pair's wrong choice right: it is kept.
    helps = torch.tensor([[0.0, 0.0], [9.0, 0.0], [0.0, 0.0]])
    assert _llm_only_if_it_helps(weights, helps, align, target) == weights
    # The LLM changes no choice: its weight is dropped, so inference does not run it.
    idle = torch.tensor([[0.1, 0.0], [0.1, 0.0], [0.1, 0.0]])
    assert _llm_only_if_it_helps(weights, idle, align, target) == {**weights, "llm": 0.0}
    # A weight already 0 stays as it is.
    assert _llm_only_if_it_helps({**weights, "llm": 0.0}, helps, align, target)["llm"] == 0.0
