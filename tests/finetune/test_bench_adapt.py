from benchmarks import adapt
from vitatouch.sim.writer import SimConfig, write_dataset


def test_adapt_bench_reports_the_table_shape(test_checkpoint, tmp_path, monkeypatch):
    data = tmp_path / "defects"
    write_dataset(
        data,
        SimConfig(
            objects=16,
            pairs_per_object=3,
            seed=7,
            defect_rate=0.6,
            defect_types=("scratch", "dent"),
            workers=1,
            baselines=False,
        ),
        progress=False,
    )
    monkeypatch.setenv("VITATOUCH_BENCH_DEFECT_DATA", str(data))
    result = adapt.run(quick=True, checkpoint=str(test_checkpoint), out_dir=tmp_path / "adapters")
    (cell,) = result["cells"]
    assert cell["categories"] == 2 and cell["k"] == 2 and cell["paper"] is None
    for variant in ("full", "vision", "tactile", "prototype"):
        assert 0.0 <= cell[variant]["accuracy"] <= 1.0
    assert cell["full"]["wall_s"] > 0 and isinstance(cell["full_ahead"], bool)
    assert "| 2 | 2 |" in result["markdown"]
    assert (tmp_path / "adapters" / "defect_presence-k2-full" / "adapter_model.safetensors").is_file()
