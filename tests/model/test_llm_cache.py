"""The SmolLM2 GGUF is converted once into a user-level cache, never per run."""

import pytest

from vitatouch.errors import VitaTouchError
from vitatouch.llm import cache_dir, smollm2_cache_name, smollm2_folder, smollm2_gguf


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


def test_the_converted_folder_is_named_by_its_source_and_converter(monkeypatch, tmp_path):
    """Another GGUF (another wheel's weights) or another transformers gets a folder of its own;
    the source is hashed once and remembered by its size and time."""
    import json
    import os

    import transformers

    monkeypatch.setenv("VITATOUCH_CACHE", str(tmp_path / "cache"))
    a, b = tmp_path / "a.gguf", tmp_path / "b.gguf"
    a.write_bytes(b"weights a")
    b.write_bytes(b"weights b")
    name_a, name_b = smollm2_cache_name(a), smollm2_cache_name(b)
    assert name_a != name_b and name_a.endswith(f"-transformers{transformers.__version__}")
    known = json.loads((tmp_path / "cache" / "sources.json").read_text())
    assert set(known) == {str(a), str(b)}
    # remembered: a stale record for the same size and time is trusted, not hashed again
    known[str(a)]["sha256"] = "f" * 64
    (tmp_path / "cache" / "sources.json").write_text(json.dumps(known))
    assert smollm2_cache_name(a).startswith("smollm2-135m-instruct-ffffffffffff-")
    # the file changed (its time moved): hashed again
    a.write_bytes(b"weights A")
    os.utime(a, ns=(1, 2))
    assert smollm2_cache_name(a) not in (name_a, smollm2_cache_name(b))
    monkeypatch.setattr(transformers, "__version__", "0.0.0")
    assert smollm2_cache_name(b).endswith("-transformers0.0.0")
