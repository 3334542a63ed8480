"""The app tests' station: the test checkpoint, an auth file with an operator and an engineer,
no background workers."""

from __future__ import annotations

import pytest

from app.services import Station
from tests.app.helpers import write_users


@pytest.fixture
def auth_file(tmp_path):
    return write_users(tmp_path / "users.json")


@pytest.fixture
def station(tmp_path, test_checkpoint, auth_file):
    s = Station(tmp_path / "data", checkpoint=test_checkpoint, auth_file=auth_file, spawn_workers=False)
    yield s
    s.close()
