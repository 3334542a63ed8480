"""Benchmarks behind ``vitatouch bench``: each module's ``run`` takes keyword options and returns
a JSON-able dict of figures; ``cli.bench.BENCHMARKS`` names them and the options each reads, the
one way to start one.

Timings are medians over repetitions measured in one run, with the machine's description, so
figures from different machines are never compared by accident.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path


def machine() -> dict:
    """What the figures were measured on."""
    import numpy as np

    return {"platform": platform.platform(), "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "numpy": np.__version__, **_provenance()}


def _provenance() -> dict:
    """The commit the figures were measured at (with ``+dirty`` where the tree had changes) and
    the date, so a figure on a page can be traced to its run."""
    import datetime as dt
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
        commit += "+dirty" if dirty else ""
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {"commit": commit, "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds")}


def real_data_dir() -> Path | None:
    """The shared real captures (``$VITATOUCH_REAL_DATA`` or ``../shared/data/real``), if present."""
    env = os.environ.get("VITATOUCH_REAL_DATA")
    candidates = [Path(env)] if env else []
    candidates.append(Path(__file__).resolve().parents[2] / "shared" / "data" / "real")
    candidates.append(Path.cwd().parent / "shared" / "data" / "real")
    return next((p for p in candidates if p.is_dir()), None)
