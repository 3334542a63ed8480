"""The SmolLM2 GGUF is converted once into a user-level cache, never per run."""

import pytest

from vitatouch.errors import VitaTouchError
from vitatouch.llm import cache_dir, smollm2_folder, smollm2_gguf


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("VITATOUCH_CACHE", str(tmp_path / "c"))
    assert cache_dir() == tmp_path / "c"
    monkeypatch.delenv("VITATOUCH_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "vitatouch"


@pytest.mark.slow
def test_tokenizer_is_converted_once(monkeypatch, tmp_path):
    monkeypatch.setenv("VITATOUCH_CACHE", str(tmp_path))
    assert smollm2_gguf().is_file()
    folder = smollm2_folder(tokenizer_only=True)
    stamp = (folder / "tokenizer.json").stat().st_mtime_ns
    assert not (folder / "model.safetensors").exists()  # only what was asked for
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".convert-")]  # no leftovers
    assert smollm2_folder(tokenizer_only=True) == folder
    assert (folder / "tokenizer.json").stat().st_mtime_ns == stamp


def test_an_unwritable_cache_is_one_clear_error(monkeypatch, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("VITATOUCH_CACHE", str(blocker / "sub"))
    with pytest.raises(VitaTouchError, match="VITATOUCH_CACHE"):
        smollm2_folder(tokenizer_only=True)
