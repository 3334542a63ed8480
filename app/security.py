"""A login wall in front of every route of the app, for stations run with ``--auth-file``.

Gradio checks the login on its config, API and file routes, but not on all of them (its upload
progress, heartbeat, cancel, stream and reset routes answer anyone who knows a session hash). A
station next to a robot cell should answer nobody it does not know, so this ASGI middleware sits
in front of the whole app: a request without a valid session cookie gets only what the login page
itself needs (the page shell, its scripts and styles, the login form's POST), and ``401`` for
everything else; a websocket is closed with code 1008. The tokens are Gradio's own (``app.tokens``,
filled by its ``/login``), so there is one login, not two. Behind the wall, a stranger's page
shell carries no description of the API, and an engineer's export is served to engineers only.

In front of everything (Gradio's own CORS middleware included), :class:`StationGuard` refuses
requests from other sites' pages (a browser's ``Origin`` that is not the station's) and request
bodies over the upload limit. :func:`login_gate` is the login Gradio calls: a back-off per user
name and per client address (:class:`LoginThrottle`, recorded in the store's audit), the same
hash for unknown names as for known ones, and the hash off the event loop.

Who may do what lives here too: the roles (:data:`PERMISSIONS`), the auth file's users
(:class:`Access`) and their password hashes (:func:`hash_password`), which the station's services
check for every action.
"""

from __future__ import annotations

import errno
import hashlib
import hmac
import ipaddress
import json
import logging
import math
import os
import posixpath
import re
import sys
import threading
import time
import urllib.parse
from collections import OrderedDict
from collections.abc import Callable, Iterable
from contextlib import asynccontextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from pathlib import Path

from starlette.requests import HTTPConnection

from vitatouch.errors import VitaTouchError

#: What each role may do (engineers may do everything operators may).
PERMISSIONS = {
    "operator": {"inspect", "correct", "label", "review"},
    "engineer": {"inspect", "correct", "label", "review", "adapt", "activate", "import", "export"},
}
#: The largest upload a request may carry (an image or a press clip), bytes.
MAX_UPLOAD_BYTES = 25 * 1024 * 1024
#: What a robot is told to do with a part the station cannot judge (or refuses to).
HOLD = "hold for manual inspection"


class AccessDenied(VitaTouchError):
    """The user's role does not allow the action."""


@dataclass
class User:
    name: str
    role: str


def hash_password(password: str, *, iterations: int = 200_000, salt: bytes | None = None) -> str:
    """``pbkdf2_sha256$<iterations>$<salt hex>$<hash hex>``, the form the auth file keeps."""
    salt = salt or os.urandom(16)
    digest = hashlib.pbkdf2_hmac("sha256", password.encode(), salt, iterations)
    return f"pbkdf2_sha256${iterations}${salt.hex()}${digest.hex()}"


def _check_password(stored: str, given: str) -> bool:
    try:
        algo, iterations, salt, digest = stored.split("$")
        if algo != "pbkdf2_sha256":
            return False
        got = hashlib.pbkdf2_hmac("sha256", given.encode(), bytes.fromhex(salt), int(iterations))
        return hmac.compare_digest(got.hex(), digest)
    except ValueError:
        return False


class Access:
    """Users and roles from an auth file (JSON: ``{"users": [{"name", "role", "password_hash"}]}``),
    or open access (everyone an engineer, on 127.0.0.1 only) without one."""

    def __init__(self, auth_file: str | Path | None = None) -> None:
        self.users: dict[str, tuple[str, str]] = {}
        self.open = auth_file is None
        self._decoy_hash: str | None = None
        if auth_file is None:
            return
        try:
            data = json.loads(Path(auth_file).read_text())
            for u in data["users"]:
                name, role, pw = str(u["name"]), str(u["role"]), str(u["password_hash"])
                if role not in PERMISSIONS:
                    raise VitaTouchError(f"--auth-file: user {name!r} has unknown role {role!r}")
                if not pw.startswith("pbkdf2_sha256$"):
                    raise VitaTouchError(
                        f"--auth-file: user {name!r}: password_hash must be pbkdf2_sha256 "
                        "(make one with: vitatouch serve --hash-password)"
                    )
                self.users[name] = (role, pw)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise VitaTouchError(f"--auth-file {auth_file}: unreadable ({exc})") from None
        if not self.users:
            raise VitaTouchError(f"--auth-file {auth_file}: no users")
        self._decoy()  # made now: a first unknown name must not cost a hash more than the next

    def login(self, username: str, password: str) -> bool:
        """Whether the password is the user's. An unknown name costs the same hash as a known
        one (against a decoy of the same strength), so the time of a refusal does not tell
        which names exist."""
        entry = self.users.get(username)
        matches = _check_password(entry[1] if entry is not None else self._decoy(), password)
        return entry is not None and matches

    def _decoy(self) -> str:
        """A hash of a random password at the auth file's first user's strength, made once."""
        if self._decoy_hash is None:
            stored = next(iter(self.users.values()))[1]
            try:
                iterations = int(stored.split("$")[1])
            except (IndexError, ValueError):
                iterations = 200_000
            self._decoy_hash = hash_password(os.urandom(16).hex(), iterations=iterations)
        return self._decoy_hash

    def user(self, username: str | None) -> User:
        if self.open:
            return User(username or "operator", "engineer")
        if not username or username not in self.users:
            raise AccessDenied("please log in")
        return User(username, self.users[username][0])

    def require(self, username: str | None, action: str) -> User:
        user = self.user(username)
        if action not in PERMISSIONS[user.role]:
            raise AccessDenied(f"{user.name} ({user.role}) may not {action}; ask an engineer")
        return user


log = logging.getLogger("vitatouch.app")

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


#: The engineer's export archive (the Data tab's), by the name Gradio serves it under, and the
#: permission downloading it needs: its ``/gradio_api/file=`` address is unguessable, but an
#: address is not a role.
EXPORT_ARCHIVE = "vitatouch-export"
#: The files only a role may fetch, by name: an export's zip, named by its format and time
#: ("vitatouch-export-parquet-20261225-091500.zip": two exports are told apart in a Downloads
#: folder, issue 54, 8), and the action it needs.
ENGINEER_FILES = ((re.compile(rf"^{EXPORT_ARCHIVE}(-[a-z]+-\d{{8}}-\d{{6}})?\.zip$"), "export"),)


def engineer_file(name: str) -> str | None:
    """The action a user needs to fetch the file ``name``, or None for anyone logged in."""
    return next((needs for pattern, needs in ENGINEER_FILES if pattern.match(name)), None)


FILE_ROUTES = ("/gradio_api/file=", "/gradio_api/file/")
#: The page shell embeds the API's description; a stranger's shell gets none (the page fetches
#: it from ``/gradio_api/info``, behind the wall, once logged in).
_API_INFO = re.compile(rb"window\.gradio_api_info = .*?;</script>", re.DOTALL)


#: A login ends after this long unused (seconds): a bench left logged in over a break is not
#: left open for the next shift.
SESSION_IDLE_S = 60 * 60
#: ... and after this long in all, used or not (one shift and its overtime): a robot's client
#: logs in again (a new ``gradio_client.Client``) when a call is refused as not logged in.
SESSION_LIFETIME_S = 12 * 60 * 60


class LoginWall:
    """ASGI middleware: only logged-in requests pass, except :func:`is_public` paths.

    Args:
        app: the ASGI app behind the wall (Gradio's, whose ``App`` keeps the login tokens and
            arrives as ``scope["app"]``).
        access: the station's users and roles, for the files only engineers may download.
    """

    def __init__(
        self,
        app,
        access: Access | None = None,
        *,
        idle_s: float = SESSION_IDLE_S,
        lifetime_s: float = SESSION_LIFETIME_S,
        clock: Callable[[], float] = time.monotonic,
        disk_problem: Callable[..., str | None] | None = None,
    ) -> None:
        self.app = app
        self.access = access
        #: Behind the login the disk's state is told to logged-in users only (issue 49).
        self.disk_problem = disk_problem
        self.idle_s, self.lifetime_s, self.clock = idle_s, lifetime_s, clock
        #: token -> (first seen, last used), for the idle and absolute lifetimes.
        self._seen: dict[str, tuple[float, float]] = {}

    async def __call__(self, scope, receive, send) -> None:
        client = scope.get("client") or (None, None)
        path = scope.get("path", "")
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        gradio_app = scope.get("app")
        known, user = (False, None) if gradio_app is None else self._login(gradio_app, HTTPConnection(scope))
        if is_public(path, client[0]):
            if path == "/" and not known:
                await self.app(scope, receive, _without_api_info(send))
            else:
                await self.app(scope, receive, send)
            return
        if not known:
            if scope["type"] == "websocket":
                await send({"type": "websocket.close", "code": 1008})
                return
            await _refuse(send, 401, "Not authenticated: log in first")
            return
        if path.startswith(FILE_ROUTES) and self.access is not None:
            # The name as the file route will resolve it ("x.zip/." is x.zip).
            named = posixpath.normpath(path.split("=", 1)[-1] if "=" in path else path[len(FILE_ROUTES[1]) :])
            needs = engineer_file(posixpath.basename(named))
            if needs is not None:
                try:
                    self.access.require(user, needs)
                except AccessDenied as exc:
                    await _refuse(send, 403, str(exc))
                    return
        if scope["type"] == "http":  # an upload reserves its bytes; the disk said after the login
            await _call_with_space(self.app, scope, receive, send, self.disk_problem)
        else:
            await self.app(scope, receive, send)

    def _login(self, gradio_app, conn: HTTPConnection) -> tuple[bool, str | None]:
        """(whether the request may pass the wall, the logged-in user's name or None). A login
        ends after :data:`SESSION_IDLE_S` unused or :data:`SESSION_LIFETIME_S` in all: its token
        is revoked (Gradio's tokens never expire), so a cookie copied off a bench stops working
        and the user logs in again."""
        if getattr(gradio_app, "auth", None) is None and getattr(gradio_app, "auth_dependency", None) is None:
            return True, None  # no login configured on this app
        tokens = getattr(gradio_app, "tokens", {})
        cookie_id = getattr(gradio_app, "cookie_id", "")
        now = self.clock()
        for name in (f"access-token-{cookie_id}", f"access-token-unsecure-{cookie_id}"):
            token = conn.cookies.get(name)
            if not token or tokens.get(token) is None:
                continue
            first, last = self._seen.get(token, (now, now))
            if now - last > self.idle_s or now - first > self.lifetime_s:
                tokens.pop(token, None)
                self._seen.pop(token, None)
                continue
            self._seen[token] = (first, now)
            if len(self._seen) > 4 * len(tokens) + 64:  # forget tokens a logout revoked
                self._seen = {t: v for t, v in self._seen.items() if t in tokens}
            return True, tokens[token]
        return False, None


def _without_api_info(send):
    """A ``send`` that takes the API's description out of the page shell it carries."""
    start: dict = {}
    chunks: list[bytes] = []

    async def send_shell(message) -> None:
        if message["type"] == "http.response.start":
            start.update(message)
            return
        if message["type"] != "http.response.body" or not start:
            await send(message)
            return
        chunks.append(message.get("body", b""))
        if message.get("more_body"):
            return
        body = _API_INFO.sub(b"window.gradio_api_info = null;</script>", b"".join(chunks))
        headers = [(k, v) for k, v in start.get("headers", []) if k.lower() != b"content-length"]
        await send({**start, "headers": [*headers, (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})

    return send_shell


async def _refuse(send, status: int, detail: str, headers: tuple = (), extra: dict | None = None) -> None:
    body = json.dumps({"detail": detail, **(extra or {})}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                *headers,
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


# -- in front of everything: other sites' pages, oversized bodies --------------------------------

#: The client address of the request being served (for the login back-off).
CLIENT_ADDRESS: ContextVar[str | None] = ContextVar("vitatouch_client_address", default=None)
#: A request's body may carry one upload at the limit, plus its form's few fields.
MAX_BODY_BYTES = MAX_UPLOAD_BYTES + 1024 * 1024
_BODY_METHODS = ("POST", "PUT", "PATCH", "DELETE")
#: Where Gradio writes uploads (the page's and gradio_client's).
UPLOAD_ROUTES = ("/gradio_api/upload", "/upload")


def same_origin(origin: str, host: str | None) -> bool:
    """Whether a browser's ``Origin`` names the host (and port) the request was sent to."""
    try:
        o = urllib.parse.urlsplit(origin)
        h = urllib.parse.urlsplit(f"//{host}")
        if o.scheme not in ("http", "https") or not o.hostname or not h.hostname:
            return False
        default = 443 if o.scheme == "https" else 80
        return o.hostname == h.hostname and (o.port or default) == (h.port or default)
    except ValueError:  # a malformed port or address
        return False


#: Host names a station always answers to (its loopback names); IP literals are always served.
LOOPBACK_NAMES = ("localhost",)


def served_hosts(extra: Iterable[str] = ()) -> frozenset[str]:
    """The host names the station answers to: ``localhost``, the machine's own name, and the
    names given with ``vitatouch serve --allowed-host`` (a reverse proxy's, the line's DNS
    name). Lower case, without port."""
    import socket

    names = {*LOOPBACK_NAMES, socket.gethostname(), socket.getfqdn()}
    names.update(x.strip() for x in extra if x and x.strip())
    return frozenset(n.lower().rstrip(".") for n in names if n)


def host_served(host: str | None, allowed: frozenset[str]) -> bool:
    """Whether a request's ``Host`` is one the station serves: an IP address (a browser that
    sent it was given the station's address itself), or one of ``allowed``. A name outside them
    is DNS rebinding: an attacker's page at ``evil.example``, its name pointed at the station
    after it loaded, calls the station as its own origin."""
    if not host:
        return True  # HTTP/1.0 without Host: no browser sends that
    try:
        name = urllib.parse.urlsplit(f"//{host}").hostname
    except ValueError:
        return False
    if not name:
        return False
    try:
        ipaddress.ip_address(name)
        return True
    except ValueError:
        return name.lower().rstrip(".") in allowed


class StationGuard:
    """ASGI middleware in front of the whole app (:func:`guard_lifespan` puts it there, outside
    Gradio's CORS middleware, which lets any ``localhost`` page call a station on 127.0.0.1 with
    the operator's cookie, and any page at all call one reached by its network address).

    A request whose ``Origin`` is not the station's own is refused (403; a websocket is closed):
    only the station's pages may call it, and the robot cell's client, which sends no browser
    origin. A body over ``max_body_bytes`` is refused (413) before it is read, as is one of
    unknown length (411): Gradio's limit is per file, so one request could store many. While
    ``disk_problem`` gives a reason (the data dir's disk under its floor), an upload is refused
    (507) before Gradio writes any of it, as JSON a robot reads like a refused ``/inspect``.
    With ``allowed_hosts``, a request whose ``Host`` is a name outside them is refused (403)
    before the origin check, which only compares the origin with that host
    (:func:`host_served`: DNS rebinding).
    """

    def __init__(
        self,
        app,
        *,
        max_body_bytes: int = MAX_BODY_BYTES,
        disk_problem: Callable[..., str | None] | None = None,
        allowed_hosts: frozenset[str] | None = None,
    ) -> None:
        self.app = app
        self.allowed_hosts = allowed_hosts
        self.max_body_bytes = max_body_bytes
        self.disk_problem = disk_problem

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        if scope["type"] == "http":
            send = _hardened(send)  # the guard's own refusals carry the headers too
        headers = {k.lower(): v for k, v in scope.get("headers", [])}
        host = headers.get(b"host", b"").decode("latin-1")
        if self.allowed_hosts is not None and not host_served(host, self.allowed_hosts):
            if scope["type"] == "websocket":
                await send({"type": "websocket.close", "code": 1008})
                return
            await _refuse(
                send,
                403,
                f"host {host[:100]!r} is not a name this station serves; if it is the station's, "
                "start it with --allowed-host NAME",
            )
            return
        origin = headers.get(b"origin")
        if origin is not None and not same_origin(
            origin.decode("latin-1"), headers.get(b"host", b"").decode("latin-1")
        ):
            if scope["type"] == "websocket":
                await send({"type": "websocket.close", "code": 1008})
                return
            await _refuse(send, 403, "cross-site request refused: only the station's own pages may call it")
            return
        if scope["type"] == "http" and scope.get("method") in _BODY_METHODS:
            length = headers.get(b"content-length")
            if length is None and b"transfer-encoding" in headers:
                await _refuse(send, 411, "give the request's length (Content-Length)")
                return
            try:
                too_big = length is not None and int(length) > self.max_body_bytes
            except ValueError:
                await _refuse(send, 400, "Content-Length is not a number")
                return
            if too_big:
                limit = f"{MAX_UPLOAD_BYTES // 2**20} MB"
                await _refuse(send, 413, f"the request is over the station's {limit} limit")
                return

        client = scope.get("client") or (None, None)
        token = CLIENT_ADDRESS.set(client[0])
        try:
            if scope["type"] == "http":
                await _call_with_space(self.app, scope, receive, send, self.disk_problem)
            else:
                await self.app(scope, receive, send)
        finally:
            CLIENT_ADDRESS.reset(token)


class UploadSpace:
    """The bytes of the uploads in flight, reserved against the disk's floor: each upload is
    checked with its own length and every other upload's still being written, so three 24 MB
    uploads with 70 MB free do not all pass the check and then fill the disk (issue 49)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.in_flight = 0

    def reserve(self, disk_problem: Callable[..., str | None], n: int) -> str | None:
        """Reserve ``n`` bytes, or say why not (the disk under its floor with them)."""
        with self._lock:
            problem = disk_problem(self.in_flight + n)
            if problem is None:
                self.in_flight += n
            return problem

    def release(self, n: int) -> None:
        with self._lock:
            self.in_flight = max(0, self.in_flight - n)


UPLOADS = UploadSpace()


def _upload_length(scope) -> int | None:
    """An upload's declared length, or None for a request that is not an upload."""
    if scope.get("method") not in _BODY_METHODS:
        return None
    if not scope.get("path", "").rstrip("/").endswith(UPLOAD_ROUTES):
        return None
    for k, v in scope.get("headers", []):
        if k.lower() == b"content-length":
            try:
                return max(0, int(v))
            except ValueError:
                return 0
    return 0


#: The files an upload request has created (a list while one is served; see :func:`_note_created`).
_UPLOAD_FILES: ContextVar[list[str] | None] = ContextVar("vitatouch_upload_files", default=None)


def _note_created(event: str, args: tuple) -> None:
    """An audit hook (PEP 578): while an upload is served, note every file it creates, so one
    that fails mid-write can remove them at once. Gradio's form parser creates its temporary
    files in the request's own task, where :data:`_UPLOAD_FILES` is set; nothing else is noted."""
    if event != "open":
        return
    created = _UPLOAD_FILES.get()
    if created is None:
        return
    path, _mode, flags = args
    if isinstance(path, (str, bytes)) and isinstance(flags, int) and flags & os.O_CREAT:
        created.append(os.fsdecode(path))


sys.addaudithook(_note_created)  # once per process, at import; a no-op outside an upload


def _remove_created(paths: list[str]) -> int:
    removed = 0
    for path in dict.fromkeys(paths):
        try:
            os.truncate(path, 0)  # Gradio still holds it open: its space comes back only so
            os.unlink(path)
            removed += 1
        except OSError:  # renamed into the cache (written whole) or gone already
            continue
    return removed


def _upload_failure(exc: BaseException | None) -> tuple[int, str]:
    """The one-line answer to an upload that failed inside Gradio: 507 where the disk filled."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        return 507, (
            "the station's disk filled during the upload "
            f"({exc.strerror or 'no space left'}); nothing of it was kept: free space and send it again"
        )
    reason = (f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}") if exc and str(exc) else "an error"
    return 500, f"the upload failed ({reason}); nothing of it was kept: send it again"


async def _call_with_space(app, scope, receive, send, disk_problem) -> None:
    """Call ``app``, an upload only with its bytes reserved (:class:`UploadSpace`); refused
    (507, JSON a robot reads like a refused ``/inspect``) while the disk would go under its
    floor with it. An upload that fails inside Gradio (the disk filled by something else while
    it was written) has what it wrote removed at once and is answered as JSON, 507 for a full
    disk, rather than Gradio's plain-text 500 with the partial left until the next start."""
    n = _upload_length(scope) if disk_problem is not None else None
    if n is None:
        await app(scope, receive, send)
        return
    problem = UPLOADS.reserve(disk_problem, n)
    if problem is not None:
        await _refuse(send, 507, problem, extra={"error": problem, "sort": HOLD})
        return
    created: list[str] = []
    failed = started = False

    async def send_unless_failed(message):
        nonlocal failed, started
        if message["type"] == "http.response.start":
            if message.get("status", 200) >= 500:
                failed = True  # Starlette's plain "Internal Server Error": answered below instead
            else:
                started = True
        if not failed:
            await send(message)

    token = _UPLOAD_FILES.set(created)
    error: BaseException | None = None
    try:
        await app(scope, receive, send_unless_failed)
    except Exception as exc:  # answered as JSON below, logged with its reason
        if started:  # its answer is on its way: nothing to answer instead
            raise
        failed, error = True, exc
    finally:
        _UPLOAD_FILES.reset(token)
        UPLOADS.release(n)
    if not failed:
        return
    removed = _remove_created(created)
    status, message = _upload_failure(error)
    log.warning("upload of %d bytes failed (%s); removed %d partial file(s)", n, error, removed)
    await _refuse(send, status, message, extra={"error": message, "sort": HOLD})


#: Headers every answer carries: no other site may frame the station's pages (clickjacking its
#: buttons), no answer is sniffed into another type, no address leaks to another site.
HARDENING = (
    (b"x-frame-options", b"SAMEORIGIN"),
    (b"content-security-policy", b"frame-ancestors 'self'"),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"same-origin"),
)


def _hardened(send):
    """A ``send`` that adds :data:`HARDENING` to the answer and makes Gradio's login cookies
    ``SameSite=Lax`` (it sets its secure one ``SameSite=None``: sent with other sites' requests
    wherever the browser takes the station for secure, localhost included)."""

    async def hardened(message):
        if message["type"] == "http.response.start":
            headers = []
            for k, v in message.get("headers", []):
                if k.lower() == b"set-cookie" and v.startswith(b"access-token"):
                    v = re.sub(rb"(?i)samesite=none", b"SameSite=Lax", v)
                headers.append((k, v))
            have = {k.lower() for k, _ in headers}
            headers.extend((k, v) for k, v in HARDENING if k not in have)
            message = {**message, "headers": headers}
        await send(message)

    return hardened


def guard_lifespan(**guard_kwargs):
    """A ``lifespan`` for Gradio's ``app_kwargs`` that puts :class:`StationGuard` in front of
    the app's whole middleware stack as the server starts, before it serves a request. (Gradio
    adds its CORS middleware after the app's own, so a middleware given in ``app_kwargs`` runs
    after it; the built stack is Starlette's ``middleware_stack``.)"""

    @asynccontextmanager
    async def lifespan(app):
        inner = app.middleware_stack or app.build_middleware_stack()
        if not isinstance(inner, StationGuard):
            app.middleware_stack = StationGuard(inner, **guard_kwargs)
        yield

    return lifespan


# -- the login: back-off, the same work for every name, the hash off the event loop ---------------


class LoginThrottle:
    """Back-off after failed logins, per user name and per client address.

    A name may fail ``user_free`` times and an address ``address_free`` times (an address tries
    many names) before each further failure makes the next try wait, twice as long each time
    from ``first_s`` up to ``max_s``; failures older than ``forget_s`` are forgotten. A right
    password clears its name's count, not its address's (one good account must not buy a
    stranger more guesses). Names unknown to the auth file are counted alike, so a refusal
    tells nothing of which names exist.
    """

    def __init__(
        self,
        *,
        user_free: int = 5,
        address_free: int = 20,
        first_s: float = 1.0,
        max_s: float = 300.0,
        forget_s: float = 900.0,
        keep: int = 10_000,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.free = {"user": user_free, "address": address_free}
        self.first_s, self.max_s, self.forget_s, self.keep = first_s, max_s, forget_s, keep
        self.clock = clock
        # (kind, key) -> [failures, time of the last failure, waiting until]
        self._state: OrderedDict[tuple[str, str], list[float]] = OrderedDict()

    def _keys(self, user: str, address: str | None) -> list[tuple[str, str]]:
        return [("user", user[:200]), ("address", address or "unknown")]

    def wait_s(self, user: str, address: str | None) -> float:
        """Seconds until this name may try again from this address (0: now)."""
        now = self.clock()
        waits = [self._state[k][2] - now for k in self._keys(user, address) if k in self._state]
        return max([0.0, *waits])

    def failed(self, user: str, address: str | None) -> list[tuple[str, int, float]]:
        """Count a failed login; returns the back-offs it began: (``"user"`` or ``"address"``,
        failures, seconds to wait)."""
        now = self.clock()
        began = []
        for key in self._keys(user, address):
            state = self._state.pop(key, None)
            if state is None or now - state[1] > self.forget_s:
                state = [0, now, now]
            state[0] += 1
            state[1] = now
            over = int(state[0]) - self.free[key[0]]
            if over > 0:
                wait = min(self.max_s, self.first_s * 2 ** (over - 1))
                state[2] = now + wait
                began.append((key[0], int(state[0]), wait))
            self._state[key] = state
        while len(self._state) > self.keep:  # a flood of made-up names stays bounded
            self._state.popitem(last=False)
        return began

    def succeeded(self, user: str) -> None:
        self._state.pop(("user", user[:200]), None)


#: Hashes run at most this many at a time, in threads (each is ~0.1 s of one core).
HASH_THREADS = 2


def login_gate(
    access: Access,
    throttle: LoginThrottle | None = None,
    record: Callable[[str, str, str, int, float], None] | None = None,
):
    """The login Gradio calls (``launch(auth=...)``): an async function of (name, password).

    A name or an address backing off gets 429 with the seconds to wait, before any hash; else
    the password is hashed in a worker thread (the event loop keeps serving), for an unknown
    name as for a known one (:meth:`Access.login`). A back-off that begins is passed to
    ``record`` (name, address, ``"user"``/``"address"``, failures, seconds): the store's audit.
    """
    import anyio
    from fastapi import HTTPException

    throttle = throttle or LoginThrottle()
    limiter: list = []

    async def login(username: str, password: str) -> bool:
        address = CLIENT_ADDRESS.get() or "unknown"
        wait = throttle.wait_s(username, address)
        if wait > 0:
            raise HTTPException(
                status_code=429,
                detail=f"too many failed logins for this name or from this address: try again in "
                f"{math.ceil(wait)} s",
            )
        if not limiter:
            limiter.append(anyio.CapacityLimiter(HASH_THREADS))
        ok = await anyio.to_thread.run_sync(access.login, username, password, limiter=limiter[0])
        if ok:
            throttle.succeeded(username)
            return True
        for kind, failures, seconds in throttle.failed(username, address):
            if record is not None:
                try:
                    await anyio.to_thread.run_sync(record, username, address, kind, failures, seconds)
                except Exception:  # a locked or full store must not open the door or crash
                    log.exception("login back-off not recorded")
        return False

    return login
