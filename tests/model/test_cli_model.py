"""``vitatouch pretrain``, ``eval`` and ``ask`` as a user calls them, bad input included."""

import json

import numpy as np
import pytest
import torch
from PIL import Image

from cli import main
from vitatouch.checkpoint import default_checkpoint


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture()
def images(tmp_path):
    rng = np.random.default_rng(0)
    rgb, tac = tmp_path / "rgb.png", tmp_path / "tac.jpg"
    Image.fromarray(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)).save(rgb)
    Image.fromarray(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)).save(tac)
    return rgb, tac


def test_ask_single_prints_the_contract_fields(capsys, test_checkpoint, images):
    rgb, tac = images
    code, out, err = _run(
        capsys,
        "ask",
        "--rgb",
        rgb,
        "--tactile",
        tac,
        "--question",
        "Is the surface smooth, textured or rough?",
        "--checkpoint",
        test_checkpoint,
    )
    assert code == 0, err
    result = json.loads(out)
    assert set(result) == {
        "answer",
        "task",
        "label",
        "confidence",
        "latency_ms",
        "model",
        "familiar",
        "familiarity",
        "routing",  # how the question was read (vitatouch.routing)
    }
    assert result["routing"]["task"] == result["task"]
    assert result["task"] == "roughness" and result["label"] in ("Smooth", "Textured", "Rough")
    assert result["model"]["checkpoint"].startswith("vitatouch-test-") and result["model"]["adapter"] is None


def test_ask_batch_answers_every_line_and_reports_bad_ones(capsys, test_checkpoint, images, tmp_path):
    rgb, tac = images
    batch = tmp_path / "in.jsonl"
    batch.write_text(
        "\n".join(
            json.dumps(r)
            for r in [
                {"rgb": rgb.name, "tactile": tac.name, "question": "Hard or soft?"},
                {"rgb": rgb.name, "question": "Describe the material."},
                {"tactile": "missing.png", "question": "Hard or soft?"},
                {"question": "Hard or soft?"},
                {"rgb": 5, "question": "Hard or soft?"},
                {"rgb": [rgb.name], "question": "Hard or soft?"},
                {"rgb": rgb.name, "question": {"text": "Hard?"}},
                {"rgb": rgb.name, "tactile": tac.name, "question": "Rough or smooth?"},
            ]
        )
        + "\n"
    )
    code, out, err = _run(capsys, "ask", "--batch", batch, "--checkpoint", test_checkpoint)
    lines = [json.loads(line) for line in out.splitlines()]
    assert len(lines) == 8 and code == 2
    assert lines[0]["label"] in ("Hard", "Soft") and lines[1]["task"] == "material"
    assert all("error" in line for line in lines[2:7])
    assert "must be a string" in lines[4]["error"] and "must be a string" in lines[6]["error"]
    assert lines[7]["task"] == "roughness"  # a bad line loses nothing after it
    assert "Traceback" not in err and len(err.strip().splitlines()) == 5


@pytest.mark.parametrize("case", ["missing", "corrupt", "empty", "none", "no_question", "background_alone"])
def test_ask_bad_input_is_one_line(capsys, test_checkpoint, images, tmp_path, case):
    rgb, tac = images
    bad = tmp_path / "bad.png"
    if case == "corrupt":
        bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    elif case == "empty":
        bad.write_bytes(b"")
    args = {
        "missing": ["--rgb", tmp_path / "nope.png", "--question", "Hard?"],
        "corrupt": ["--rgb", bad, "--tactile", tac, "--question", "Hard?"],
        "empty": ["--tactile", bad, "--question", "Hard?"],
        "none": ["--question", "Hard?"],
        "no_question": ["--rgb", rgb],
        "background_alone": ["--rgb", rgb, "--background", tac, "--question", "Hard?"],
    }[case]
    code, out, err = _run(capsys, "ask", *args, "--checkpoint", test_checkpoint)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


def test_ask_reads_touch_against_its_background(capsys, test_checkpoint, images, tmp_path):
    _, tac = images
    flat = tmp_path / "flat.png"
    Image.fromarray(np.full((60, 80, 3), 90, np.uint8)).save(flat)
    answers = []
    for extra in ([], ["--background", flat], ["--background", tac]):
        code, out, err = _run(
            capsys,
            "ask",
            "--tactile",
            tac,
            *extra,
            "--question",
            "Hard or soft?",
            "--checkpoint",
            test_checkpoint,
        )
        assert code == 0, err
        answers.append(json.loads(out))
    # (That the background changes what the model reads is pinned on the engine's prefix in
    # test_train_and_checkpoint; this few-step checkpoint answers 50/50 whatever it sees.)
    assert all(a["label"] in ("Hard", "Soft") for a in answers)


def test_ask_refuses_a_missing_checkpoint(capsys, images, tmp_path):
    rgb, _ = images
    code, _, err = _run(capsys, "ask", "--rgb", rgb, "--question", "Hard?", "--checkpoint", tmp_path / "none")
    assert code == 2 and "does not exist" in err


def test_eval_writes_json_markdown_and_confusions(capsys, test_checkpoint, tiny_data, tmp_path):
    out = tmp_path / "eval" / "report.json"
    code, _, err = _run(
        capsys,
        "eval",
        "--data",
        tiny_data,
        "--checkpoint",
        test_checkpoint,
        "--json",
        out,
        "--ablations",
        "--without-stage1",
        test_checkpoint,  # a stand-in: any checkpoint trained without stage 1 fills the row
        "--quiet",
    )
    assert code == 0, err
    report = json.loads(out.read_text())
    assert set(report["variants"]) == {"full", "vision only", "touch only", "without stage 1"}
    # How often the split's held-out paraphrases reach their task, per task.
    assert set(report["routing"]) >= {"hardness", "roughness"}
    assert all(0 <= r["accuracy"] <= 1 and r["n"] > 0 for r in report["routing"].values())
    assert "Questions routed to their task: " in out.with_suffix(".md").read_text()
    code, _, err = _run(
        capsys, "eval", "--data", tiny_data, "--json", out, "--without-stage1", test_checkpoint
    )
    assert code == 2 and "give --ablations too" in err
    m = report["metrics"]
    for key in (
        "hardness_accuracy",
        "roughness_accuracy",
        "descriptor_recall",
        "semantic_similarity",
        "mean_task_score",
    ):
        assert 0.0 <= m[key] <= 1.0
    assert m["hardness_n"] == report["pairs"]
    table = out.with_suffix(".md").read_text()
    assert "| full |" in table and "| touch only |" in table and "| without stage 1 |" in table
    # Each ECE beside what chance alone gives on this many answers.
    assert 0 <= m["hardness_ece_noise"]["median"] <= m["hardness_ece_noise"]["q95"] <= 1
    assert "Calibration error against chance (full;" in table and "- hardness: ECE " in table
    assert (out.parent / "report-full-confusion.png").stat().st_size > 1000


def test_eval_refuses_bad_modalities(capsys, test_checkpoint, tiny_data, tmp_path):
    code, _, err = _run(
        capsys,
        "eval",
        "--data",
        tiny_data,
        "--checkpoint",
        test_checkpoint,
        "--json",
        tmp_path / "r.json",
        "--modalities",
        "smell",
    )
    assert code == 2 and "--modalities" in err


def test_eval_reads_every_split_of_a_folder_of_new_objects(capsys, test_checkpoint, tiny_data, tmp_path):
    from vitatouch.data import load_pairs

    out = tmp_path / "all.json"
    args = ("eval", "--data", tiny_data, "--checkpoint", test_checkpoint, "--json", out, "--quiet")
    code, _, err = _run(capsys, *args, "--split", "all")
    assert code == 0, err
    report = json.loads(out.read_text())
    assert report["pairs"] == len(load_pairs(tiny_data)) > len(load_pairs(tiny_data, splits=("test",)))
    # The baselines were measured on the test split: they are not put beside every split.
    assert report["baselines"] == {} and "Simple baselines" not in out.with_suffix(".md").read_text()
    code, _, err = _run(capsys, *args, "--split", "nosuch")
    assert code == 2 and "no annotations in split(s) nosuch" in err and len(err.strip().splitlines()) == 1


def test_pretrain_refuses_a_folder_without_annotations(capsys, tmp_path):
    code, _, err = _run(capsys, "pretrain", "--data", tmp_path, "--out", tmp_path / "ck", "--preset", "test")
    assert code == 2 and "annotations.jsonl" in err


@pytest.mark.parametrize(
    "flag, value, field",
    [
        ("--lr", "0", "peak_lr"),
        ("--lr", "-0.001", "peak_lr"),
        ("--lr", "nan", "peak_lr"),
        ("--press-lr", "0", "press_lr"),
        ("--press-lr", "inf", "press_lr"),
        ("--press-steps", "-1", "press_steps"),
    ],
)
def test_pretrain_refuses_a_learning_rate_or_press_steps_out_of_range(capsys, tmp_path, flag, value, field):
    code, _, err = _run(capsys, "pretrain", "--data", tmp_path, "--out", tmp_path / "ck", flag, value)
    assert code == 2 and len(err.strip().splitlines()) == 1 and field in err
    assert not (tmp_path / "ck").exists()


@pytest.mark.parametrize(
    "extra, words",
    [
        (("--max-steps", "0"), "--max-steps must be at least 1"),
        (("--press-steps", "50", "--init", "CK"), "this run has no press step"),
        (("--press-lr", "1e-5", "--tactile-frames", "5"), "this run has no press step"),
        (("--press-steps", "50", "--preset", "test"), "this run has no press step"),
        (("--press-steps", "50", "--stage", "1"), "this run has no press step"),
    ],
)
def test_pretrain_refuses_press_flags_outside_the_recipe_and_no_steps(capsys, tmp_path, extra, words):
    code, _, err = _run(capsys, "pretrain", "--data", tmp_path, "--out", tmp_path / "ck", *extra)
    assert code == 2 and len(err.strip().splitlines()) == 1 and words in err
    assert not (tmp_path / "ck").exists()


def test_pretrain_holds_the_llm_in_the_precision_asked_and_ask_reads_it(capsys, tiny_data, images, tmp_path):
    rgb, tac = images
    ck = tmp_path / "ck"
    args = ("--data", tiny_data, "--preset", "test", "--max-steps", 1, "--quiet")
    code, _, err = _run(capsys, "pretrain", *args, "--out", ck, "--llm-dtype", "bfloat16")
    assert code == 0, err
    assert json.loads((ck / "config.json").read_text())["llm"]["dtype"] == "bfloat16"
    from vitatouch.checkpoint import load_checkpoint

    assert load_checkpoint(ck)[0].llm_dtype == torch.bfloat16
    code, out, err = _run(
        capsys, "ask", "--rgb", rgb, "--tactile", tac, "--question", "Hard or soft?", "--checkpoint", ck
    )
    assert code == 0, err
    assert json.loads(out)["label"] in ("Hard", "Soft")
    # Continuing a checkpoint keeps its precision: another one is a new model, said in one line.
    code, _, err = _run(
        capsys, "pretrain", *args, "--out", tmp_path / "ck2", "--init", ck, "--llm-dtype", "float32"
    )
    assert code == 2 and len(err.strip().splitlines()) == 1 and "bfloat16" in err
    with pytest.raises(SystemExit) as exit_:
        _run(capsys, "pretrain", *args, "--out", tmp_path / "ck3", "--llm-dtype", "int8")
    assert exit_.value.code == 2 and "--llm-dtype: invalid choice" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.skipif(
    not (default_checkpoint() / "model.safetensors").is_file(), reason="no shipped checkpoint"
)
def test_the_shipped_checkpoint_loads_and_answers(capsys, images):
    rgb, tac = images
    code, out, err = _run(
        capsys, "ask", "--rgb", rgb, "--tactile", tac, "--question", "Is this object hard or soft?"
    )
    assert code == 0, err
    result = json.loads(out)
    assert result["label"] in ("Hard", "Soft") and result["model"]["checkpoint"].startswith(
        "vitatouch-default-"
    )
    code, out, err = _run(
        capsys, "ask", "--tactile", tac, "--question", "Describe the material in five words."
    )
    assert code == 0, err
    assert json.loads(out)["task"] == "material"


@pytest.mark.parametrize("damage", ["queries", "config_type", "config_list", "meta_tasks"])
def test_a_damaged_checkpoint_is_refused_in_one_line(capsys, test_checkpoint, images, tmp_path, damage):
    import shutil

    rgb, _ = images
    ckpt = tmp_path / "ckpt"
    shutil.copytree(test_checkpoint, ckpt)
    cfg, meta = json.loads((ckpt / "config.json").read_text()), json.loads((ckpt / "meta.json").read_text())
    if damage == "queries":  # a config that no longer fits its weights
        cfg["qformer_vision"]["num_queries"] = 16
    elif damage == "config_type":
        cfg["embed_dim"] = "wide"
    elif damage == "config_list":
        cfg = [cfg]
    else:
        meta["tasks"] = ["hardness"]
    (ckpt / "config.json").write_text(json.dumps(cfg))
    (ckpt / "meta.json").write_text(json.dumps(meta))
    code, out, err = _run(capsys, "ask", "--rgb", rgb, "--question", "Hard?", "--checkpoint", ckpt)
    assert code == 2 and out == "", err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert str(ckpt) in err


def test_ask_refuses_a_folder_that_is_not_an_adapter_before_loading(capsys, images, tmp_path):
    rgb, _ = images
    (tmp_path / "notes").mkdir()
    code, _, err = _run(
        capsys,
        "ask",
        "--rgb",
        rgb,
        "--question",
        "Hard?",
        "--adapter",
        tmp_path / "notes",
        "--checkpoint",
        tmp_path / "never-loaded",
    )
    assert code == 2 and "is not a PEFT adapter" in err and len(err.strip().splitlines()) == 1
