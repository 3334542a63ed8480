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
        (["--label-set", "defect", "--k", "9"], "K=9 needs 9 examples per class"),
        (["--label-set", "defect", "--classes", "Normal"], "at least two classes"),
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
    assert summary["k"] == 2 and "all 6 train the adapter, measured by cross-validation" in r.stderr
    # A run that changes nothing says so and --activate leaves it inactive without --override
    # (issue 48); this one reads its classes, and is activated.
    nothing = summary["no_gain"]
    assert summary["activated"] == (nothing is None), summary
    if nothing is not None:
        assert "changes nothing" in r.stderr and "not activated without --override" in r.stderr
    else:
        assert "changes nothing" not in r.stderr and "; activated" in r.stdout
    # An adapter under the sorter's default bar is activated, and the engineer is told what
    # that means for the line; one at or over it is not warned about.
    from app.services import MIN_SORT_ACCURACY

    note = f"holds every part for a person with this adapter: {summary['after']['accuracy']:.1%}"
    if summary["activated"]:
        assert (note in r.stderr) == (summary["after"]["accuracy"] < MIN_SORT_ACCURACY), r.stderr
    # The JSON says what the adaptation chose: each component's validation accuracy and weight.
    components, fusion = summary["after"]["components"], summary["after"]["fusion"]
    assert {"vision", "tactile", "tactile_raw", "shared", "llm"} <= set(components)
    assert all(components[c]["weight"] == fusion[c] for c in fusion)
    assert set(summary["after"]["per_class_recall"]) == {"Normal", "Scratch", "Dent"}
    with Store(data_dir) as s:
        run = s.get_run(1)
        assert run.status == "succeeded" and run.metrics_after["no_gain"] == nothing
        active = s.active_adapter(run.base_model)
        assert (active is not None and active.id == summary["adapter_id"]) == summary["activated"]

    # The run's adapter installed as a copy of the checkpoint's starter: refused in one line
    # when the report is another adapter's, then copied, hashed and put on by Engine.load.
    import shutil

    from vitatouch.checkpoint import folder_sha256, read_meta
    from vitatouch.inference import Engine

    ckpt = tmp_path / "ckpt"
    shutil.copytree(test_checkpoint, ckpt)
    adapter = data_dir / "adapters" / summary["adapter"]
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({**summary, "adapter": "run9-other"}))
    for report, message in (
        (wrong, "reports adapter run9-other"),
        (tmp_path / "none.json", "not the --json report"),
    ):
        r = vitatouch(
            "starter",
            str(adapter),
            "--run",
            str(report),
            "--trained",
            "t",
            "--checkpoint",
            str(ckpt),
            cwd=tmp_path,
        )
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and message in r.stderr, r.stderr
        assert "default_adapter" not in read_meta(ckpt) and not (ckpt / "adapters").exists()
    r = vitatouch(
        "starter", str(adapter), "--run", str(out), "--trained", "adapt --k 2 on the test store",
        "--name", "starter-test", "--checkpoint", str(ckpt), cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    info = read_meta(ckpt)["default_adapter"]
    assert info["path"] == "adapters/starter-test" and info["sha256"] == folder_sha256(adapter)
    assert (
        info["metrics"]["accuracy"] == summary["after"]["accuracy"]
        and info["metrics"]["n"] == summary["after"]["n"]
    )
    engine = Engine.load(ckpt)
    assert engine.adapter_id == "starter-test" and set(engine.tasks["defect"]) == {
        "Normal",
        "Scratch",
        "Dent",
    }

    # Another adapter under the same name: meta.json's folder is never replaced in place. A
    # crash before meta.json is rewritten leaves the old starter loading as it was; the run
    # again installs the new one beside it, points meta.json at it, then removes the old one.
    import argparse

    import cli.model as cli_model

    other = tmp_path / "other" / adapter.name  # the run reports its adapter by name
    shutil.copytree(adapter, other)
    task_file = other / "vitatouch_task.json"
    task_file.write_text(task_file.read_text() + "\n")  # the same adapter, another hash
    args = argparse.Namespace(
        adapter=str(other), run=str(out), trained="t2", name="starter-test", checkpoint=str(ckpt)
    )
    with pytest.MonkeyPatch.context() as mp:

        def killed(*a, **k):
            raise KeyboardInterrupt("killed")

        mp.setattr("vitatouch.checkpoint.update_meta", killed)
        with pytest.raises(KeyboardInterrupt):
            cli_model.cmd_starter(args)
    assert read_meta(ckpt)["default_adapter"]["sha256"] == folder_sha256(adapter)
    assert Engine.load(ckpt).adapter_id == "starter-test"  # the old starter, its hash holding
    assert cli_model.cmd_starter(args) == 0
    info = read_meta(ckpt)["default_adapter"]
    assert info["path"] == f"adapters/starter-test-{folder_sha256(other)[:12]}"
    assert info["sha256"] == folder_sha256(other) and info["trained"] == "t2"
    assert sorted(p.name for p in (ckpt / "adapters").iterdir()) == [Path(info["path"]).name]
    assert Engine.load(ckpt).adapter_id == "starter-test"
    assert cli_model.cmd_starter(args) == 0  # the same again: already there, nothing copied
    assert read_meta(ckpt)["default_adapter"]["path"] == info["path"]


def test_adapt_queues_behind_a_running_worker_and_follows_the_run(data_dir, tmp_path, test_checkpoint):
    """With the data dir's worker busy (its lock held), the run joins the queue instead of
    being refused; when that worker goes, a worker is started for it and the CLI reports the
    result as if it had run the job itself."""
    import os
    import sys
    import time

    from finetune.jobs import worker_lock

    env = dict(os.environ, PYTHONPATH=str(cli_store.ROOT))
    argv = [sys.executable, "-m", "cli", "adapt", "--data-dir", str(data_dir)]
    argv += ["--label-set", "defect", "--k", "2"]
    argv += ["--classes", "Normal,Dent", "--checkpoint", str(test_checkpoint), "--max-epochs", "1"]
    argv += ["--top-layers", "1", "--json", str(tmp_path / "run.json")]
    with worker_lock(data_dir) as got:  # as a busy worker holds it
        assert got
        proc = subprocess.Popen(
            argv, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        deadline = time.monotonic() + 120
        with Store(data_dir) as s:
            while not s.runs() and time.monotonic() < deadline:
                assert proc.poll() is None, proc.communicate()
                time.sleep(0.2)
            run = s.runs()[0]
            assert run.status == "queued" and run.hyperparameters["classes"] == ["Normal", "Dent"]
    try:
        out, err = proc.communicate(timeout=300)
    finally:
        # The worker it started ("--": the pattern itself starts with dashes).
        subprocess.run(["pkill", "-f", "--", f"--data-dir {data_dir}"], check=False)
    assert proc.returncode == 0, err
    assert "is queued there" in err and "run 1: adapter run1-defect" in out
    assert "holds every part" not in err  # not activated: nothing changes on the line
    summary = json.loads((tmp_path / "run.json").read_text())
    assert summary["after"]["held_out"] == "cross-validated" and set(
        summary["after"]["per_class_recall"]
    ) == {
        "Normal",
        "Dent",
    }
    with Store(data_dir) as s:
        assert s.get_run(1).status == "succeeded"
