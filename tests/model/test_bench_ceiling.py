from benchmarks import ceiling
from vitatouch.sim.writer import SimConfig, write_dataset


def _sim(path, seed):
    cfg = SimConfig(objects=12, pairs_per_object=3, seed=seed, defect_rate=0.6, workers=1, baselines=False)
    write_dataset(path, cfg, progress=False)
    return path


def test_ceiling_bench_trains_both_supervised_models_and_reports_each_epoch(tmp_path, monkeypatch):
    props, defects = _sim(tmp_path / "props", 3), _sim(tmp_path / "defects", 4)
    monkeypatch.setenv("VITATOUCH_BENCH_PROPERTY_DATA", str(props))
    monkeypatch.setenv("VITATOUCH_BENCH_DEFECT_DATA", str(defects))
    result = ceiling.run(quick=True)
    p, d = result["properties"], result["defects"]
    (epoch,) = p["epochs"]
    for split in ("val", "test"):
        assert set(epoch[split]) == {"hardness", "roughness", "material"}
        assert all(0.0 <= a <= 1.0 for a in epoch[split].values())
    assert p["test_at_best_val"] == p["test_max_over_epochs"] == epoch["test"] and p["pairs"]["train"] == 12
    (d_epoch,) = d["epochs"]
    assert 0.0 <= d_epoch["balanced_accuracy"] == d["balanced_accuracy_last"] <= 1.0
    assert d["train_pairs"] == 16 and d["frame"] == [80, 60]
    assert {o.split("/")[0] for o in d["test_objects"]} == {"defects"}
    assert {o.split("/")[0] for o in d["train_objects"]} == {"defects", "props"}  # both sets train


def test_the_defect_ceiling_never_trains_on_a_test_object(tmp_path, monkeypatch):
    """Given the same folder as both sets, the property set's pairs of the defect set's test
    objects stay out of training."""
    data = _sim(tmp_path / "both", 5)
    monkeypatch.setenv("VITATOUCH_BENCH_DEFECT_DATA", str(data))
    result = ceiling.defects(data, quick=True)
    tested, trained = set(result["test_objects"]), set(result["train_objects"])
    assert tested and not tested & trained
    assert len(trained) == 12 - len(tested)  # every other object trains
