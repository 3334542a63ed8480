import json

from benchmarks import adapt, defect_sets
from finetune.jobs import val_per_class
from tests.commandline import assert_refused_in_one_line, run_cli


def test_adapt_bench_reports_the_table_shape(test_checkpoint, tiny_defects, tmp_path):
    result = adapt.run(
        quick=True, checkpoint=str(test_checkpoint), out_dir=tmp_path / "adapters", defect_data=tiny_defects
    )
    (cell,) = result["cells"]
    assert cell["categories"] == 2 and cell["k"] == 2 and cell["paper"] is None
    assert cell["set"] == "mixed" and result["lines"] == []
    for variant in ("full", "lora_only", "vision", "tactile", "prototype"):
        assert 0.0 <= cell[variant]["accuracy"] <= 1.0
    assert set(cell["full"]["fusion"]) >= {"llm"}
    assert cell["full"]["wall_s"] > 0 and isinstance(cell["full_ahead"], bool)
    assert "| 2 | 2 |" in result["markdown"]
    assert (tmp_path / "adapters" / "mixed-defect_presence-k2-full" / "adapter_model.safetensors").is_file()
    # The quick bench tests the test split's first 8 pairs; the writer recorded their footprints.
    rows = [json.loads(line) for line in (tiny_defects / "pairs.jsonl").read_text().splitlines()]
    tested = [r for r in rows if r["split"] == "test"][:8]
    assert cell["test_defects_felt_by_touch"] == adapt._felt_by_touch(tested)
    assert all("defect_footprint_px" in r["truth"] for r in tested)


def test_adapt_bench_says_how_many_test_defects_touch_can_feel():
    def row(defect: str, footprint: int | None) -> dict:
        truth = {} if footprint is None else {"defect_footprint_px": footprint}
        return {"labels": {"defect": defect}, "truth": truth}

    rows = [row("Normal", 0), row("Dent", 120), row("Scratch", 0), row("Dent", 3), row("Scratch", 40)]
    assert adapt._felt_by_touch(rows) == 0.75  # three of the four defects leave a footprint
    assert adapt._felt_by_touch([row("Normal", 0)]) is None  # no defect to feel
    assert adapt._felt_by_touch([*rows, row("Dent", None)]) is None  # data from before the field


def test_the_lines_table_is_the_mean_of_the_lines_cells():
    def cell(line, full, vision):
        return {"set": line, "categories": 2, "k": 5, "paper": 90.0,
                "full": {"accuracy": full, "wall_s": 10.0}, "vision": {"accuracy": vision},
                "lora_only": {"accuracy": 0.5}}  # fmt: skip

    (avg,) = adapt.average([cell("a", 1.0, 0.5), cell("b", 0.8, 0.9)])
    assert avg["full"]["accuracy"] == 0.9 and avg["vision"]["accuracy"] == 0.7
    assert avg["lines"] == ["a", "b"] and avg["full_ahead"] and avg["meets_paper"]
    assert "| lines | 2 | 5 | 90.0% | 50.0% | 70.0% |" in adapt.markdown([avg])

    # Equal means that float sums leave a last bit apart are a tie, not a lead: the same three
    # accuracies summed in two orders give 0.20000000000000004 and 0.19999999999999998.
    def tied(line, full, touch):
        return {"set": line, "categories": 5, "k": 15, "paper": 85.3,
                "full": {"accuracy": full, "wall_s": 10.0}, "tactile": {"accuracy": touch}}  # fmt: skip

    fulls = [0.1, 0.2, 0.3]
    (avg,) = adapt.average(
        [tied(str(i), f, t) for i, (f, t) in enumerate(zip(fulls, fulls[::-1], strict=True))]
    )
    assert avg["full"]["accuracy"] > avg["tactile"]["accuracy"]  # in the last bit
    assert not avg["full_ahead"]


def test_the_few_shot_examples_of_a_class_come_from_as_many_parts_as_there_are():
    # 12 parts a class, 7 touches each: K=5 is five parts, not one part's five touches.
    rows = [
        {"pair_id": f"{c}{o}-{t}", "object_id": f"{c}{o}", "labels": {"defect": c}}
        for c in ("Normal", "Dent")
        for o in range(12)
        for t in range(7)
    ]
    for k, parts in ((5, 5), (15, 9), (50, 9)):
        train, val = defect_sets.split_k(rows, "defect", k, seed=k)
        for c in ("Normal", "Dent"):
            mine = [r for r in train if r["labels"]["defect"] == c]
            assert len(mine) == k and len({r["object_id"] for r in mine}) == parts
            held = [r for r in val if r["labels"]["defect"] == c]  # a quarter of the parts
            assert len(held) == val_per_class(k) and len({r["object_id"] for r in held}) == 3
        assert not {r["object_id"] for r in train} & {r["object_id"] for r in val}  # by part
    train, _ = defect_sets.split_k(rows, "defect", 5, seed=5, spread=False)  # the earlier protocol
    assert len({r["object_id"] for r in train if r["labels"]["defect"] == "Dent"}) == 1


def test_bench_adapt_runs_in_pieces_from_the_command_line(test_checkpoint, tiny_defects, tmp_path):
    data = tiny_defects
    out, partial = tmp_path / "adapt.json", tmp_path / "cells.json"
    proc = run_cli(
        "bench", "adapt", "--quick", "--lines", "none", "--variants", "full", "--partial", str(partial),
        "--checkpoint", str(test_checkpoint), "--json", str(out), "--defect-data", str(data), timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    (cell,) = json.loads(out.read_text())["adapt"]["cells"]
    assert cell["set"] == "mixed" and "full" in cell and "vision" not in cell and "tactile" not in cell
    assert json.loads(partial.read_text())["cells"][0]["full"] == cell["full"]
    assert "| mixed | 2 | 2 |" in out.with_suffix(".md").read_text()


def test_bench_adapt_refuses_an_unknown_line_or_variant_in_one_line(tmp_path):
    out = tmp_path / "adapt.json"
    for args, words in (
        (["--lines", "machined_aluminium,teapots"], "unknown product line 'teapots'"),
        (["--variants", "full,audio"], "--variants takes full, vision, tactile"),
        (["--lines", "none", "--no-mixed"], "leaves no set to measure"),
        (["--quick", "--no-mixed"], "leaves no set to measure"),
    ):
        assert_refused_in_one_line(run_cli("bench", "adapt", "--json", str(out), *args), words)
    assert not out.exists()


def test_bench_adapt_no_mixed_alone_measures_the_default_lines(tmp_path):
    # --no-mixed with the default lines is the four-line table: it gets past the set check and
    # stops only at the missing checkpoint.
    out = tmp_path / "adapt.json"
    proc = run_cli("bench", "adapt", "--no-mixed", "--checkpoint", str(tmp_path / "none"), "--json", str(out))
    assert_refused_in_one_line(proc, "checkpoint")
    assert "no set to measure" not in proc.stderr
