"""Access and trust, over the network as a stranger or an operator would try it.

Every route of the launched app (Gradio's own included) is called without a login; each must
refuse. Logged in, uploads are size-limited, only 3D view pages are served from the data dir,
and an operator's crafted call to an engineer's handler is refused by the server.
"""

from __future__ import annotations

import json
import re
from contextlib import contextmanager

import httpx
import pytest

from app.security import LOOPBACK_PATHS, is_public
from app.services import Station
from app.ui import launch
from tests.app.helpers import free_port, png, write_users

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def served(tmp_path_factory, test_checkpoint):
    tmp = tmp_path_factory.mktemp("served")
    station = Station(
        tmp / "data",
        checkpoint=test_checkpoint,
        auth_file=write_users(tmp / "users.json"),
        spawn_workers=False,
    )
    port = free_port()
    demo = launch(station, host="127.0.0.1", port=port, block=False)
    yield f"http://127.0.0.1:{port}/", demo, station, tmp
    import gradio as gr

    gr.close_all()
    station.close()


@contextmanager
def _login(url: str, user: str, password: str):
    with httpx.Client(base_url=url, timeout=30) as c:
        r = c.post("login", data={"username": user, "password": password})
        assert r.status_code == 200, r.text
        yield c


def _concrete(path: str) -> str:
    """A route pattern with its parameters filled in ("/file={path:path}" -> "/file=probe")."""
    return re.sub(r"\{[^}]+\}", "probe", path)


def _routes(routes, prefix: str = ""):
    """(path, methods) of every route, through FastAPI's included routers."""
    for r in routes:
        if hasattr(r, "original_router"):
            yield from _routes(r.original_router.routes, prefix + r.include_context.prefix)
        elif hasattr(r, "path"):
            yield prefix + r.path, sorted(getattr(r, "methods", None) or {"GET"})


def test_every_route_refuses_a_stranger(served):
    url, demo, _, _ = served
    routes = list(_routes(demo.app.routes))
    assert len(routes) > 40  # Gradio's whole API, not a hand-picked few
    checked = 0
    with httpx.Client(base_url=url, timeout=30) as c:
        for path, methods in routes:
            if is_public(path) or path in LOOPBACK_PATHS:
                continue
            for method in methods:
                if method in ("HEAD", "OPTIONS"):
                    continue
                r = c.request(method, _concrete(path).lstrip("/"), json={})
                assert r.status_code == 401, (method, path, r.status_code, r.text[:200])
                checked += 1
    # The routes Gradio itself leaves open are among them (heartbeat, cancel, upload progress).
    assert checked > 40
    # Gradio's call to itself at start-up is let through from the station only.
    assert is_public("/gradio_api/startup-events", "127.0.0.1")
    assert not is_public("/gradio_api/startup-events", "10.0.0.5")


def test_public_paths_give_away_nothing_of_the_station(served):
    url, _, station, tmp = served
    png(tmp / "r.png", 1)
    with httpx.Client(base_url=url, timeout=30) as c:
        shell = c.get("")
        assert shell.status_code == 200
        assert "ana" not in shell.text and str(station.data_dir) not in shell.text
        config = c.get("config")
        assert config.status_code == 401 and "log in" in config.text


def test_the_wall_refuses_a_websocket_without_a_login():
    import asyncio

    from app.security import LoginWall

    sent = []

    async def app(scope, receive, send):  # pragma: no cover - must not be reached
        raise AssertionError("the wall let a stranger through")

    class Guarded:
        auth, auth_dependency, tokens, cookie_id = object(), None, {"good": "ana"}, "x"

    async def send(msg):
        sent.append(msg)

    scope = {"type": "websocket", "path": "/gradio_api/queue/data", "headers": [], "app": Guarded()}
    asyncio.run(LoginWall(app)(scope, None, send))
    assert sent == [{"type": "websocket.close", "code": 1008}]
    passed = []

    async def inner(scope, receive, send):
        passed.append(scope["path"])

    cookie = [(b"cookie", b"access-token-x=good")]
    asyncio.run(LoginWall(inner)({**scope, "headers": cookie}, None, send))
    assert passed == ["/gradio_api/queue/data"]


def test_uploads_over_the_limit_are_refused(served):
    url, _, _, tmp = served
    big = tmp / "big.png"
    big.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * (26 * 1024 * 1024))
    with _login(url, "ana", "op-pass") as c:
        with open(big, "rb") as f:
            r = c.post("gradio_api/upload", files={"files": ("big.png", f, "image/png")})
        assert r.status_code == 413, (r.status_code, r.text[:200])
        ok = c.post("gradio_api/upload", files={"files": ("r.png", open(png(tmp / "s.png", 2), "rb"))})
        assert ok.status_code == 200


def test_only_3d_views_are_served_from_the_data_dir(served):
    from app.ui import _save_view, _views_dir

    url, _, station, _ = served
    view = _save_view(_views_dir(station), "<!doctype html><html>view</html>")
    (station.data_dir / "secret.txt").write_text("the store's own files stay private")
    with _login(url, "ana", "op-pass") as c:
        assert c.get(f"gradio_api/file={view}").status_code == 200
        for other in (station.data_dir.resolve() / "vitatouch.db", station.data_dir.resolve() / "secret.txt"):
            assert c.get(f"gradio_api/file={other}").status_code == 403, other
        assert c.get(f"gradio_api/file={view.parent}/../secret.txt").status_code == 403


def _fn_index(demo, name: str) -> int:
    return next(i for i, f in demo.fns.items() if getattr(f.fn, "__name__", "") == name)


def _call(c: httpx.Client, fn_index: int, data: list, session: str) -> dict:
    """Call a handler by index through the queue, as a crafted client could (handlers without
    an API name are hidden, not unreachable)."""
    r = c.post(
        "gradio_api/queue/join",
        json={
            "data": data,
            "fn_index": fn_index,
            "session_hash": session,
            "event_data": None,
            "trigger_id": None,
        },
    )
    if r.status_code != 200:
        return {"refused": r.status_code, "text": r.text}
    with c.stream("GET", f"gradio_api/queue/data?session_hash={session}") as stream:
        for line in stream.iter_lines():
            if line.startswith("data:"):
                msg = json.loads(line[5:])
                if msg.get("msg") == "process_completed":
                    return msg
    return {}


@pytest.mark.parametrize(
    ("handler", "data", "refusal"),
    [
        ("on_adapt", ["defect", ["Normal", "Scratch"], 5], "may not adapt"),
        ("on_activate", [1], "may not activate"),
        ("on_import", ["folder", "/etc", False], "may not import"),
        ("on_export", ["jsonl"], "may not export"),
    ],
)
def test_an_operator_cannot_do_an_engineers_work_even_by_a_crafted_call(served, handler, data, refusal):
    url, demo, station, _ = served
    runs_before = len(station.store.runs())
    with _login(url, "ana", "op-pass") as c:
        out = _call(c, _fn_index(demo, handler), data, f"crafted-{handler}")
    text = json.dumps(out)
    assert out.get("success") is False and refusal in text, text[:300]
    assert len(station.store.runs()) == runs_before


def test_the_same_crafted_call_works_for_an_engineer(served):
    """The control for the test above: the call reaches the handler, and the role decides."""
    url, demo, _, _ = served
    with _login(url, "eve", "eng-pass") as c:
        out = _call(c, _fn_index(demo, "on_export"), ["jsonl"], "crafted-eve")
    assert out.get("success") is True, json.dumps(out)[:300]
