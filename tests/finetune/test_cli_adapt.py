"""``vitatouch adapt`` as an engineer calls it: progress on stderr, one summary line, --json."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from storage.repository import Store
from tests.finetune.test_adapt import _populate
from tests.storage import test_cli_store as cli_store


def vitatouch(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return cli_store.vitatouch(*args, cwd=cwd, timeout=300)  # adaptation takes longer than import


@pytest.fixture
def data_dir(tmp_path):
    with Store(tmp_path / "data") as s:
        _populate(s)
        s.create_label_set("fresh", ["A", "B"])
    return tmp_path / "data"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--label-set", "nope"], "no label set 'nope'"),
        (["--label-set", "defect", "--k", "9"], "needs at least 10 examples per class"),
        (["--label-set", "fresh"], "has no labelled examples yet"),
    ],
)
def test_adapt_refuses_in_one_line_and_queues_nothing(data_dir, tmp_path, args, message):
    r = vitatouch("adapt", "--data-dir", str(data_dir), *args, cwd=tmp_path)
    assert r.returncode == 2  # the CLI's exit status for a user's error
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], r.stderr
    with Store(data_dir) as s:
        assert s.runs() == []


def test_adapt_runs_writes_json_and_activates(data_dir, tmp_path, test_checkpoint):
    out = tmp_path / "run.json"
    r = vitatouch(
        "adapt",
        "--data-dir",
        str(data_dir),
        "--label-set",
        "defect",
        "--k",
        "2",
        "--json",
        str(out),
        "--checkpoint",
        str(test_checkpoint),
        "--max-epochs",
        "2",
        "--top-layers",
        "1",
        "--activate",
        "--operator",
        "ana",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert "training" in r.stderr and "run 1: adapter run1-defect" in r.stdout
    summary = json.loads(out.read_text())
    assert summary["activated"] and summary["k"] == 2
    assert set(summary["after"]["per_class_recall"]) == {"Normal", "Scratch", "Dent"}
    with Store(data_dir) as s:
        run = s.get_run(1)
        assert run.status == "succeeded"
        active = s.active_adapter(run.base_model)
        assert active is not None and active.id == summary["adapter_id"]


def test_adapt_refuses_while_a_worker_runs_for_the_data_dir(data_dir, tmp_path):
    from finetune.jobs import worker_lock

    with worker_lock(data_dir) as got:  # as a running worker holds it
        assert got
        r = vitatouch("adapt", "--data-dir", str(data_dir), "--label-set", "defect", "--k", "2", cwd=tmp_path)
    assert r.returncode == 2 and "worker (the app's) runs for this data dir" in r.stderr
    with Store(data_dir) as s:
        assert s.runs() == []
