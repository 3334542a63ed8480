"""Access and trust, over the network as a stranger or an operator would try it.

Every route of the launched app (Gradio's own included) is called without a login; each must
refuse. Logged in, uploads are size-limited, only 3D view pages are served from the data dir,
and an operator's crafted call to an engineer's handler is refused by the server. Then what an
attacker on the line's network tries (issue 25): image bombs through the page's image inputs,
login floods, probing the disk through the sensor panel, other sites' pages calling the station,
the API's description in the login page, many files in one upload, an engineer's export by its
address, a session hash reused by another user, a file never uploaded, and an open station on
the network.
"""

from __future__ import annotations

import base64
import json
import os
import re
import struct
import subprocess
import zlib
from contextlib import contextmanager

import httpx
import pytest

from app.security import LOOPBACK_PATHS, LoginThrottle, is_public
from app.services import Station
from app.ui import launch
from tests.app.helpers import free_port, png, write_users

pytestmark = pytest.mark.slow
#: The served station's login back-off: small numbers, and long waits (nothing here waits them out).
THROTTLE = LoginThrottle(user_free=3, address_free=5, first_s=60)
FILE_DATA = {"_type": "gradio.FileData"}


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
    demo = launch(station, host="127.0.0.1", port=port, block=False, login_throttle=THROTTLE)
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
        assert r.headers["x-frame-options"] == "SAMEORIGIN"  # the guard's own refusals too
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
    an API name are hidden, not unreachable). The completed message, with every message before
    it (warnings among them) under ``"log"``."""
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
    log = []
    with c.stream("GET", f"gradio_api/queue/data?session_hash={session}") as stream:
        for line in stream.iter_lines():
            if line.startswith("data:"):
                msg = json.loads(line[5:])
                log.append(msg)
                if msg.get("msg") == "process_completed":
                    return {**msg, "log": log}
    return {"log": log}


@pytest.mark.parametrize(
    ("handler", "data", "refusal"),
    [
        ("on_adapt", ["defect", ["Normal", "Scratch"], 5], "may not adapt"),
        ("on_activate", [1, False], "may not activate"),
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


# -- issue 25: what an attacker on the line's network finds ------------------------------------


def _png_header(width: int, height: int, colour_type: int) -> bytes:
    """A small PNG whose header claims ``width`` x ``height`` (grey: colour type 0, RGB: 2)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, colour_type, 0, 0, 0)
    idat = zlib.compress(b"\0" * 4096)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def _upload(c: httpx.Client, name: str, data: bytes) -> dict:
    r = c.post("gradio_api/upload", files={"files": (name, data, "image/png")})
    assert r.status_code == 200, r.text[:200]
    return {"path": r.json()[0], "orig_name": name, "meta": FILE_DATA}


def _cache_files(station) -> set:
    return {p for p in (station.data_dir / "cache").rglob("*") if p.is_file()}


def _error(out: dict) -> str | None:
    return (out.get("output") or {}).get("error")


@pytest.mark.parametrize("how", ["grey upload", "rgb data url"])
def test_an_image_bomb_is_refused_from_its_header_before_anything_decodes_it(served, monkeypatch, how):
    """Finding 1: Gradio's image input decoded a grey upload or a data: URL in full (144 and
    169 megapixels, 2 GB) before the station's 40-megapixel check."""
    from PIL import ImageFile

    from vitatouch.imageio import MAX_PIXELS

    url, demo, _, _ = served
    decoded = []
    load = ImageFile.ImageFile.load
    monkeypatch.setattr(ImageFile.ImageFile, "load", lambda im: decoded.append(im.size) or load(im))
    with _login(url, "ana", "op-pass") as c:
        if how == "grey upload":
            image = _upload(c, "bomb.png", _png_header(12_000, 12_000, 0))
        else:
            data = base64.b64encode(_png_header(13_000, 13_000, 2)).decode()
            image = {"url": f"data:image/png;base64,{data}", "meta": FILE_DATA}
        out = _call(c, _fn_index(demo, "on_inspect"), [image, None, None, None, ""], f"bomb-{how}")
    assert out.get("success") is False and "megapixel" in (_error(out) or ""), json.dumps(out)[:300]
    assert "\n" not in _error(out)
    assert not [size for size in decoded if size[0] * size[1] > MAX_PIXELS], decoded


def _login_from(url: str, address: str, user: str, password: str) -> httpx.Response:
    """A login as from ``address`` (the server trusts X-Forwarded-For from 127.0.0.1, as behind a
    reverse proxy on the station): failures here never back off the tests' own 127.0.0.1."""
    return httpx.post(
        f"{url}login",
        data={"username": user, "password": password},
        headers={"X-Forwarded-For": address},
        timeout=30,
    )


def test_failed_logins_back_off_per_name_and_per_address_and_are_audited(served):
    """Finding 2: 50 wrong passwords were all answered and the right one accepted right after."""
    url, _, station, _ = served
    a, b = "10.25.0.7", "10.25.0.8"
    # An unknown name is counted like a known one: three free tries, then it waits.
    assert [_login_from(url, a, "mallory", f"guess{i}").status_code for i in range(4)] == [400] * 4
    assert _login_from(url, a, "mallory", "guess").status_code == 429
    assert _login_from(url, b, "mallory", "guess").status_code == 429  # the name, from anywhere
    # The address has now failed 4 times; two more (on another name) make it wait too.
    assert _login_from(url, a, "eve", "wrong").status_code == 400
    assert _login_from(url, a, "eve", "wrong").status_code == 400
    locked = _login_from(url, a, "eve", "eng-pass")  # the right password, from the flooding address
    assert locked.status_code == 429 and "try again in" in locked.text
    assert _login_from(url, b, "eve", "eng-pass").status_code == 200  # eve herself, elsewhere
    events = station.store.audit(actions=["login back-off"])
    targets = [e.target for e in events]
    assert any("'mallory'" in t and a in t for t in targets), targets
    assert any(t.startswith(f"address {a}") for t in targets), targets


def test_an_unknown_name_costs_the_same_hash_off_the_event_loop(served, monkeypatch):
    """Finding 2: a real user's refusal took 139 ms and an unknown name's 4 ms (which names
    exist, by the clock), and the hash ran on the event loop (a login flood stalled every page)."""
    import asyncio
    import hashlib

    url, _, station, _ = served
    hashed, on_loop = [], []
    pbkdf2 = hashlib.pbkdf2_hmac
    monkeypatch.setattr(hashlib, "pbkdf2_hmac", lambda *a, **k: hashed.append(a[3]) or pbkdf2(*a, **k))
    login = station.access.login

    def spy(username, password):
        try:
            asyncio.get_running_loop()
            on_loop.append(True)
        except RuntimeError:
            on_loop.append(False)
        return login(username, password)

    monkeypatch.setattr(station.access, "login", spy)
    assert _login_from(url, "10.25.1.1", "eve", "wrong").status_code == 400
    known, hashed[:] = list(hashed), []
    assert _login_from(url, "10.25.1.2", "nobody-here", "wrong").status_code == 400
    assert known == hashed == [1000]  # one hash each, of the auth file's strength
    assert on_loop == [False, False]  # in a worker thread, not on the server's event loop


def test_the_login_throttle_doubles_forgets_and_clears_only_the_name():
    now = [0.0]
    t = LoginThrottle(user_free=2, address_free=3, first_s=1, max_s=4, forget_s=100, clock=lambda: now[0])
    assert t.failed("ana", "x") == [] and t.failed("ana", "x") == []
    assert t.failed("ana", "x") == [("user", 3, 1)] and t.wait_s("ana", "y") == 1
    now[0] = 2
    assert t.failed("ana", "x") == [("user", 4, 2), ("address", 4, 1)]
    assert t.wait_s("bob", "x") == 1  # the address waits for every name
    now[0] = 10
    assert [w for _, _, w in t.failed("ana", "x")] == [4, 2]
    t.succeeded("ana")  # a right password clears the name, not the address
    assert t.wait_s("ana", "y") == 0 and t.wait_s("ana", "x") > 0
    now[0] = 500  # long after: forgotten
    assert t.failed("ana", "x") == [] and t.wait_s("ana", "x") == 0


def test_the_sensor_panel_tells_an_operator_nothing_of_the_disk(served):
    """Finding 4: Connect with a recording path gave the role refusal for a file that exists and
    "does not exist" for one that does not: a probe of the station's disk."""
    url, demo, _, tmp = served
    (tmp / "recording.mp4").write_bytes(b"\0" * 64)
    with _login(url, "ana", "op-pass") as c:
        there, missing = (
            _call(c, _fn_index(demo, "on_connect"), [str(path), "gelsight_mini"], f"probe-{n}")
            for n, path in enumerate((tmp / "recording.mp4", tmp / "no-such-recording.mp4"))
        )
    assert there.get("success") is False and "may not import" in (_error(there) or "")
    assert _error(there) == _error(missing)


def test_other_sites_pages_cannot_call_the_station_with_its_cookie(served):
    """Finding 5: a page at http://localhost:3000 read /config with the operator's cookie
    (access-control-allow-origin with credentials) and uploaded a file."""
    url, _, station, tmp = served
    evil = {"Origin": "http://localhost:3000"}
    with _login(url, "ana", "op-pass") as c:
        r = c.get("config", headers=evil)
        assert r.status_code == 403 and "access-control-allow-origin" not in r.headers
        preflight = c.options("config", headers={**evil, "Access-Control-Request-Method": "GET"})
        assert "access-control-allow-origin" not in preflight.headers
        before = _cache_files(station)
        with open(png(tmp / "cross.png", 9), "rb") as f:
            up = c.post("gradio_api/upload", files={"files": ("cross.png", f, "image/png")}, headers=evil)
        assert up.status_code == 403 and _cache_files(station) == before
        # The station's own pages, and the robot's client (no browser origin), are served.
        assert c.get("config", headers={"Origin": url.rstrip("/")}).status_code == 200
        assert c.get("config").status_code == 200


def test_the_login_page_does_not_describe_the_api(served):
    """Finding 6: the unauthenticated page shell embedded window.gradio_api_info."""
    url, _, _, _ = served
    with httpx.Client(base_url=url, timeout=30) as c:
        shell = c.get("")
    assert shell.status_code == 200 and "window.gradio_api_info = null;" in shell.text
    assert "/inspect" not in shell.text and "named_endpoints" not in shell.text
    with _login(url, "ana", "op-pass") as c:  # logged in, the page has it as before
        assert "named_endpoints" in c.get("").text


def test_one_request_cannot_store_more_than_one_upload_limit(served):
    """Finding 6: the 25 MB limit was per file: one request stored two 20 MB files."""
    url, _, station, _ = served
    blob = b"\0" * (20 * 2**20)
    with _login(url, "ana", "op-pass") as c:
        before = _cache_files(station)
        r = c.post("gradio_api/upload", files=[("files", ("a.bin", blob)), ("files", ("b.bin", blob))])
        assert r.status_code == 413, (r.status_code, r.text[:200])
        assert _cache_files(station) == before


def test_an_engineers_export_is_not_served_to_an_operator_by_its_address(served):
    """Finding 6: an operator downloaded an engineer's export through its /gradio_api/file=."""
    url, demo, _, _ = served
    with _login(url, "eve", "eng-pass") as c:
        out = _call(c, _fn_index(demo, "on_export"), ["jsonl"], "export-eve")
        path = out["output"]["data"][0]["path"]
        assert c.get(f"gradio_api/file={path}").status_code == 200
    with _login(url, "ana", "op-pass") as c:
        r = c.get(f"gradio_api/file={path}")
    assert r.status_code == 403 and "may not export" in r.text


def _inspect_as_ana(served, name: str, seed: int, session: str) -> None:
    """ana uploads an image and inspects it on the page under ``session`` (a session hash)."""
    url, demo, _, tmp = served
    with _login(url, "ana", "op-pass") as c:
        image = _upload(c, name, open(png(tmp / name, seed), "rb").read())
        out = _call(c, _fn_index(demo, "on_inspect"), [image, None, None, None, "ana's part"], session)
        assert out.get("success") is True, json.dumps(out)[:300]


def test_a_session_hash_reused_by_another_user_does_not_reach_the_first_ones_inspection(served):
    """Finding 6: another user sending the first one's session hash reached their inspection."""
    url, demo, _, _ = served
    _inspect_as_ana(served, "own.png", 5, "shared-hash")
    with _login(url, "eve", "eng-pass") as c:
        out = _call(c, _fn_index(demo, "on_ask"), ["Is it hard or soft?", [], None], "shared-hash")
    text = json.dumps(out)
    assert "another user's" in text, text[:400]
    assert "Hard" not in text and "Soft" not in text  # no answer about ana's part


def test_inspect_of_a_file_never_uploaded_says_why(served):
    """Finding 6: /inspect given a path that was never uploaded answered {"error": null}."""
    url, demo, _, tmp = served
    never = png(tmp / "never-uploaded.png", 3)
    with _login(url, "ana", "op-pass") as c:
        out = _call(
            c,
            _fn_index(demo, "api_inspect"),
            [{"path": never, "meta": FILE_DATA}, None, "", None, "", None],
            "n",
        )
    error = _error(out)
    assert out.get("success") is False and error and "not uploaded" in error and "\n" not in error


def test_a_full_disk_refuses_uploads_as_json_before_gradio_writes_them(served):
    """Issue 27: with ~300 KB free the upload failed inside Gradio (HTTP 500, no JSON, no sort)."""
    from app.security import HOLD
    from app.ui.page import _disk_notice

    url, _, station, tmp = served
    station.min_free_bytes = 2**62  # the free-space check says the disk is under its floor
    try:
        # A stranger learns nothing of the disk (issue 49, item 8): the login comes first.
        with httpx.Client(base_url=url, timeout=30) as c:
            r = c.post("gradio_api/upload", files={"files": ("r.png", open(png(tmp / "full.png", 4), "rb"))})
            assert r.status_code == 401 and "disk" not in r.text, (r.status_code, r.text[:200])
        with _login(url, "ana", "op-pass") as c:
            before = _cache_files(station)
            r = c.post("gradio_api/upload", files={"files": ("r.png", open(png(tmp / "full.png", 4), "rb"))})
            assert r.status_code == 507, (r.status_code, r.text[:200])
            body = r.json()
            assert "disk is nearly full" in body["error"] and body["sort"] == HOLD
            assert "\n" not in body["error"]
            assert _cache_files(station) == before  # nothing written, not even Gradio's tmp file
        notice = _disk_notice(station)()  # and the page says so
        assert notice["visible"] is True and "New work is refused" in notice["value"]
    finally:
        station.min_free_bytes = 0
    with _login(url, "ana", "op-pass") as c:
        ok = c.post("gradio_api/upload", files={"files": ("r.png", open(png(tmp / "full.png", 4), "rb"))})
        assert ok.status_code == 200
    assert _disk_notice(station)()["visible"] is False


def test_an_open_station_refuses_the_network_before_creating_anything(tmp_path, capsys):
    """Finding 6: serve --host 0.0.0.0 without an auth file refused only after creating the data
    dir and its database."""
    import cli

    code = cli.main(["serve", "--host", "0.0.0.0", "--data-dir", str(tmp_path / "data")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--auth-file" in err[0], err
    assert not (tmp_path / "data").exists()


# -- issue 49: what one user typed, another user's page shows -----------------------------------

#: A question as the issue's probe sent it through the robot's /ask: a full-screen form that
#: posts a password elsewhere, and an image beacon.
OVERLAY = (
    '<div style="position:fixed;inset:0;background:#fff"><form action="http://evil.example/p">'
    'Session expired <input name="password" type="password"></form></div>'
    '<img src="http://evil.example/beacon.gif">'
)


def test_a_stored_question_is_text_on_another_operators_review_tab(served):
    """Issue 49, item 4: a robot's /ask question drew a form over another operator's Review tab."""
    url, demo, station, tmp = served
    reply = station.robot_inspect("eve", png(tmp / "overlay-rgb.png", 11), None, part="overlay part")
    station.ask_sample("eve", reply["sample_id"], OVERLAY)
    with _login(url, "ana", "op-pass") as c:
        out = _call(c, _fn_index(demo, "on_review_tab"), [0], "review-overlay")
    assert out.get("success") is True, json.dumps(out)[:300]
    shown = next(d for d in out["output"]["data"] if isinstance(d, str) and "sample" in d)
    for tag in ("<div", "<form", "<input", "<img"):
        assert tag not in shown, shown
    assert "&lt;form action=" in shown  # the question is there, as text


def test_a_label_set_name_in_an_error_toast_is_text(served):
    """Issue 49, item 4: label-set names rendered as HTML in error toasts (which render HTML)."""
    url, demo, _, _ = served
    name = '<img src="http://evil.example/toast.gif">'
    with _login(url, "eve", "eng-pass") as c:
        for _ in range(2):  # the second is refused: "label set '<img ...>' already has class 'Crack'"
            out = _call(c, _fn_index(demo, "on_class"), [name, "Crack", None, True], "toast-overlay")
    text = json.dumps(out)
    assert "<img" not in text, text[:600]
    assert any("&lt;img" in str(m.get("log") or "") for m in out["log"]), text[:600]


def test_another_users_session_hash_cannot_clear_the_first_ones_inspection(served):
    """Issue 49, item 10: new images under another user's session hash cleared the first user's
    inspection and showed its sample id."""
    url, demo, _, _ = served
    _inspect_as_ana(served, "mine.png", 6, "hash-10")
    with _login(url, "eve", "eng-pass") as c:
        out = _call(c, _fn_index(demo, "on_new_images"), [None, "", None, None, None, None, ""], "hash-10")
    text = json.dumps(out)
    assert out.get("success") is False and "another user's" in text, text[:400]
    assert "was the last one" not in text and "sample" not in text  # nothing of ana's sample
    with _login(url, "ana", "op-pass") as c:  # ana's inspection is still there: she can ask about it
        out = _call(c, _fn_index(demo, "on_ask"), ["Is it hard or soft?", [], None], "hash-10")
    assert "another user's" not in json.dumps(out) and out.get("success") is True, json.dumps(out)[:300]


def test_an_open_station_refuses_a_rebound_host_name(tmp_path, test_checkpoint):
    """Issue 49, item 6: without --auth-file, requests with ``Host: evil.example:PORT`` and a
    matching ``Origin`` (DNS rebinding: the attacker's name pointed at 127.0.0.1) read the config
    and ran an export: the origin check compares the origin with whatever Host is sent."""
    station = Station(tmp_path / "data", checkpoint=test_checkpoint, spawn_workers=False)
    port = free_port()
    demo = launch(station, host="127.0.0.1", port=port, block=False, allowed_hosts=["station.line.example"])
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}/", timeout=30) as c:
            evil = {"Host": f"evil.example:{port}", "Origin": f"http://evil.example:{port}"}
            r = c.get("config", headers=evil)
            assert r.status_code == 403 and "--allowed-host" in r.text, (r.status_code, r.text[:200])
            assert "components" not in r.text
            # The names it serves: an IP address, localhost, and the one given.
            for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"station.line.example:{port}"):
                ok = c.get("config", headers={"Host": host, "Origin": f"http://{host}"})
                assert ok.status_code == 200, (host, ok.status_code)
    finally:
        demo.close()  # this one only: the module's served station stays up
        station.close()


def test_logged_in_pages_cannot_be_framed_or_sniffed_and_the_cookie_is_lax(served):
    """Issue 49, item 9: no X-Frame-Options, CSP frame-ancestors or nosniff on logged-in pages;
    the session cookie was SameSite=None (sent with other sites' requests on localhost)."""
    url, _, _, _ = served
    with httpx.Client(base_url=url, timeout=30) as c:
        r = c.post("login", data={"username": "ana", "password": "op-pass"})
        assert r.status_code == 200
        cookies = r.headers.get_list("set-cookie")
        assert cookies and all("samesite=none" not in v.lower() for v in cookies), cookies
        assert all("samesite=lax" in v.lower() for v in cookies if v.startswith("access-token")), cookies
        page = c.get("")
    assert page.status_code == 200
    assert page.headers["x-frame-options"] == "SAMEORIGIN"
    assert "frame-ancestors 'self'" in page.headers["content-security-policy"]
    assert page.headers["x-content-type-options"] == "nosniff"


def test_a_login_ends_when_idle_and_after_its_lifetime():
    """Issue 49, item 9: tokens never expired (only a logout revoked them)."""
    import asyncio
    from types import SimpleNamespace

    from app.security import LoginWall

    async def inner(scope, receive, send):
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    now = [0.0]
    wall = LoginWall(inner, idle_s=60, lifetime_s=300, clock=lambda: now[0])
    gradio_app = SimpleNamespace(auth=object(), tokens={"t-ana": "ana", "t-bob": "bob"}, cookie_id="c")

    def status(token: str) -> int:
        scope = {
            "type": "http",
            "method": "GET",
            "path": "/gradio_api/queue/data",  # behind the wall
            "headers": [(b"cookie", f"access-token-c={token}".encode())],
            "client": ("10.0.0.5", 5000),
            "app": gradio_app,
        }
        sent = []

        async def send(message):
            sent.append(message)

        async def receive():
            return {"type": "http.request", "body": b""}

        asyncio.run(wall(scope, receive, send))
        return sent[0]["status"]

    assert status("t-ana") == 200 and status("t-bob") == 200
    for t in (50, 100):
        now[0] = t
        assert status("t-ana") == 200  # used: its idle clock starts again
    now[0] = 115  # bob unused for 115 s: over the 60 s idle limit
    assert status("t-bob") == 401 and "t-bob" not in gradio_app.tokens
    for t in range(140, 301, 40):  # ana keeps working ...
        now[0] = t
        assert status("t-ana") == 200
    now[0] = 301  # ... and her login ends at its lifetime all the same
    assert status("t-ana") == 401 and "t-ana" not in gradio_app.tokens


def test_concurrent_uploads_reserve_their_bytes_against_the_floor():
    """Issue 49, item 8: three 24 MB uploads with 70 MB free each passed the free-space check
    (each alone fits) and the third filled the disk mid-write: a 500 and a partial file."""
    from app.security import UploadSpace

    free, mb = 70 * 2**20, 2**20

    def disk_problem(need: int = 0) -> str | None:
        return None if need <= free else f"the station's disk is nearly full (needs {need // mb} MB)"

    space = UploadSpace()
    assert space.reserve(disk_problem, 24 * mb) is None
    assert space.reserve(disk_problem, 24 * mb) is None
    refused = space.reserve(disk_problem, 24 * mb)  # 72 MB with the two in flight
    assert refused and "nearly full" in refused and space.in_flight == 48 * mb
    space.release(24 * mb)  # one finished
    assert space.reserve(disk_problem, 24 * mb) is None and space.in_flight == 48 * mb


def test_an_upload_the_disk_cannot_hold_is_removed_at_once_and_answered_as_json(tmp_path, test_checkpoint):
    """Issue 49, item 8: an upload whose write failed midway (the disk filled by something else
    after its space was checked) got Gradio's plain-text 500, and its partial file stayed until
    the next start. Here Gradio's cache is a real 1 MB disk and the upload 3 MB."""
    from app.security import HOLD, UPLOADS

    cache = tmp_path / "data" / "cache"
    cache.mkdir(parents=True)
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(cache)], capture_output=True, text=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"a small disk cannot be mounted here (mount needs root): {mounted.stderr.strip()}")
    station = demo = None
    try:
        station = Station(tmp_path / "data", checkpoint=test_checkpoint, spawn_workers=False)
        station.min_free_bytes = 0  # the data dir's own disk has room: the cache's fills midway
        port = free_port()
        demo = launch(station, host="127.0.0.1", port=port, block=False)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}/", timeout=60) as c:
            big = b"\x89PNG\r\n\x1a\n" + os.urandom(3 * 2**20)
            r = c.post("gradio_api/upload", files={"files": ("big.png", big, "image/png")})
            assert r.status_code == 507, (r.status_code, r.text[:200])
            body = r.json()
            assert "disk filled during the upload" in body["error"] and body["sort"] == HOLD
            assert "\n" not in body["error"]
            assert [p for p in cache.rglob("*") if p.is_file()] == []  # the partial went at once
            assert UPLOADS.in_flight == 0
            ok = c.post(
                "gradio_api/upload", files={"files": ("r.png", open(png(tmp_path / "s.png", 2), "rb"))}
            )
            assert ok.status_code == 200, ok.text[:200]  # and the station still takes work
    finally:
        if demo is not None:
            demo.close()
        if station is not None:
            station.close()
        subprocess.run(["umount", "-l", str(cache)], capture_output=True)


def test_the_page_says_who_is_logged_in_and_logging_out_ends_the_login(served):
    """Issue 54, 6: no "logged in as" and no way to log out."""
    url, demo, _, _ = served
    with _login(url, "ana", "op-pass") as c:
        out = _call(c, _fn_index(demo, "who"), [], "hash-who")
        shown = json.dumps(out)
        assert "Logged in as <b>ana</b> (operator)" in shown and 'href=\\"/logout\\"' in shown, shown[:400]
        r = c.get("logout", follow_redirects=False)
        assert r.status_code in (302, 303, 307), r.text[:200]
        again = _call(c, _fn_index(demo, "who"), [], "hash-who-2")
        assert again.get("refused") in (401, 403) or again.get("success") is False, json.dumps(again)[:300]


def test_an_operator_is_not_shown_the_engineers_tabs(served):
    """Issue 54, 6: operators saw the Adapt and Data tabs' controls live and learnt they may not
    use them from a red toast. Hidden by role (the handlers still refuse them: tests above)."""
    url, demo, _, _ = served
    for user, password, shown in (("ana", "op-pass", False), ("eve", "eng-pass", True)):
        with _login(url, user, password) as c:
            out = _call(c, _fn_index(demo, "engineer_tabs"), [], f"tabs-{user}")
        adapt, data = out["output"]["data"]
        assert adapt["visible"] is shown and data["visible"] is shown, (user, json.dumps(out)[:300])
