"""``vitatouch import|export|backup`` as scripts call them: one JSON line, or one error line."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from storage.repository import Store
from tests.storage.conftest import png_bytes

ROOT = Path(__file__).resolve().parents[2]


def vitatouch(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=timeout,
    )


def _dataset(root: Path, *, bad_rows: bool) -> Path:
    root.mkdir(parents=True)
    for i in range(3):
        (root / f"rgb{i}.png").write_bytes(png_bytes(700 + i))
        (root / f"tac{i}.png").write_bytes(png_bytes(800 + i))
    rows = [[f"rgb{i}.png", f"tac{i}.png", "", f"P{i}", "Hard" if i else "Soft", "Normal"] for i in range(3)]
    if bad_rows:
        (root / "broken.png").write_bytes(png_bytes(900)[:80])  # cut short
        rows += [
            ["gone.png", "tac0.png", "", "P9", "Hard", "Normal"],  # line 5
            ["broken.png", "", "", "P9", "Hard", "Normal"],
        ]  # line 6
    with open(root / "manifest.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["rgb", "tactile", "tactile_background", "part_id", "hardness", "defect"])
        w.writerows(rows)
    return root


def _one_json_line(done: subprocess.CompletedProcess) -> dict:
    lines = done.stdout.splitlines()
    assert len(lines) == 1, done.stdout
    return json.loads(lines[0])


def test_import_export_backup_succeed(tmp_path) -> None:
    data = tmp_path / "data"
    src = _dataset(tmp_path / "ds", bad_rows=False)
    db = ["--data-dir", str(data)]

    # --db names the SQLite file; its folder is the data dir (blobs beside it).
    done = vitatouch(
        "import",
        "--db",
        f"sqlite:///{data / 'vitatouch.db'}",
        "--format",
        "folder",
        "--operator",
        "robot",
        str(src / "manifest.csv"),
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr
    assert done.stderr == ""
    assert _one_json_line(done) | {"errors": []} == {
        "rows": 3,
        "added": 3,
        "existing": 0,
        "labels_written": 6,
        "failed": 0,
        "errors": [],
    }
    out = tmp_path / "exports" / "jsonl"
    done = vitatouch("export", *db, "--format", "jsonl", str(out), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    summary = _one_json_line(done)
    assert summary["samples"] == 3 and summary["images_copied"] == 6
    assert len((out / "samples.jsonl").read_text().splitlines()) == 3

    pq = tmp_path / "exports" / "store.parquet"
    done = vitatouch("export", *db, "--format", "parquet", str(pq), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert _one_json_line(done)["files"][0] == str(pq) and pq.is_file()

    bk = tmp_path / "backup"
    done = vitatouch("backup", *db, "--out", str(bk), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    summary = _one_json_line(done)
    assert summary["integrity_check"] == "ok" and summary["blobs"] == 6
    with Store(bk) as restored:
        assert restored.page_samples().total == 3

    done = vitatouch("backup", *db, "--out", str(bk), cwd=tmp_path)  # not empty any more
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.splitlines() == [f"vitatouch backup: error: backup folder {bk} is not empty"]


def test_import_with_bad_rows_skips_them(tmp_path) -> None:
    src = _dataset(tmp_path / "ds", bad_rows=True)
    done = vitatouch(
        "import", "--data-dir", str(tmp_path / "data"), "--format", "folder", str(src), cwd=tmp_path
    )
    # Rows failed: not a success (issue 27: it exited 0 with "failed": 70), and the last line
    # says how many.
    assert done.returncode == 1, done.stderr
    report = _one_json_line(done)
    assert (report["rows"], report["added"], report["failed"]) == (5, 3, 2)
    lines = done.stderr.splitlines()
    assert len(lines) == 3, done.stderr
    assert lines[-1].startswith("vitatouch import: 2 of 5 rows failed (3 stored)"), lines[-1]
    assert lines[0].startswith("vitatouch import: skipped manifest.csv line 5: ")
    assert "does not exist" in lines[0]
    assert lines[1].startswith("vitatouch import: skipped manifest.csv line 6: ")
    assert "truncated or corrupt" in lines[1]
    assert "Traceback" not in done.stderr


@pytest.fixture(scope="module")
def bad_runs(tmp_path_factory) -> dict[str, tuple[str, subprocess.CompletedProcess]]:
    """Every bad-input case, run side by side (each is a fresh interpreter: ~2 s)."""
    tmp = tmp_path_factory.mktemp("cli-bad")
    data = str(tmp / "data")
    no_cols = tmp / "nocols"
    no_cols.mkdir()
    (no_cols / "manifest.csv").write_text("image,touch,defect\na.png,b.png,Normal\n")
    a_file = tmp / "a_file"
    a_file.write_text("in the way")
    not_a_db = tmp / "notes.db"
    not_a_db.write_text("this is not a database, just some text that is long enough " * 20)
    unreachable = "postgresql+psycopg://nobody@127.0.0.1:1/x"
    cases = {
        "missing_src": ("import", ["import", "--data-dir", data, "--format", "folder", str(tmp / "nowhere")]),
        "no_rgb_tactile_columns": (
            "import",
            ["import", "--data-dir", data, "--format", "folder", str(no_cols)],
        ),
        "unreachable_db": (
            "import",
            ["import", "--db", unreachable, "--data-dir", data, "--format", "folder", str(no_cols)],
        ),
        "not_a_url": ("export", ["export", "--db", "not a url", "--format", "jsonl", str(tmp / "out")]),
        "not_a_database_file": (
            "export",
            ["export", "--db", f"sqlite:///{not_a_db}", "--format", "jsonl", str(tmp / "out")],
        ),
        "export_parent_is_file": (
            "export",
            ["export", "--data-dir", data, "--format", "jsonl", str(a_file / "out")],
        ),
        "unknown_format": ("import", ["import", "--data-dir", data, "--format", "coco", str(no_cols)]),
    }
    with ThreadPoolExecutor(max_workers=4) as pool:
        futures = {k: pool.submit(vitatouch, *argv, cwd=tmp) for k, (_, argv) in cases.items()}
        return {k: (cases[k][0], f.result()) for k, f in futures.items()}


BAD = [
    "missing_src",
    "no_rgb_tactile_columns",
    "unreachable_db",
    "not_a_url",
    "not_a_database_file",
    "export_parent_is_file",
]

WHY = {
    "missing_src": "does not exist",
    "no_rgb_tactile_columns": "lacks the column(s) rgb, tactile",
    "unreachable_db": "cannot open the database postgresql+psycopg://nobody@127.0.0.1:1/x",
    "not_a_url": "is not a database URL",
    "not_a_database_file": "file is not a database",
    "export_parent_is_file": "is a file, not a folder",
}


@pytest.mark.parametrize("case", BAD)
def test_bad_input_is_one_error_line(bad_runs, case) -> None:
    cmd, done = bad_runs[case]
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert "Traceback" not in done.stderr
    lines = done.stderr.splitlines()
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith(f"vitatouch {cmd}: error: "), lines[0]
    assert WHY[case] in lines[0], lines[0]
    assert done.stdout == ""


def test_unknown_format_is_argparse_usage(bad_runs) -> None:
    _, done = bad_runs["unknown_format"]
    assert done.returncode == 2 and done.stdout == ""
    assert "Traceback" not in done.stderr
    assert "usage: vitatouch import" in done.stderr
    assert "invalid choice: 'coco'" in done.stderr


def test_export_of_a_missing_store_creates_nothing(tmp_path) -> None:
    import subprocess
    import sys

    nowhere = tmp_path / "nowhere"
    for cmd in (
        ["export", "--data-dir", str(nowhere), "--format", "parquet", str(tmp_path / "x.parquet")],
        ["backup", "--data-dir", str(nowhere), "--out", str(tmp_path / "bk")],
    ):
        proc = subprocess.run(
            [sys.executable, "-m", "cli", *cmd], capture_output=True, text=True, timeout=120
        )
        assert proc.returncode == 2 and "no store at" in proc.stderr
        assert proc.stderr.count("\n") == 1
    assert not nowhere.exists()
