"""The simulated GelSight Mini units' calibrations: ``vitatouch calibrate-sim`` makes them as
the shipped ones were made, and the station picks each unit's own."""

from __future__ import annotations

import json

import numpy as np

from cli import main
from vitatouch.sim.writer import SimConfig, sensor_units
from vitatouch.tactile import optics
from vitatouch.tactile.calibration import Calibration
from vitatouch.tactile.sim_units import DEFAULT_CALIBRATION_DIR, default_calibration, nearest_calibration
from vitatouch.tactile.specs import GELSIGHT_MINI


def _unit_background(k: int) -> np.ndarray:
    unit = sensor_units(SimConfig())[k]
    return optics.render_background(GELSIGHT_MINI, unit, rng=np.random.default_rng([0, 3_000_017, k]))


def test_calibrate_sim_writes_one_calibration_a_unit_that_the_station_tells_apart(tmp_path, capsys):
    out = tmp_path / "units"
    assert main(["calibrate-sim", "--out", str(out), "--epochs", "2", "--quiet"]) == 0
    written = json.loads(capsys.readouterr().out)["calibrations"]
    assert [p.rsplit("/", 1)[-1] for p in written] == [f"unit{k}.safetensors" for k in range(4)]
    for k in range(4):
        cal = Calibration.load(out / f"unit{k}.safetensors")
        assert cal.meta["sim_unit"] == k and cal.meta["sim_seed"] == 0
        # the same unit's background thumbnail as the shipped calibration records
        shipped = Calibration.load(DEFAULT_CALIBRATION_DIR / f"unit{k}.safetensors")
        assert cal.meta["reference_background"] == shipped.meta["reference_background"]
        assert default_calibration(_unit_background(k), folder=out).meta["sim_unit"] == k
        assert nearest_calibration(_unit_background(k), out)[1] < 1.0  # its own unit: near 0


def test_calibrate_sim_refuses_a_file_for_a_folder_in_one_line(tmp_path, capsys):
    path = tmp_path / "a-file"
    path.write_text("x")
    assert main(["calibrate-sim", "--out", str(path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a file; give a folder" in err[0]
