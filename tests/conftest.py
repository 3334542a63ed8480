"""Shared fixtures: a tiny VitaSim dataset and a few-step ``test``-preset checkpoint, built once
per session (for the model, finetune and app tests)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
import torch

from vitatouch.sim.writer import SimConfig, write_dataset

REPO = Path(__file__).resolve().parents[1]
# What lies beside a clone in this project's layout: the shared data, paper and notes. A clone
# elsewhere has none of it, so a test that reads it passes here and fails there.
BESIDE = REPO.parent / "shared"


def _beside_the_clone(path) -> bool:
    """Whether ``path`` lies in the folder beside the repository (``../shared``)."""
    if isinstance(path, int):
        return False
    try:
        return Path(os.fsdecode(path)).resolve().is_relative_to(BESIDE)
    except (TypeError, ValueError, OSError):
        return False


def _refuse_reads_beside_the_clone(event: str, args: tuple) -> None:
    # A clone stands alone: a test that opens a file of ../shared (the real captures, say)
    # passes here and fails on a fresh clone, so it fails here too.
    if event == "open" and args and _beside_the_clone(args[0]):
        raise PermissionError(f"a test read {args[0]}, outside the repository; keep test data in tests/data")


sys.addaudithook(_refuse_reads_beside_the_clone)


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
