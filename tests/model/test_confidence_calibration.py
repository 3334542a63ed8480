"""Calibration that holds up (issue: an honest station): the confidence temperature fitted on
parts the checkpoint never saw, and eval's reliability diagram and expected calibration error."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from vitatouch.metrics import calibration_noise, expected_calibration_error, reliability_bins


def test_reliability_bins_and_the_expected_calibration_error():
    conf = [0.95, 0.95, 0.95, 0.95, 0.55, 0.55]
    right = [True, True, True, False, True, False]
    bins = reliability_bins(conf, right)
    assert [(b["lo"], b["n"], b["accuracy"]) for b in bins] == [(0.5, 2, 0.5), (0.9, 4, 0.75)]
    # 4/6 of the answers 0.20 over, 2/6 0.05 over.
    assert expected_calibration_error(conf, right) == pytest.approx(4 / 6 * 0.2 + 2 / 6 * 0.05)


def test_the_calibration_error_is_read_against_what_chance_alone_gives():
    import numpy as np

    rng = np.random.default_rng(1)
    conf = rng.uniform(0.5, 1.0, 196)
    honest = rng.random(196) < conf  # right as often as it says
    overconfident = rng.random(196) < conf - 0.25  # 25 points less often than it says
    floor = calibration_noise(conf.tolist(), 0.0)
    # 196 perfectly calibrated answers still show an ECE of a few hundredths by chance alone.
    assert 0.02 < floor["median"] < floor["q95"] < 0.1 and floor["p"] == 1.0
    ece = expected_calibration_error(conf.tolist(), honest.tolist())
    assert calibration_noise(conf.tolist(), ece)["p"] > 0.05
    ece = expected_calibration_error(conf.tolist(), overconfident.tolist())
    assert ece > 0.2 and calibration_noise(conf.tolist(), ece)["p"] == 0.0
    # The same draws give the same figures (a report can be compared run to run).
    assert calibration_noise(conf.tolist(), ece) == calibration_noise(conf.tolist(), ece)
    assert calibration_noise([], 0.0)["draws"] == 0


def test_a_recalibrated_checkpoint_moves_the_confidence_never_the_label(test_checkpoint, tiny_data, tmp_path):
    from vitatouch.checkpoint import update_meta
    from vitatouch.data import load_pairs
    from vitatouch.evaluate import pair_images
    from vitatouch.fitting import fit_confidence_temperatures
    from vitatouch.inference import Engine

    folder = tmp_path / "ckpt"
    shutil.copytree(test_checkpoint, folder)
    engine = Engine.load(folder, default_adapter=False)
    pairs = load_pairs(tiny_data)
    fitted = fit_confidence_temperatures(engine, pairs)
    assert set(fitted) == {"hardness", "roughness"}
    for info in fitted.values():
        assert info["n"] == len(pairs) and info["nll_after"] <= info["nll_before"] + 1e-6
    for info in fitted.values():  # a map from confidence to the share right, where it helps
        assert ("confidence_map" in info) == (info["brier_mapped_out_of_fold"] < info["brier"])
    update_meta(folder, calibration={t: {"temperature": 4.0} for t in fitted})
    assert json.loads((folder / "meta.json").read_text())["id"] == engine.meta["id"]  # same weights
    hot = Engine.load(folder, default_adapter=False)
    # ... but another revision: what the refit model answers names it, not the model before it
    # (issue 50: a stored answer or a result file names the behaviour it shows).
    assert hot.revision != engine.revision and hot.revision.startswith(engine.meta["id"] + ".m")
    assert hot.version_for("hardness")["checkpoint"] == hot.revision
    rgb, tac, bg = pair_images(pairs[0], ("vision", "tactile"))
    classes = engine.tasks["hardness"]
    q = "Is this object hard or soft?"
    before, _ = engine.class_scores(engine.encode(rgb, tac, background=bg), "hardness", q, classes)
    after, _ = hot.class_scores(hot.encode(rgb, tac, background=bg), "hardness", q, classes)
    assert int(before.argmax()) == int(after.argmax())
    assert float(after.max()) < float(before.max()) or torch.allclose(before, after)  # T > 1: softer
    # Its own fit ignores a calibration already there (it fits the fusion's own logits).
    assert fit_confidence_temperatures(hot, pairs) == fitted


def test_the_confidence_map_moves_the_top_share_and_never_the_label():
    from vitatouch.inference import remap_confidence

    cal = {"confidence_map": {"x": [0.5, 0.8, 1.0], "y": [0.5, 0.6, 0.97]}}
    p = torch.tensor([0.1, 0.8, 0.1])
    q = remap_confidence(p, cal)
    assert int(q.argmax()) == 1 and float(q[1]) == pytest.approx(0.6) and float(q.sum()) == pytest.approx(1.0)
    assert float(q[0]) == pytest.approx(float(q[2]))  # the rest keeps its proportions
    # A map that would put the top under the second is held where the label stays.
    close = torch.tensor([0.46, 0.44, 0.10])
    low = remap_confidence(close, {"confidence_map": {"x": [0.0, 1.0], "y": [0.34, 0.34]}})
    assert int(low.argmax()) == 0 and float(low[0]) >= float(low[1]) - 1e-6
    for bad in (None, {}, {"confidence_map": {"x": [0.5], "y": [0.5]}}, {"confidence_map": "x"}):
        assert torch.equal(remap_confidence(p, bad), p)


def test_the_fusion_command_refits_the_weights_pretrain_fitted(test_checkpoint, tiny_data, tmp_path, capsys):
    from cli import main
    from vitatouch.checkpoint import read_meta, update_meta

    folder = tmp_path / "ckpt"
    shutil.copytree(test_checkpoint, folder)
    fitted = read_meta(folder)["fusion"]
    assert fitted, "pretrain fits a fusion on its validation split"
    # A checkpoint whose weights came from other rules (and whose hardness was recalibrated).
    update_meta(
        folder,
        fusion={t: {"llm": 9.0, "vision": 0.0, "tactile": 0.0} for t in fitted},
        calibration={"hardness": {"temperature": 2.0}},
    )
    assert main(["fusion", "--data", str(tiny_data), "--checkpoint", str(folder), "--quiet"]) == 0
    out, err = capsys.readouterr()
    report = json.loads(out)
    assert report["changed"] == sorted(fitted)
    meta = read_meta(folder)
    assert set(meta["fusion"]) == set(fitted) and meta["id"] == read_meta(test_checkpoint)["id"]
    for task, weights in fitted.items():  # the same validation pairs, the same rules
        for name in ("llm", "vision", "tactile"):
            refit = meta["fusion"][task][name]
            assert refit == pytest.approx(weights[name], rel=0.05, abs=1e-3), (task, name)
    # The calibration fitted on the old fused logits is said to be stale, and left for recalibrate.
    assert "hardness" in err and "recalibrate" in err
    assert meta["calibration"] == {"hardness": {"temperature": 2.0}}
    # No dataset there: one line saying so, meta.json as it was.
    assert main(["fusion", "--data", str(tmp_path / "nowhere"), "--checkpoint", str(folder), "--quiet"]) != 0
    err = capsys.readouterr().err
    assert "no annotations.jsonl" in err and len(err.strip().splitlines()) == 1
    assert read_meta(folder) == meta
