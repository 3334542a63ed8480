"""``vitatouch bench calibration`` on the test preset: a calibration read across sets through the
station's own confidence path, and one fitted per set as ``recalibrate`` fits it."""

from __future__ import annotations

import json
import shutil

import pytest

from benchmarks import calibration
from cli import main


@pytest.fixture(scope="module")
def calibrated_checkpoint(test_checkpoint, tmp_path_factory):
    """The test checkpoint with a recalibration in meta.json: a temperature and a map."""
    from vitatouch.checkpoint import update_meta

    out = tmp_path_factory.mktemp("cal") / "ck"
    shutil.copytree(test_checkpoint, out)
    entry = {"temperature": 1.7, "confidence_map": {"x": [0.5, 0.8, 1.0], "y": [0.5, 0.6, 0.9]}}
    update_meta(out, calibration={"hardness": entry, "roughness": {"temperature": 0.6}})
    return out


def test_the_checkpoints_calibration_reads_as_vitatouch_eval_shows_it(calibrated_checkpoint, tiny_data):
    from vitatouch.data import load_pairs
    from vitatouch.evaluate import evaluate_pairs
    from vitatouch.inference import Engine

    r = calibration.run(
        {"test": (str(tiny_data), ("test",)), "every": (str(tiny_data), None)},
        ("every", "test+every"),
        checkpoint=str(calibrated_checkpoint),
        draws=50,
        quick=True,
    )
    engine = Engine.load(calibrated_checkpoint, default_adapter=False)
    shown = evaluate_pairs(None, {}, load_pairs(tiny_data, splits=("test",)), engine=engine, progress=False)
    for task in calibration.TASKS:
        got = r["read"]["checkpoint"]["test"][task]
        assert got["ece"] == pytest.approx(shown["metrics"][f"{task}_ece"], abs=1e-4)
        assert got["accuracy"] == pytest.approx(shown["metrics"][f"{task}_accuracy"], abs=1e-4)
        spread = got["objects_resampled"]
        assert 0 <= spread["q5"] <= spread["median"] <= spread["q95"] <= 1
        assert got["objects"] < got["n"]  # each object touched more than once
    # Fitted on every pair (28 answers a task): a temperature, read on both sets.
    assert set(r["fitted"]["every"]) == set(calibration.TASKS)
    assert all(r["fitted"]["every"][t]["temperature"] > 0 for t in calibration.TASKS)
    assert set(r["read"]) == {"checkpoint", "fitted on every", "fitted on test+every"}
    assert r["fitted"]["test+every"]["hardness"]["n"] > r["fitted"]["every"]["hardness"]["n"]
    assert "| fitted on every |" in r["markdown"] and "(" in r["markdown"].split("| fitted on every |")[1]


@pytest.mark.parametrize(
    "sets, fit, words",
    [
        (None, None, "needs --sets"),
        ("a", None, "NAME=DIR[:SPLIT]"),
        ("a=/no/such/folder", None, "is not a folder"),
        ("a=DATA,a=DATA:test", None, "names 'a' twice"),
        ("a=DATA", "b", "--fit names sets that --sets does not give: b"),
        ("a=DATA", "a+c", "--fit names sets that --sets does not give: c"),
    ],
)
def test_bench_calibration_refuses_bad_sets_in_one_line(
    capsys, tiny_data, tmp_path, test_checkpoint, sets, fit, words
):
    argv = ["bench", "calibration", "--json", str(tmp_path / "c.json"), "--checkpoint", str(test_checkpoint)]
    if sets:
        argv += ["--sets", sets.replace("DATA", str(tiny_data))]
    if fit:
        argv += ["--fit", fit]
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and words in err, err
    assert not (tmp_path / "c.json").exists()


def test_bench_calibration_writes_json_and_markdown(capsys, tiny_data, tmp_path, test_checkpoint):
    out = tmp_path / "c.json"
    code = main(["bench", "calibration", "--sets", f"t={tiny_data}:test", "--json", str(out),
                 "--checkpoint", str(test_checkpoint), "--quick"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    figures = json.loads(out.read_text())["calibration"]
    assert figures["read"]["checkpoint"]["t"]["hardness"]["n"] > 0
    assert out.with_suffix(".md").read_text().startswith("| calibration | t |")
