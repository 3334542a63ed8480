"""``vitatouch bench fusion``: the rules that weigh stage 3's heads, held against each other."""

import json

import numpy as np
import pytest
import torch

from benchmarks import fusion
from finetune.heads import RULES, weigh
from tests.commandline import assert_refused_in_one_line, run_cli


def _log_probs(y: torch.Tensor, right: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    hit = torch.rand(len(y), generator=g) < right
    guess = torch.where(hit, y, (y + 1) % 3)
    p = torch.full((len(y), 3), 0.05)
    p[torch.arange(len(y)), guess] = 0.9
    return torch.log(p / p.sum(1, keepdim=True))


def test_each_rule_weighs_the_heads_its_own_way():
    y = torch.arange(90) % 3
    oof = {"good": _log_probs(y, 0.9, 1), "flat": torch.full((90, 3), -float(np.log(3.0)))}
    assert weigh(oof, y, "equal") == {"good": 1.0, "flat": 1.0}
    stacked, forward = weigh(oof, y, "stack"), weigh(oof, y, "forward")
    assert set(stacked) == {"good"} and set(forward) == {"good"}  # the flat head earns nothing
    assert weigh({}, y, "forward") == {} and weigh({}, y, "stack") == {}
    with pytest.raises(ValueError, match="unknown fusion rule 'vote'"):
        weigh(oof, y, "vote")
    assert RULES[0] == "stack"  # the rule adaptation uses is the first the bench reports


def test_the_lines_table_is_the_mean_of_the_lines_cells_per_rule():
    def cell(line, stack, forward):
        return {"set": line, "categories": 2, "k": 5, "paper": 90.0,
                "stack": {"accuracy": stack, "no_head": 0}, "forward": {"accuracy": forward, "no_head": 1},
                "equal": {"accuracy": 0.5, "no_head": 0}}  # fmt: skip

    (avg,) = fusion.average([cell("a", 1.0, 0.5), cell("b", 0.8, 0.7)])
    assert avg["stack"]["accuracy"] == pytest.approx(0.9) and avg["forward"]["accuracy"] == pytest.approx(0.6)
    assert avg["forward"]["no_head"] == 2 and avg["lines"] == ["a", "b"]
    table = fusion.markdown([avg])
    assert "| lines | 2 | 5 | 90.0% | 60.0% (2 none) | 50.0% | 90.0% |" in table


def test_bench_fusion_runs_from_the_command_line(test_checkpoint, tiny_defects, tmp_path):
    data = tiny_defects
    out = tmp_path / "fusion.json"
    proc = run_cli(
        "bench", "fusion", "--quick", "--lines", "none", "--checkpoint", str(test_checkpoint),
        "--json", str(out), "--defect-data", str(data), timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    figures = json.loads(out.read_text())["fusion"]
    (cell,) = figures["cells"]
    rows = [json.loads(line) for line in (data / "pairs.jsonl").read_text().splitlines()]
    tested = [r for r in rows if r["split"] == "test"][:8]  # --quick tests the first 8 at most
    assert cell["set"] == "mixed" and cell["draws"] == 2 and cell["test_n"] == len(tested) > 0
    for rule in RULES:
        assert 0.0 <= cell[rule]["accuracy"] <= 1.0 and 0 <= cell[rule]["no_head"] <= 2
    assert "| mixed | 2 | 2 |" in out.with_suffix(".md").read_text()


def test_bench_fusion_refuses_no_draws_or_an_unknown_line_in_one_line(tmp_path):
    out = tmp_path / "fusion.json"
    for args, words in (
        (["--draws", "0"], "--draws must be a whole number of at least 1"),
        (["--lines", "teapots"], "unknown product line 'teapots'"),
    ):
        assert_refused_in_one_line(run_cli("bench", "fusion", "--json", str(out), *args), words)
    assert not out.exists()
