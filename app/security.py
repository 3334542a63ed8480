"""A login wall in front of every route of the app, for stations run with ``--auth-file``.

Gradio checks the login on its config, API and file routes, but not on all of them (its upload
progress, heartbeat, cancel, stream and reset routes answer anyone who knows a session hash). A
station next to a robot cell should answer nobody it does not know, so this ASGI middleware sits
in front of the whole app: a request without a valid session cookie gets only what the login page
itself needs (the page shell, its scripts and styles, the login form's POST), and ``401`` for
everything else; a websocket is closed with code 1008. The tokens are Gradio's own (``app.tokens``,
filled by its ``/login``), so there is one login, not two.
"""

from __future__ import annotations

import json

from starlette.requests import HTTPConnection

#: Paths a browser needs before it has logged in: the page shell and the login form.
PUBLIC_PATHS = frozenset(
    {
        "/",
        "/login",
        "/login/",
        "/logout",
        "/favicon.ico",
        "/theme.css",
        "/manifest.json",
        "/robots.txt",
        "/config",  # answers 401 itself, with the login message the page shows
        "/config/",
        "/gradio_api/login_check",
        "/gradio_api/login_check/",
        "/gradio_api/app_id",
        "/gradio_api/app_id/",
    }
)
#: Static assets of the front end (scripts, styles, fonts): no data of the station.
PUBLIC_PREFIXES = ("/assets/", "/static/", "/svelte/", "/gradio_api/assets/", "/gradio_api/static/")


#: Gradio calls this on itself while it starts (no cookie): allowed from the station only.
LOOPBACK_PATHS = frozenset({"/gradio_api/startup-events", "/gradio_api/startup-events/"})


def is_public(path: str, client_host: str | None = None) -> bool:
    if path in LOOPBACK_PATHS:
        return client_host in ("127.0.0.1", "::1")
    return path in PUBLIC_PATHS or path.startswith(PUBLIC_PREFIXES)


class LoginWall:
    """ASGI middleware: only logged-in requests pass, except :func:`is_public` paths.

    Args:
        app: the ASGI app behind the wall (Gradio's, whose ``App`` keeps the login tokens and
            arrives as ``scope["app"]``).
    """

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        client = scope.get("client") or (None, None)
        if scope["type"] not in ("http", "websocket") or is_public(scope.get("path", ""), client[0]):
            await self.app(scope, receive, send)
            return
        gradio_app = scope.get("app")
        if gradio_app is not None and await _logged_in(gradio_app, HTTPConnection(scope)):
            await self.app(scope, receive, send)
            return
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008})
            return
        body = json.dumps({"detail": "Not authenticated: log in first"}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 401,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


async def _logged_in(gradio_app, conn: HTTPConnection) -> bool:
    if getattr(gradio_app, "auth", None) is None and getattr(gradio_app, "auth_dependency", None) is None:
        return True  # no login configured on this app
    tokens = getattr(gradio_app, "tokens", {})
    cookie_id = getattr(gradio_app, "cookie_id", "")
    for name in (f"access-token-{cookie_id}", f"access-token-unsecure-{cookie_id}"):
        token = conn.cookies.get(name)
        if token and tokens.get(token) is not None:
            return True
    return False
