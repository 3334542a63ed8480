"""What the station agrees to load: adapters only from its own adapters folder, only as
safetensors, only when their files still match the hash the store recorded; checkpoints only
as safetensors. A refused adapter at start leaves the station serving without it."""

from __future__ import annotations

import shutil

import pytest

from app.services import Station
from tests.app.helpers import tiny_adapter
from vitatouch.errors import VitaTouchError

pytestmark = pytest.mark.slow


@pytest.fixture
def station(tmp_path, test_checkpoint):
    s = Station(tmp_path / "data", checkpoint=test_checkpoint, spawn_workers=False)
    yield s
    s.close()


def test_a_tampered_adapter_is_refused_and_the_active_one_stays(station):
    good = tiny_adapter(station, "good")
    station.activate("eve", good)
    bad = tiny_adapter(station, "tampered")
    weights = station.data_dir / "adapters" / "tampered" / "adapter_model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF  # one bit of one weight
    weights.write_bytes(bytes(data))
    with pytest.raises(VitaTouchError, match="does not match its recorded hash"):
        station.activate("eve", bad)
    assert station.engine.adapter_id == "good" and station.store.active_adapter(station.base_model).id == good


def test_a_tampered_active_adapter_at_start_is_refused_and_the_app_serves_without_it(
    station, test_checkpoint, tmp_path
):
    good = tiny_adapter(station, "good")
    station.activate("eve", good)
    station.close()
    cfg = station.data_dir / "adapters" / "good" / "adapter_config.json"
    cfg.write_text(cfg.read_text().replace('"r": 2', '"r": 3'))
    again = Station(station.data_dir, checkpoint=test_checkpoint, spawn_workers=False)
    try:
        assert "does not match its recorded hash" in again.adapter_problem
        assert again.engine.adapter_id is None  # serving, without the adapter
    finally:
        again.close()


def test_adapters_load_only_from_the_stations_adapters_folder(station, tmp_path):
    outside = tmp_path / "elsewhere"
    aid = tiny_adapter(station, "legit")
    shutil.copytree(station.data_dir / "adapters" / "legit", outside)
    from vitatouch.checkpoint import folder_sha256

    rogue = station.store.register_adapter(
        name="rogue", base_model=station.base_model, path="../elsewhere", sha256=folder_sha256(outside)
    )
    with pytest.raises(VitaTouchError, match="not in this station's adapters folder"):
        station.activate("eve", rogue)
    station.activate("eve", aid)  # the same files inside the folder are fine
    assert station.engine.adapter_id == "legit"


def test_adapters_load_only_as_safetensors(station):
    tiny_adapter(station, "pickled")
    folder = station.data_dir / "adapters" / "pickled"
    (folder / "adapter_model.safetensors").rename(folder / "adapter_model.bin")  # a pickle's name
    from vitatouch.checkpoint import folder_sha256

    a = station.store.register_adapter(
        name="pickled-2", base_model=station.base_model, path="adapters/pickled", sha256=folder_sha256(folder)
    )
    with pytest.raises(VitaTouchError, match=r"only from adapter_model\.safetensors"):
        station.activate("eve", a)


def test_checkpoints_load_only_from_safetensors(test_checkpoint, tmp_path):
    from vitatouch.inference import Engine

    ckpt = tmp_path / "ckpt"
    shutil.copytree(test_checkpoint, ckpt)
    for f in ckpt.glob("*.safetensors"):
        f.rename(f.with_suffix(".pt"))
    with pytest.raises(VitaTouchError):
        Engine.load(ckpt)
