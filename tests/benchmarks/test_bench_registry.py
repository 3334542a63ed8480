"""One way to start a benchmark: ``vitatouch bench NAME``, whose flags are the keyword options of
the benchmark's ``run``, recorded in its output; a flag it does not read is refused."""

from __future__ import annotations

import importlib
import inspect

import pytest

from cli import main
from cli.bench import BENCHMARKS, PARSE, _flag


@pytest.mark.parametrize("name", sorted(BENCHMARKS))
def test_every_option_a_benchmark_reads_is_a_keyword_of_its_run_and_a_flag(name):
    bench = BENCHMARKS[name]
    params = inspect.signature(importlib.import_module(bench.module).run).parameters
    keywords = {n for n, p in params.items() if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)}
    assert set(bench.options) <= keywords, f"{name}: run() takes no {set(bench.options) - keywords}"
    assert set(bench.needs) <= set(bench.options)
    from cli import build_parser

    bench_parser = build_parser()._subparsers._group_actions[0].choices["bench"]
    dests = {a.dest for a in bench_parser._actions}
    assert set(bench.options) <= dests, f"{name}: no flag for {set(bench.options) - dests}"
    assert set(PARSE) <= dests


def test_no_benchmark_reads_its_options_from_the_environment():
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[2] / "benchmarks"
    reads = [p.name for p in root.glob("*.py") if "VITATOUCH_BENCH_" in p.read_text(encoding="utf-8")]
    assert not reads


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["bench", "reconstruct", "--draws", "3"], "bench reconstruct does not read --draws"),
        (["bench", "latency", "--label-set", "x", "--no-mixed"], "does not read --label-set, --no-mixed"),
        (["bench", "all", "--label-set", "x"], "bench all does not read --label-set"),
        (["bench", "real", "--label-set", "hardness"], "bench real needs --data"),
        (["bench", "press-reader"], "bench press-reader needs --data"),
        (["bench", "calibration"], "bench calibration needs --sets"),
        (["bench", "latency", "--data", "/no/such/folder"], "--data /no/such/folder is not a folder"),
        (["bench", "fusion", "--draws", "0"], "--draws must be a whole number of at least 1"),
        (["bench", "familiarity", "--k", "ten"], "--k takes whole numbers"),
    ],
)
def test_a_flag_the_benchmark_cannot_take_is_refused_in_one_line_before_any_work(
    tmp_path, capsys, argv, words
):
    out = tmp_path / "out.json"
    assert main([*argv, "--json", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err
    assert not out.exists()


def test_a_flag_is_named_as_the_user_typed_it():
    assert _flag("ks") == "--k" and _flag("label_set") == "--label-set" and _flag("mixed") == "--no-mixed"
