"""Fixtures for the store: a Store on SQLite, and on a real PostgreSQL server where one can run.

PostgreSQL: ``VITATOUCH_TEST_PG_URL`` (an admin URL) if set; otherwise a throwaway server is
started from the installed binaries (Debian's ``postgresql`` package, which ``.ci/run``
installs) in a temporary folder, bound to 127.0.0.1, and stopped at the end. Each test gets a
fresh database. Where neither works the PostgreSQL variants are skipped, saying why.
"""

from __future__ import annotations

import glob
import io
import os
import shutil
import socket
import subprocess
import tempfile
import uuid
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from storage.repository import Store


def png_bytes(seed: int, size: tuple[int, int] = (40, 32)) -> bytes:
    a = (np.random.default_rng(seed).random((size[1], size[0], 3)) * 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, "PNG")
    return buf.getvalue()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pg_bin() -> str | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if found:
        return str(Path(found[-1]).parent)
    initdb = shutil.which("initdb")
    return str(Path(initdb).parent) if initdb else None


@pytest.fixture(scope="session")
def pg_admin_url():
    """An admin URL of a running PostgreSQL server, or a skip with the reason."""
    env = os.environ.get("VITATOUCH_TEST_PG_URL")
    if env:
        yield env
        return
    bindir = _pg_bin()
    if bindir is None:
        pytest.skip(
            "PostgreSQL is not installed (apt-get install postgresql); "
            "PostgreSQL variants of the storage tests skipped"
        )
    tmp = tempfile.mkdtemp(prefix="vt-pg-")
    data = os.path.join(tmp, "data")
    run_as: list[str] = []
    if os.geteuid() == 0:  # initdb refuses to run as root
        if shutil.which("runuser") is None:
            pytest.skip("running as root without runuser: cannot start PostgreSQL")
        run_as = ["runuser", "-u", "postgres", "--"]
        shutil.chown(tmp, "postgres")
    port = _free_port()
    try:
        subprocess.run(
            [*run_as, f"{bindir}/initdb", "-D", data, "-A", "trust", "-U", "postgres", "--no-sync"],
            check=True,
            capture_output=True,
            timeout=120,
        )
        subprocess.run(
            [
                *run_as,
                f"{bindir}/pg_ctl",
                "-D",
                data,
                "-w",
                "-t",
                "60",
                "-l",
                os.path.join(tmp, "log"),
                "-o",
                f"-c listen_addresses=127.0.0.1 -p {port} -k {tmp} -c fsync=off",
                "start",
            ],
            check=True,
            capture_output=True,
            timeout=120,
        )
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired, KeyError, PermissionError) as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        pytest.skip(f"could not start a PostgreSQL server: {exc}")
    try:
        yield f"postgresql+psycopg://postgres@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run(
            [*run_as, f"{bindir}/pg_ctl", "-D", data, "-m", "fast", "stop"], capture_output=True, timeout=60
        )
        shutil.rmtree(tmp, ignore_errors=True)


@contextmanager
def fresh_pg_database(admin_url: str, prefix: str = "vt"):
    """A new, empty database on the server (its URL), dropped on exit."""
    from sqlalchemy import create_engine, text

    name = f"{prefix}_{uuid.uuid4().hex[:12]}"
    admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield admin_url.rsplit("/", 1)[0] + f"/{name}"
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture
def pg_url(pg_admin_url):
    """A fresh, empty database on the PostgreSQL server; dropped afterwards."""
    with fresh_pg_database(pg_admin_url) as url:
        yield url


@pytest.fixture(params=["sqlite", "postgresql"])
def store(request, tmp_path):
    """A Store on each backend (the blob store is always a local folder)."""
    url = request.getfixturevalue("pg_url") if request.param == "postgresql" else None
    st = Store(tmp_path / "data", url)
    try:
        yield st
    finally:
        st.close()


@pytest.fixture
def sqlite_store(tmp_path):
    st = Store(tmp_path / "data")
    try:
        yield st
    finally:
        st.close()
