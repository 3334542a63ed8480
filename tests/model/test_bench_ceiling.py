import pytest

from benchmarks import ceiling
from cli import main
from vitatouch.errors import VitaTouchError
from vitatouch.sim.writer import SimConfig, write_dataset


def _small_sets(monkeypatch, seed):
    """Kept line sets of :func:`_sim`'s size are what the bench makes, for this test."""
    from benchmarks import defect_sets

    small = {"objects": 12, "pairs_per_object": 3, "seed": seed, "defect_rate": 0.6}
    monkeypatch.setattr(defect_sets, "SET_CONFIG", small)


def _sim(path, seed, **kinds):
    cfg = SimConfig(
        objects=12, pairs_per_object=3, seed=seed, defect_rate=0.6, workers=1, baselines=False, **kinds
    )
    write_dataset(path, cfg, progress=False)
    return path


def test_ceiling_bench_trains_both_supervised_models_and_reports_each_epoch(tmp_path):
    props, defects = _sim(tmp_path / "props", 3), _sim(tmp_path / "defects", 4)
    result = ceiling.run(quick=True, property_data=props, defect_data=defects)
    p, d = result["properties"], result["defects"]
    (epoch,) = p["epochs"]
    for split in ("val", "test"):
        assert set(epoch[split]) == {"hardness", "roughness", "material"}
        assert all(0.0 <= a <= 1.0 for a in epoch[split].values())
    assert p["test_at_best_val"] == p["test_max_over_epochs"] == epoch["test"] and p["pairs"]["train"] == 12
    # the set has press clips: the same reference on the press, the same pairs
    press = result["properties_press"]
    assert press["frames"] == 5 and p["frames"] == 1 and press["pairs"] == p["pairs"]
    assert set(press["epochs"][0]["test"]) == {"hardness", "roughness", "material"}
    (d_epoch,) = d["epochs"]
    assert 0.0 <= d_epoch["balanced_accuracy"] == d["balanced_accuracy_last"] <= 1.0
    assert d["train_pairs"] == 16 and d["frame"] == [80, 60]
    assert {o.split("/")[0] for o in d["test_objects"]} == {"defects"}
    assert {o.split("/")[0] for o in d["train_objects"]} == {"defects", "props"}  # both sets train
    assert "defects_lines" not in result  # --quick trains no line's reference unless named


def test_the_line_reference_trains_on_the_lines_pool_and_tests_on_its_held_out_parts(tmp_path, monkeypatch):
    from benchmarks.defect_sets import pair_rows

    _small_sets(monkeypatch, 8)
    line = _sim(tmp_path / "lines" / "cast_iron_housing", 8, line="cast_iron_housing", clips=False)
    result = ceiling.run(
        quick=True,
        lines=("cast_iron_housing",),
        lines_dir=tmp_path / "lines",
        property_data=_sim(tmp_path / "props", 3),
        defect_data=_sim(tmp_path / "defects", 4),
    )
    ref = result["defects_lines"]["cast_iron_housing"]
    assert ref["line"] == "cast_iron_housing" and len(ref["epochs"]) == 1
    rows = pair_rows(line)
    held = {f"cast_iron_housing/{r['object_id']}" for r in rows if r["split"] == "test"}
    pool = {f"cast_iron_housing/{r['object_id']}" for r in rows if r["split"] != "test"}
    # the line's own parts only: its held-out parts test, every other one trains
    assert set(ref["test_objects"]) == held and set(ref["train_objects"]) == pool and held and pool
    assert 0.0 <= ref["balanced_accuracy_last"] <= 1.0
    # the mixed-data reference's encoder, frozen, probed few-shot on the line beside ImageNet's
    probes = result["defects"]["line_probes"]["cast_iron_housing"]
    assert set(probes) == {"test_pairs", "imagenet", "trained_on_defects"} and probes["test_pairs"] > 0
    for name in ("imagenet", "trained_on_defects"):
        (score,) = probes[name].values()
        assert list(probes[name]) == ["k2"] and (score is None or 0.0 <= score <= 1.0)


@pytest.mark.parametrize(
    ("flags", "refusal"),
    [
        (["--lines", "cast_iron_housing,teapots"], "--lines: unknown product line 'teapots'"),
        (["--epochs", "-3"], "--epochs must be a whole number of at least 0, not -3"),
        (
            ["--epochs", "0"],
            "bench ceiling: --epochs 0 trains nothing; it is for --lines-only (the probes alone)",
        ),
        (["--source", "maybe"], "--source takes difference, deformation separated by commas"),
        (["--draws", "2"], "bench ceiling does not read --draws"),
    ],
)
def test_a_bad_ceiling_flag_is_refused_in_one_line_before_anything_is_generated(
    tmp_path, capsys, flags, refusal
):
    props = tmp_path / "never-read"
    props.mkdir()
    argv = ["bench", "ceiling", "--quick", "--property-data", str(props), "--json", str(tmp_path / "o.json")]
    assert main([*argv, *flags]) == 2
    err = capsys.readouterr().err
    assert refusal in err and len(err.strip().splitlines()) == 1
    assert not any(props.iterdir()) and not (tmp_path / "o.json").exists()


def test_the_defect_ceiling_never_trains_on_a_test_object(tmp_path):
    """Given the same folder as both sets, the property set's pairs of the defect set's test
    objects stay out of training."""
    data = _sim(tmp_path / "both", 5)
    result = ceiling.defects(data, quick=True, sets={"defect_data": data})
    tested, trained = set(result["test_objects"]), set(result["train_objects"])
    assert tested and not tested & trained
    assert len(trained) == 12 - len(tested)  # every other object trains


def test_the_press_reads_the_frames_the_model_reads(tmp_path):
    """A pair's press gives the model's selected frames (the deepest last, at position 0), and a
    pair without a clip its one frame repeated."""
    from pathlib import Path

    import numpy as np

    from benchmarks.defect_sets import pair_rows
    from vitatouch.tactile.clip import read_clip

    data = _sim(tmp_path / "p", 6)
    row = pair_rows(data)[0]
    press, positions = ceiling._press(data, row, (64, 48), 5)
    assert (
        press.shape == (5, 48, 64, 3)
        and positions[-1] == 0
        and list(positions) == sorted(positions, reverse=True)
    )
    deepest = {
        **row,
        "tactile": str(Path(row["tactile_clip"]) / read_clip(data / row["tactile_clip"]).names[-1]),
    }
    assert np.array_equal(press[-1], ceiling._touch(data, deepest, (64, 48)))
    one, at = ceiling._press(data, {**row, "tactile_clip": None}, (64, 48), 5)
    assert (one == one[-1]).all() and not at.any()


def test_a_deformation_image_saturates_a_pit_deeper_than_the_grit():
    import numpy as np

    h = np.full((48, 64), 0.1, np.float32)
    h[20:24, 30:34] = 0.0  # a pit the gel cannot follow: no deformation there
    img = ceiling.deformation_image(h)
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8
    assert img[22, 32, 0] < 40 and abs(int(img[5, 5, 0]) - 128) <= 1  # detail: the pit, flat elsewhere
    assert img[5, 5, 1] == 60 and img[22, 32, 1] == 0  # depth, 1/600 mm a level


def test_the_line_reference_on_the_true_deformation_reads_the_same_touches(tmp_path, monkeypatch):
    """``--source difference,deformation``: the per-line reference again on VitaSim's
    ground-truth deformation, on the same parts and touches; a kept set without maps is
    written again with them (the same pairs), and a missing map is one line."""
    import json

    from benchmarks.defect_sets import pair_rows

    _small_sets(monkeypatch, 8)
    line = _sim(tmp_path / "lines" / "ceramic_tile", 8, line="ceramic_tile", clips=False)
    result = ceiling.run(
        quick=True,
        lines=("ceramic_tile",),
        sources=("difference", "deformation"),
        lines_dir=tmp_path / "lines",
        property_data=_sim(tmp_path / "props", 3),
        defect_data=_sim(tmp_path / "defects", 4),
    )
    frame, truth = (
        result["defects_lines"]["ceramic_tile"],
        result["defects_lines_deformation"]["ceramic_tile"],
    )
    assert frame["source"] == "difference" and truth["source"] == "deformation" and len(truth["epochs"]) == 1
    for k in ("train_objects", "test_objects", "train_pairs", "test_pairs"):
        assert truth[k] == frame[k]
    assert 0.0 <= truth["balanced_accuracy_last"] <= 1.0
    assert not (line / "heightmaps").exists()  # the kept set is left as it was

    # a set written with its maps is read as it is
    with_maps = _sim(tmp_path / "maps", 8, line="ceramic_tile", clips=False, heightmaps=True)
    assert ceiling._deformation_set("ceramic_tile", with_maps) == (with_maps, None)
    row = pair_rows(with_maps)[0]
    assert ceiling._deformation(with_maps, row, (64, 48)).shape == (48, 64, 3)
    (with_maps / "heightmaps" / f"{row['pair_id']}.npy").unlink()
    with pytest.raises(
        VitaTouchError, match=r"is missing: the deformation reference needs a set written with --heightmaps"
    ):
        ceiling._deformation(with_maps, row, (64, 48))
    # a set that does not say how it was made is refused in one line, not guessed
    (line / "datasheet.json").write_text(json.dumps({"seed": 8}))
    with pytest.raises(VitaTouchError, match="cannot tell how the set was made"):
        ceiling._deformation_set("ceramic_tile", line)


def test_the_line_reference_runs_alone_from_the_command_line(tmp_path, monkeypatch, capsys):
    import json

    _small_sets(monkeypatch, 9)
    _sim(tmp_path / "lines" / "cast_iron_housing", 9, line="cast_iron_housing", clips=False, heightmaps=True)
    monkeypatch.setattr(ceiling, "line_defects", _quick(ceiling.line_defects))
    monkeypatch.setattr(ceiling, "_line_probes", _quick_probes(ceiling._line_probes))
    out = tmp_path / "lines.json"
    argv = [
        "bench",
        "ceiling",
        "--lines-only",
        "--lines",
        "cast_iron_housing",
        "--lines-dir",
        str(tmp_path / "lines"),
    ]
    assert main([*argv, "--source", "difference,deformation", "--epochs", "1", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["options"]["lines_only"] is True and result["options"]["epochs"] == 1  # the run says how
    by_source = result["ceiling"]["lines"]["cast_iron_housing"]
    assert set(by_source) == {"difference", "deformation"}
    for r in by_source.values():  # the trained reference and the few-shot probe
        assert len(r["epochs"]) == 1 and list(r["probes"]["imagenet"]) == ["k2"]
    table = out.with_suffix(".md").read_text()
    assert "| cast_iron_housing | deformation |" in table and "| cast_iron_housing | difference |" in table
    assert "probe k2" in table
    # --epochs 0: the probes alone
    assert main([*argv, "--source", "deformation", "--epochs", "0", "--json", str(out)]) == 0
    (alone,) = json.loads(out.read_text())["ceiling"]["lines"]["cast_iron_housing"].values()
    assert set(alone) == {"probes"}


def _quick(fn):
    def run(*args, **kwargs):
        return fn(*args, **{**kwargs, "quick": True})

    return run


def _quick_probes(fn):
    def run(encoders, lines, ks, wh, read=None):
        return fn(encoders, lines, (2,), (80, 60), read=read)

    return run


def test_a_kept_line_set_the_bench_would_not_make_is_refused_in_one_line(tmp_path, monkeypatch):
    """``--lines-dir`` reuses a line's set only if it is the one the bench generates: another
    seed or size, or another line's set under the name, is refused, not measured."""
    from benchmarks import defect_sets

    _sim(tmp_path / "lines" / "cast_iron_housing", 9, line="cast_iron_housing", clips=False)
    _sim(tmp_path / "lines" / "ceramic_tile", 9, line="cast_iron_housing", clips=False)  # misnamed
    with pytest.raises(VitaTouchError, match="not the cast_iron_housing set the bench makes"):
        defect_sets.defect_set("cast_iron_housing", lines_dir=tmp_path / "lines")  # seed 9, 12 objects
    _small_sets(monkeypatch, 9)
    kept, tmp = defect_sets.defect_set("cast_iron_housing", lines_dir=tmp_path / "lines")
    assert kept == tmp_path / "lines" / "cast_iron_housing" and tmp is None
    with pytest.raises(VitaTouchError, match="line 'cast_iron_housing'"):
        defect_sets.defect_set("ceramic_tile", lines_dir=tmp_path / "lines")
