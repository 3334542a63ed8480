"""Hardness from the press's force (issue 22): the press reader's features, its fit and the
fusion that weighs it, and the engine reading a clip with and without the forces a rig recorded."""

from __future__ import annotations

import dataclasses
from dataclasses import replace

import numpy as np
import pytest
import torch

from vitatouch.config import preset
from vitatouch.model import VitaTouch
from vitatouch.press import PRESS_FEATURES, PRESS_KEY, PressReader, fit_press_reader, press_features
from vitatouch.tactile.clip import Clip

_FRAME = np.zeros((1, 8, 8, 3), np.uint8)


def _clip(forces, fps=25.0) -> Clip:
    return Clip(np.repeat(_FRAME, len(forces), 0), fps, forces)


def test_the_press_features_read_a_force_ramp_and_refuse_what_is_not_a_press():
    ramp = [0.5 * k for k in range(1, 11)]  # 0.5 N a frame at 25 fps: 12.5 N/s
    x = press_features(_clip(ramp))
    assert x.shape == (len(PRESS_FEATURES),)
    assert x[0] == pytest.approx(np.log(5.0)) and x[1] == pytest.approx(np.log(12.5))
    assert x[2] == pytest.approx(0.0, abs=1e-9)  # one stiffness all the way: a flat face
    assert x[3] == pytest.approx(3.0 / 5.0) and x[4] == pytest.approx(9 / 25.0)
    # A contact that widens as it goes in stiffens: its first frames rise slower than its last.
    assert press_features(_clip([0.02 * k**2 for k in range(1, 11)]))[2] < -0.5
    # Nothing to read: no forces, no rate, one frame, a force that never rises, NaN.
    assert press_features(None) is None
    assert press_features(Clip(np.repeat(_FRAME, 5, 0), 25.0, None)) is None
    assert press_features(_clip(ramp, fps=None)) is None
    assert press_features(_clip([3.0])) is None
    assert press_features(_clip([0.01, 0.01, 0.01])) is None
    assert press_features(_clip([1.0, float("nan"), 2.0])) is None


def test_a_soft_part_pressed_at_the_same_speed_reads_a_slower_force():
    from vitatouch.sim.objects import sample_object, sample_touch
    from vitatouch.sim.render import render_press_clip
    from vitatouch.sim.writer import SimConfig, sensor_units
    from vitatouch.tactile.specs import get_sensor

    cfg = SimConfig()
    spec, units = get_sensor(cfg.sensor), sensor_units(cfg)
    rng = np.random.default_rng([0, 0])
    obj = sample_object(0, rng)
    touch = replace(sample_touch(obj, 0, rng, sensor_units=cfg.sensor_units), force_n=3.0)
    read = {}
    for name, stiffness in (("hard", 5000.0), ("soft", 1.5)):
        frames, forces, _ = render_press_clip(
            replace(obj, stiffness=stiffness), touch, spec, units[0], max_frames=64
        )
        read[name] = press_features(Clip(np.stack(frames), spec.fps, forces))
    # The same force at the end; the part a little stiffer than the gel gives it more slowly.
    assert read["hard"][0] == pytest.approx(read["soft"][0], abs=0.05)
    assert read["soft"][1] < read["hard"][1] - 0.2 and read["soft"][4] > read["hard"][4]


def test_the_reader_fits_saves_and_reloads_to_the_same_scores():
    rng = np.random.default_rng(0)
    emb = rng.normal(size=(60, 6))
    answers = np.arange(60) % 2
    feats = rng.normal(size=(60, len(PRESS_FEATURES)))
    feats[:, 1] += np.where(answers == 1, -1.5, 1.5)  # soft parts rise slower
    reader = fit_press_reader("hardness", ["Hard", "Soft"], emb, feats, answers)
    probs = [reader.log_probs(torch.tensor(e), f).exp() for e, f in zip(emb, feats, strict=True)]
    assert all(float(p.sum()) == pytest.approx(1.0, abs=1e-5) for p in probs)
    assert np.mean([int(p.argmax()) == a for p, a in zip(probs, answers, strict=True)]) > 0.9
    again = PressReader.from_dict("hardness", reader.to_dict())
    for e, f in zip(emb[:5], feats[:5], strict=True):
        assert torch.allclose(
            again.log_probs(torch.tensor(e), f), reader.log_probs(torch.tensor(e), f), atol=1e-4
        )
    # An entry that is not a reader is refused, not half-read.
    broken = reader.to_dict()
    broken["coef"] = broken["coef"][:1]
    assert PressReader.from_dict("hardness", broken) is None
    assert PressReader.from_dict("hardness", {"classes": ["Hard"]}) is None
    with pytest.raises(ValueError, match="reads 11 values"):
        reader.log_probs(torch.zeros(3), feats[0])
    # Too few pairs, or a class no pair has: no reader.
    assert fit_press_reader("hardness", ["Hard", "Soft"], emb[:6], feats[:6], answers[:6]) is None
    assert fit_press_reader("hardness", ["Hard", "Soft"], emb, feats, np.zeros(60, int)) is None


@pytest.fixture(scope="module")
def clip_model():
    cfg = preset("test")
    cfg = dataclasses.replace(cfg, tactile=dataclasses.replace(cfg.tactile, frames=3))
    torch.manual_seed(0)
    return VitaTouch(cfg).eval()


def test_the_fusion_weighs_the_reader_for_a_press_with_forces_and_only_then(
    clip_model, tiny_data, test_model
):
    from vitatouch.data import load_pairs, task_labels
    from vitatouch.evaluate import pair_clip, pair_images
    from vitatouch.fitting import calibrate, fit_press_readers
    from vitatouch.inference import Engine

    pairs = load_pairs(tiny_data)
    tasks = task_labels(pairs)
    assert fit_press_readers(test_model, pairs, tasks) == {}  # a one-frame model reads no press
    readers = fit_press_readers(clip_model, pairs, tasks)
    assert set(readers) == {"hardness"} and readers["hardness"].classes == tasks["hardness"]
    _, fusion = calibrate(clip_model, pairs, tasks, press_readers=readers)
    press = fusion["hardness"]["press"]
    assert {"llm", "vision", "tactile", "press", "alone", "val", "coef"} <= set(press)
    assert set(press["alone"]["tactile"]) == {"llm", "align", "press"}
    assert press["val"]["n"] == len(pairs) and 0 <= press["val"]["fusion_with"] <= 1
    assert "press" not in fusion["roughness"]  # how a part gives is its hardness only

    meta = {
        "tasks": tasks,
        "fusion": fusion,
        "calibration": {"hardness": {"temperature": 1.0}, f"hardness{PRESS_KEY}": {"temperature": 3.0}},
    }
    engine = Engine(clip_model, meta)
    pair = pairs[0]
    rgb, tac, bg = pair_images(pair, ("vision", "tactile"))
    clip = pair_clip(pair, ("tactile",), clip_model)
    q, classes = pair.questions["hardness"].instruction, tasks["hardness"]
    ctx = engine.encode(rgb, tac, background=bg, clip=clip)
    assert np.allclose(ctx.press, press_features(clip))
    with_press, raw = engine.class_scores(ctx, "hardness", q, classes)
    lp = engine.press_scores(ctx, "hardness", classes)
    align = engine.alignment_by_modality(ctx, classes)
    logits = press["llm"] * raw + press["vision"] * align["vision"] + press["tactile"] * align["tactile"]
    assert torch.allclose(with_press, torch.softmax((logits + press["press"] * lp) / 3.0, 0), atol=1e-5)
    # The same clip without its forces (a hand-held press): the fusion and map without the reader.
    bare = engine.encode(rgb, tac, background=bg, clip=Clip(clip.frames, clip.fps, None))
    assert bare.press is None and engine.press_scores(bare, "hardness", classes) is None
    without, raw = engine.class_scores(bare, "hardness", q, classes)
    plain = fusion["hardness"]
    logits = plain["llm"] * raw + plain["vision"] * align["vision"] + plain["tactile"] * align["tactile"]
    assert torch.allclose(without, torch.softmax(logits, 0), atol=1e-5)
    # Touch alone with its forces: the one-image weights fitted with the reader.
    touch = engine.encode(None, tac, background=bg, clip=clip)
    alone = press["alone"]["tactile"]
    got, raw = engine.class_scores(touch, "hardness", q, classes)
    logits = alone["llm"] * raw + alone["align"] * engine.alignment(touch, classes) + alone["press"] * lp
    assert torch.allclose(got, torch.softmax(logits / 3.0, 0), atol=1e-4)
    # The answer says it was read with the press's force, and only then.
    assert engine.ask(ctx, q, task="hardness").model.get("press") is True
    assert "press" not in engine.ask(bare, q, task="hardness").model
    # A reader meta.json cannot describe is left out, the answer given as without forces.
    broken = {**fusion, "hardness": {**plain, "press": {**press, "coef": [[1.0]]}}}
    engine = Engine(clip_model, {**meta, "fusion": broken, "calibration": {}})
    assert engine.press_scores(ctx, "hardness", classes) is None
    assert torch.allclose(engine.class_scores(ctx, "hardness", q, classes)[0], without, atol=1e-5)


def test_the_press_reader_benchmark_reads_a_checkpoints_reader_under_noise(
    clip_model, tiny_data, test_checkpoint, tmp_path, capsys
):
    from benchmarks import press_reader
    from vitatouch.checkpoint import save_checkpoint
    from vitatouch.data import load_pairs, task_labels
    from vitatouch.fitting import calibrate, fit_press_readers

    pairs = load_pairs(tiny_data)
    tasks = task_labels(pairs)
    readers = fit_press_readers(clip_model, pairs, tasks)
    _, fusion = calibrate(clip_model, pairs, tasks, press_readers=readers)
    folder = tmp_path / "ck"
    save_checkpoint(clip_model, folder, {"tasks": tasks, "fusion": fusion})
    result = press_reader.run(data=tiny_data, checkpoint=folder, split="test", noise=(0.0, 0.05))
    assert result["pairs"] == len([p for p in pairs if p.split == "test"])
    clean, noisy = result["levels"]
    assert clean["pairs"] + clean["unread"] == result["pairs"] and 0 <= clean["accuracy"] <= 1
    assert noisy["noise_n"] == 0.05
    assert "| 0.05 |" in result["markdown"]
    # A checkpoint without a reader, or a bad noise level: one line each.
    from cli import main

    argv = ["bench", "press-reader", "--data", str(tiny_data), "--json", str(tmp_path / "p.json")]
    assert main([*argv, "--checkpoint", str(test_checkpoint)]) == 2
    assert main([*argv, "--noise", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "no press reader" in err[0] and "--noise" in err[1]
