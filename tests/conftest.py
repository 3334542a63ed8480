"""Shared fixtures: a tiny VitaSim dataset and a few-step ``test``-preset checkpoint, built once
per session (for the model, finetune and app tests)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from vitatouch.sim.writer import SimConfig, write_dataset


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "tiny"
    write_dataset(
        out, SimConfig(objects=14, pairs_per_object=2, seed=3, workers=1, baselines=False), progress=False
    )
    return out


@pytest.fixture(scope="session")
def test_checkpoint(tiny_data, tmp_path_factory) -> Path:
    from vitatouch.train import TrainConfig, pretrain

    out = tmp_path_factory.mktemp("ckpt") / "test"
    torch.manual_seed(0)
    pretrain(
        tiny_data,
        out,
        preset_name="test",
        progress=False,
        cfg=TrainConfig(
            stage1_steps=4,
            stage2_steps=3,
            stage1_batch=8,
            stage2_batch=2,
            stage2_align_batch=4,
            eval_every=2,
            val_pairs=2,
        ),
    )
    return out


@pytest.fixture(scope="session")
def test_model():
    from vitatouch.config import preset
    from vitatouch.model import VitaTouch

    torch.manual_seed(0)
    return VitaTouch(preset("test")).eval()
