from benchmarks import ceiling
from vitatouch.sim.writer import SimConfig, write_dataset


def test_ceiling_bench_trains_both_supervised_models_and_reports_each_epoch(tmp_path, monkeypatch):
    data = tmp_path / "sim"
    cfg = SimConfig(objects=12, pairs_per_object=3, seed=3, defect_rate=0.6, workers=1, baselines=False)
    write_dataset(data, cfg, progress=False)
    monkeypatch.setenv("VITATOUCH_BENCH_PROPERTY_DATA", str(data))
    monkeypatch.setenv("VITATOUCH_BENCH_DEFECT_DATA", str(data))
    result = ceiling.run(quick=True)
    props, defects = result["properties"], result["defects"]
    (epoch,) = props["epochs"]
    for split in ("val", "test"):
        assert set(epoch[split]) == {"hardness", "roughness", "material"}
        assert all(0.0 <= a <= 1.0 for a in epoch[split].values())
    assert props["best_test"] == epoch["test"] and props["pairs"]["train"] == 12
    (d_epoch,) = defects["epochs"]
    assert 0.0 <= d_epoch["balanced_accuracy"] <= 1.0
    assert d_epoch["auroc"] is None or 0.0 <= d_epoch["auroc"] <= 1.0
    assert defects["train_pairs"] == 16 and defects["test_pairs"] <= 8 and defects["frame"] == [80, 60]
    assert 0 < defects["train_defective"] < 16  # both classes in training (defect rate 0.6)
