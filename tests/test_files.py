"""A file written whole or not at all (:mod:`vitatouch.files`)."""

from __future__ import annotations

import os

import pytest

from vitatouch.files import atomic_path, atomic_write


def test_a_write_replaces_the_file_whole_and_leaves_nothing_beside_it(tmp_path):
    path = tmp_path / "meta.json"
    path.write_text("old")
    assert atomic_write(path, "new ✓", durable=True) == path
    assert path.read_text(encoding="utf-8") == "new ✓"
    assert os.stat(path).st_mode & 0o777 == 0o644  # shared, not mkstemp's private 0600
    assert [p.name for p in tmp_path.iterdir()] == ["meta.json"]


def test_a_write_that_fails_midway_keeps_the_old_file_and_removes_its_part(tmp_path):
    path = tmp_path / "weights.safetensors"
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="disk full"), atomic_path(path) as tmp:
        tmp.write_bytes(b"half of it")
        raise RuntimeError("disk full")
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["weights.safetensors"]


def test_a_write_into_a_missing_folder_is_an_os_error_and_leaves_nothing(tmp_path):
    with pytest.raises(FileNotFoundError):
        atomic_write(tmp_path / "gone" / "x.json", b"{}")
    assert not any(tmp_path.iterdir())
