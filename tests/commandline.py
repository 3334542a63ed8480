"""Running ``vitatouch`` as a user does, in a child process, for the command-line tests."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run_cli(*args: str, env: dict | None = None, timeout: int = 300) -> subprocess.CompletedProcess:
    """``python -m cli ARGS`` from the repository root, its output captured."""
    return subprocess.run(
        [sys.executable, "-m", "cli", *args],
        cwd=REPO, capture_output=True, text=True, timeout=timeout, check=False, env=env,
    )  # fmt: skip


def assert_refused_in_one_line(proc: subprocess.CompletedProcess, words: str) -> None:
    """Exit status 2, no traceback, and one line of stderr that says ``words``."""
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and words in proc.stderr, proc.stderr
