"""Handlers of the Review tab and the audit history, called as the page calls them."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from app.services import Station
from app.ui import build
from tests.app.helpers import handler, png, write_users


@pytest.fixture
def demo_station(tmp_path, test_checkpoint):
    station = Station(
        tmp_path / "data",
        checkpoint=test_checkpoint,
        auth_file=write_users(tmp_path / "users.json"),
        spawn_workers=False,
    )
    yield build(station), station
    station.close()


def test_review_queue_steps_likes_and_dislikes(demo_station, tmp_path):
    demo, station = demo_station
    ins = station.start("ana", png(tmp_path / "r.png", 1), png(tmp_path / "t.png", 2))
    turns = [station.ask("ana", ins, q)[1] for q in ("Is it hard or soft?", "Is it smooth or rough?")]
    req = SimpleNamespace(username="ana", session_hash="s")
    pos, _, table = handler(demo, "on_next")(-1, req)
    assert pos == 0 and len(table) == 2
    first = int(table.iloc[0]["turn"])
    pos, _, table = handler(demo, "on_like_item")(pos, req)
    assert first not in set(table["turn"])  # a liked answer leaves the queue
    pos, _, table = handler(demo, "on_dislike_item")(pos, req)
    other = next(t for t in turns if t != first)
    assert station.store.get_turn(other).feedback == -1
    with pytest.raises(Exception, match="please log in"):
        handler(demo, "on_like_item")(0, SimpleNamespace(username=None, session_hash="s"))


def test_audit_table_shows_changes_and_filters(demo_station, tmp_path):
    demo, station = demo_station
    station.add_class("eve", "defect", "Burr", "raised metal at an edge")
    ins = station.start("ana", png(tmp_path / "r.png", 3), None)
    station.set_label("ana", ins.sample_id, "defect", "Burr")
    req = SimpleNamespace(username="ana", session_hash="s")
    table = handler(demo, "on_audit")("", "", req)
    assert list(table.columns) == ["when", "who", "action", "what", "change", "reason"]
    assert {"new class", "label"} <= set(table["action"])
    assert set(handler(demo, "on_audit")("eve", "", req)["who"]) == {"eve"}
    assert handler(demo, "on_audit")("", "2999-01-01", req).empty
    with pytest.raises(Exception, match="is not a date"):
        handler(demo, "on_audit")("", "yesterday", req)


def test_a_recording_on_the_stations_disk_is_an_engineers_to_play(demo_station):
    from pathlib import Path

    demo, _ = demo_station
    real = Path(__file__).resolve().parents[3] / "shared" / "data" / "real" / "taxim_ball_presses"
    if not real.is_dir():
        pytest.skip(f"{real} is missing")
    connect = handler(demo, "on_connect")
    with pytest.raises(Exception, match="may not import"):
        connect(str(real), "gelsight_mini", SimpleNamespace(username="ana", session_hash="a"))
    eve = SimpleNamespace(username="eve", session_hash="e")
    assert "Connected" in connect(str(real), "gelsight_mini", eve)
