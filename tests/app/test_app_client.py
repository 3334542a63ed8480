"""The launched app through gradio_client, as a robot cell calls it; logins on every route."""

from __future__ import annotations

import urllib.error
import urllib.request

import pytest

from app.security import HOLD
from app.services import Station
from app.ui import launch
from tests.app.helpers import free_port, write_users
from tests.app.helpers import png as _png
from tests.realdata import TAXIM


@pytest.fixture(scope="module")
def app_url(tmp_path_factory, test_checkpoint):
    tmp = tmp_path_factory.mktemp("app")
    users = write_users(tmp / "users.json")
    station = Station(tmp / "data", checkpoint=test_checkpoint, auth_file=users, spawn_workers=False)
    port = free_port()
    demo = launch(station, host="127.0.0.1", port=port, block=False)
    del demo
    yield f"http://127.0.0.1:{port}/", station, tmp
    import gradio as gr

    gr.close_all()
    station.close()


@pytest.mark.slow
def test_robot_endpoint_inspects_a_pair_and_returns_a_json_verdict(app_url):
    from gradio_client import Client, handle_file

    url, station, tmp = app_url
    client = Client(url, auth=("ana", "op-pass"), verbose=False)
    out = client.predict(
        handle_file(_png(tmp / "r.png", 1)), handle_file(_png(tmp / "t.png", 2)), "P-1", api_name="/inspect"
    )
    assert out["sample_id"] >= 1 and out["answers"]["hardness"]["label"] in ("Hard", "Soft")
    assert "sort" in out and station.store.get_sample(out["sample_id"]).operator == "ana"
    assert station.store.get_sample(out["sample_id"]).background_sha is None
    # A robot cell sends its sensor's background too: stored with the sample, read with the touch.
    with_bg = client.predict(
        handle_file(_png(tmp / "r.png", 1)),
        handle_file(_png(tmp / "t.png", 2)),
        "P-1",
        handle_file(_png(tmp / "b.png", 3)),
        api_name="/inspect",
    )
    assert station.store.get_sample(with_bg["sample_id"]).background_sha is not None
    # A real GelSight frame, unlike anything the model learnt: every answer and the verdict say
    # so, and the part is held.
    real = client.predict(
        handle_file(_png(tmp / "r.png", 1)),
        handle_file(str(TAXIM / "press_10.png")),
        "P-2",
        api_name="/inspect",
    )
    assert real["answers"]["hardness"]["familiar"] is False and real["familiar"] is False
    assert real["sort"] == HOLD and real["familiarity"]["images"]["tactile"]["score"] > 1
    # (This station has no defect adapter, which the verdict names first; with one, the
    # unfamiliar pair is the reason: tests/app/test_honest_station.py.)
    assert real["why"].startswith("no defect adapter")
    # Then any question about that sample, as `vitatouch ask` answers it.
    ans = client.predict(out["sample_id"], "Is the surface smooth, textured or rough?", api_name="/ask")
    assert ans["task"] == "roughness" and ans["label"] in ("Smooth", "Textured", "Rough")
    assert ans["familiar"] in (True, False) and "familiarity" in ans
    assert station.store.get_turn(ans["turn"]).question.startswith("Is the surface")
    assert "error" in client.predict(10**6, "hard?", api_name="/ask")  # no such sample: one line
    bad = tmp / "bad.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    err = client.predict(handle_file(str(bad)), None, "", api_name="/inspect")
    assert "error" in err and "\n" not in err["error"]


@pytest.mark.slow
def test_a_robot_retry_under_the_same_client_key_gets_the_first_reply(app_url):
    """Issue 27: the same pair sent twice to /inspect gave sample 310, then 311."""
    from gradio_client import Client, handle_file

    url, station, tmp = app_url
    client = Client(url, auth=("ana", "op-pass"), verbose=False)
    pair = (handle_file(_png(tmp / "kr.png", 11)), handle_file(_png(tmp / "kt.png", 12)))
    first = client.predict(*pair, "P-31", None, "P-31/attempt-1", api_name="/inspect")
    total = station.store.page_samples().total
    again = client.predict(*pair, "P-31", None, "P-31/attempt-1", api_name="/inspect")
    assert {k: v for k, v in again.items() if k != "repeat"} == first and "not stored again" in again[
        "repeat"
    ]
    assert station.store.page_samples().total == total


@pytest.mark.slow
def test_every_route_needs_a_login(app_url):
    """Without a login only the login page's shell is served: no config, no API, no files."""
    url, _, _ = app_url
    for path in (
        "config",
        "gradio_api/info",
        "gradio_api/queue/status",
        "gradio_api/file=/etc/passwd",
        "gradio_api/call/inspect",
    ):
        with pytest.raises(urllib.error.HTTPError) as info:
            urllib.request.urlopen(url + path, timeout=10)
        assert info.value.code in (401, 403, 404, 405), (path, info.value.code)
    with urllib.request.urlopen(url, timeout=10) as r:  # the shell, whose config says: log in
        assert r.status == 200


@pytest.mark.slow
def test_3d_views_are_served_behind_the_login_and_nothing_else_of_the_data_dir(app_url):
    import httpx

    from app.ui import _save_view, _views_dir

    url, station, _ = app_url
    view = _save_view(_views_dir(station), "<!doctype html><html><body>view</body></html>")
    route = f"{url}gradio_api/file={view}"
    assert httpx.get(route, timeout=10).status_code in (401, 403)  # no login, no view
    with httpx.Client(base_url=url, timeout=10) as c:
        assert c.post("login", data={"username": "ana", "password": "op-pass"}).status_code == 200
        r = c.get(route)
        assert r.status_code == 200 and r.text.endswith("view</body></html>")
        assert r.headers["content-type"].startswith("text/html")
        # The store itself, and a file outside the data dir, are refused even when logged in.
        for other in (station.data_dir.resolve() / "vitatouch.db", "/etc/passwd"):
            assert c.get(f"gradio_api/file={other}").status_code == 403, other
