"""The evaluation metrics on hand-made cases."""

import pytest

from vitatouch.evaluate import score_rows
from vitatouch.metrics import (
    descriptor_recall,
    descriptors_in,
    expected_calibration_error,
    semantic_similarity,
)
from vitatouch.report import markdown_table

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


def test_the_llm_scores_descriptions_only_where_it_makes_significantly_more_choices_right():
    import torch

    from vitatouch.fitting import _llm_only_if_it_helps

    # Twelve validation pairs, two candidates each, the truth candidate 0 every time; the
    # shared space gets the first six wrong and the last six right.
    n = 12
    target = torch.zeros(n, dtype=torch.long)
    wrong, right = torch.tensor([[0.0, 1.0], [0.0, 1.0]]), torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    align = torch.stack([wrong] * 6 + [right] * 6)
    weights = {"llm": 0.5, "vision": 1.0, "tactile": 1.0}

    def llm_turning(good: int, bad: int) -> torch.Tensor:
        """LLM scores that turn ``good`` of the wrong choices right and ``bad`` right ones wrong."""
        scores = torch.zeros(n, 2)
        scores[:good, 0] = 9.0
        scores[6 : 6 + bad, 1] = 9.0
        return scores

    # Six choices turned right, none wrong (sign test p = 1/64): kept, the test recorded.
    kept = _llm_only_if_it_helps(weights, llm_turning(6, 0), align, target)
    assert kept["llm"] == 0.5
    assert kept["llm_test"] == {"n": 12, "turned_right": 6, "turned_wrong": 0, "p": round(1 / 64, 4)}
    # One more choice right in twelve, or five right against four wrong: noise, not worth the
    # LLM's time: its weight is dropped, so inference does not run it.
    for good, bad in ((1, 0), (5, 4), (0, 0), (0, 3)):
        dropped = _llm_only_if_it_helps(weights, llm_turning(good, bad), align, target)
        assert dropped["llm"] == 0.0, (good, bad)
        assert (dropped["llm_test"]["turned_right"], dropped["llm_test"]["turned_wrong"]) == (good, bad)
        assert {k: dropped[k] for k in ("vision", "tactile")} == {"vision": 1.0, "tactile": 1.0}
    # A weight already 0 stays as it is.
    assert _llm_only_if_it_helps({**weights, "llm": 0.0}, llm_turning(6, 0), align, target)["llm"] == 0.0


def test_an_adapter_is_judged_on_its_own_label_set(test_checkpoint, tiny_data, tmp_path):
    """VitaSim asks its defect question with the type-and-site answer ("Scratch, centre"); an
    adapter trained on the ``defect`` set (types) must be judged on the pair's ``defect`` label,
    not on whether that answer happens to be one of its classes (which only "Normal" was: every
    defective part fell out of the score). Pairs whose truth is outside its classes are counted."""
    import copy
    import json

    from peft import LoraConfig, get_peft_model

    from vitatouch.data import load_pairs
    from vitatouch.evaluate import evaluate_pairs
    from vitatouch.inference import Engine

    pairs = load_pairs(tiny_data, splits=("train", "val", "test"))
    with_defect = [p for p in pairs if "defect" in p.questions]
    types = sorted({p.labels["defect"] for p in with_defect})
    assert "Normal" in types and len(types) >= 3  # VitaSim labels the pair under "defect" too
    assert any(p.questions["defect"].answer != p.labels["defect"] for p in with_defect)
    classes = types[:-1]  # one type the adapter has no class for
    engine = Engine.load(test_checkpoint, default_adapter=False)
    folder = tmp_path / "adapter"
    get_peft_model(
        copy.deepcopy(engine._base_llm), LoraConfig(r=2, lora_alpha=4, target_modules=["q_proj", "v_proj"])
    ).save_pretrained(folder)
    (folder / "vitatouch_task.json").write_text(
        json.dumps({"task": "defect", "classes": classes, "temperature": 1.0, "label_set": "defect"})
    )
    engine.set_adapter(folder)
    out = evaluate_pairs(engine.model, engine.meta, with_defect, engine=engine, progress=False)
    rows = [r for r in out["rows"] if r["task"] == "defect"]
    truth = {p.pair_id: p.labels["defect"] for p in with_defect}
    assert rows and all(r["truth"] == truth[r["pair_id"]] and r["truth"] in classes for r in rows)
    outside = sum(truth[p.pair_id] not in classes for p in with_defect)
    assert outside > 0 and out["metrics"]["defect_outside_classes_n"] == outside
    assert out["metrics"]["defect_n"] + outside == len(with_defect)
    assert any(r["truth"] != "Normal" for r in rows)


@pytest.mark.parametrize(
    ("question", "task"),
    [
        ("Describe the defect on this part.", "defect"),
        ("Describe the material and surface properties in five words.", "material"),
        ("Is this object hard or soft?", "hardness"),
        ("Rate the surface texture of this item as Smooth, Textured or Rough.", "roughness"),
        ("Is the component acceptable, or does it have a defect?", "defect"),
        ("What colour is the sky?", "other"),
    ],
)
def test_questions_are_routed_by_their_subject(question, task):
    from vitatouch.inference import route_task

    assert route_task(question) == task


def test_every_instruction_routes_to_its_own_task():
    from vitatouch import prompts
    from vitatouch.inference import route_task

    for task in prompts.TASKS:
        for held_out in (False, True):
            for q in prompts.instructions(task, held_out=held_out):
                assert route_task(q) == task, q


def test_the_fusion_fit_stays_bounded_on_a_set_it_separates():
    """Four validation pairs whose scores differ in the fourth decimal but that some weighting
    separates (a test-preset run with a bfloat16 LLM gave these): the unbounded optimum ran to
    weights of 1e11 and then an overflow; the fit now stops at its bound."""
    import torch

    from vitatouch.fitting import _fit_fusion

    llm = torch.tensor([[-10.8636, -10.5680, -10.7032], [-10.8600, -10.5719, -10.6998]] * 2)
    align = torch.tensor(
        [
            [[-3.3537, -3.3504, -3.3509], [8.5444, 8.5725, 8.5753]],
            [[-3.3531, -3.3498, -3.3503], [8.5444, 8.5724, 8.5753]],
            [[-3.3551, -3.3518, -3.3522], [8.5429, 8.5710, 8.5738]],
            [[-3.3479, -3.3447, -3.3450], [8.5424, 8.5704, 8.5733]],
        ]
    )
    w = _fit_fusion(llm, align, torch.tensor([2, 2, 1, 1]), temperature=0.1585)
    assert all(0.0 <= v <= 150.0 for v in w.values()), w
    # An ordinary set keeps its interior optimum.
    noisy = torch.tensor([[2.0, 0.0], [0.0, 2.0], [1.5, 0.0], [1.0, 0.0]])
    w = _fit_fusion(noisy, torch.zeros(4, 2, 2), torch.tensor([0, 1, 0, 1]), temperature=1.0)
    assert 0.0 < w["llm"] < 20.0, w


def test_routing_accuracy_leaves_out_a_task_the_engine_does_not_answer(test_checkpoint):
    """Without a defect adapter the engine has no defect task: its questions are not counted as
    misrouted (the report said "defect 0.000 of 420" for the shipped default with --adapter none)."""
    from vitatouch.data import Pair, Question
    from vitatouch.evaluate import routing_accuracy
    from vitatouch.inference import Engine

    engine = Engine.load(test_checkpoint, adapter="none")
    assert "defect" not in engine.tasks
    questions = {
        "hardness": Question("hardness", "hardness", "Is this part hard or soft?", "Hard"),
        "defect": Question("defect", "defect", "Is there a scratch or a dent on it?", "Normal"),
    }
    pairs = [Pair("p0", "o0", "test", None, None, questions)]
    report = routing_accuracy(engine, pairs)
    assert set(report) == {"hardness"} and report["hardness"] == {"n": 1, "accuracy": 1.0}
    engine.tasks["defect"] = ["Normal", "Scratch"]  # as an adapter with a defect task adds it
    assert set(routing_accuracy(engine, pairs)) == {"defect", "hardness"}
