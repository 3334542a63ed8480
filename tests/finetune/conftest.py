"""Fixtures of the adaptation tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from vitatouch.sim.writer import SimConfig, write_dataset


@pytest.fixture(scope="session")
def tiny_defects(tmp_path_factory) -> Path:
    """A small mixed defect set (16 objects x 3 pairs, scratches and dents, 60% defective) for
    the quick forms of ``bench adapt`` and ``bench fusion``; written once per session, read only."""
    data = tmp_path_factory.mktemp("defects") / "defects"
    write_dataset(
        data,
        SimConfig(objects=16, pairs_per_object=3, seed=7, defect_rate=0.6, defect_types=("scratch", "dent"),
                  workers=1, baselines=False, clips=False),
        progress=False,
    )  # fmt: skip
    return data
