"""The page: the header and the tabs composed into one Blocks (:func:`build`), and :func:`launch`."""

from __future__ import annotations

import html
import os
from collections.abc import Iterable

import gradio as gr
from gradio.exceptions import InvalidPathError

from app.capture import SensorRegistry
from app.security import PERMISSIONS, LoginThrottle, LoginWall, guard_lifespan, login_gate, served_hosts
from app.services import Station, check_host
from app.ui.adapt_tab import build_adapt_tab
from app.ui.common import _label_sets, _viewer, _views_dir
from app.ui.data_tab import build_data_tab
from app.ui.inspect_tab import build_inspect_tab
from app.ui.labels_tab import build_labels_tab
from app.ui.review_tab import SHORTCUTS_JS, build_review_tab
from app.ui.robot_api import build_robot_api
from vitatouch.errors import VitaTouchError


class StationBlocks(gr.Blocks):
    """Gradio's Blocks, saying why a call naming a file that was never uploaded is refused.

    Gradio refuses such a file before any handler runs, with an error it does not show (the
    robot got ``{"error": null}``); this gives the reason in one line instead.
    """

    async def preprocess_data(self, block_fn, inputs, state, explicit_call: bool = False):
        try:
            return await super().preprocess_data(block_fn, inputs, state, explicit_call)
        except InvalidPathError:
            raise gr.Error(
                "a file this call names was not uploaded to the station: upload it first "
                "(gradio_client's handle_file does)",
                print_exception=False,
            ) from None


def build(station: Station, *, sensor_registry: SensorRegistry | None = None) -> gr.Blocks:
    """The app's Blocks for a station (launch it with :func:`launch`)."""
    viewer = _viewer()
    sensors = sensor_registry or SensorRegistry()

    # Uploads are stored as blobs when used; the copies Gradio keeps in data/cache go after a day.
    with StationBlocks(title="VitaTouch Workstation", delete_cache=(3600, 86400)) as demo:
        state = gr.State(None)
        gr.Markdown("# VitaTouch Workstation")
        if station.access.open:
            gr.Markdown("*Open access: no `--auth-file`, listening on 127.0.0.1 only.*")
        else:  # who is logged in, in what role, and the way out (issue 54, 6)
            who = gr.HTML(elem_id="who")
            demo.load(_who(station), None, who, api_visibility="private")
        if station.adapter_problem:
            gr.Markdown(
                f"**Running without the active adapter:** {html.escape(station.adapter_problem)}",
                elem_id="adapter-problem",
            )

        # Said on every page load: a station whose disk filled up while it ran takes no new work.
        disk = gr.Markdown(visible=False, elem_id="disk-problem")
        demo.load(_disk_notice(station), None, disk, api_visibility="private", queue=False)

        build_inspect_tab(demo, station, state, viewer, sensors)
        build_review_tab(station)
        label_sets = _label_sets(station)  # the Labels and Adapt tabs' label-set dropdowns
        build_labels_tab(station, label_sets)
        adapt = build_adapt_tab(station, label_sets)
        data = build_data_tab(station)
        build_robot_api(station)
        # An operator is not shown the engineer's tabs (issue 54, 6: they saw the controls and
        # learnt they may not use them from a red toast). Every handler still checks the role.
        demo.load(_engineer_tabs(station), None, [adapt.tab, data], api_visibility="private")

    return demo


#: A login that ended while the page was open (logged out in another tab, idle or past its
#: lifetime, revoked) answered every click with a toast of ``HTTP 401: {"detail": ...}`` and a
#: bare "Error" (issue 54, 6): the page's calls go through ``window.fetch``, so the first one the
#: station refuses as not logged in takes the page to the login instead.
SESSION_JS = """
() => {
  if (window.__vitatouchSession) return;
  window.__vitatouchSession = true;
  const plain = window.fetch.bind(window);
  window.fetch = async (...args) => {
    const res = await plain(...args);
    if (res.status === 401) {
      const target = args[0] && args[0].url ? args[0].url : String(args[0]);
      const url = new URL(target, window.location.href);
      if (url.origin === window.location.origin && url.pathname !== '/login') {
        window.location.replace('/?login=ended');
      }
    }
    return res;
  };
}
"""


def page_js() -> str:
    """The page's one script (Gradio takes one function): the Review tab's keyboard shortcuts,
    and the way back to the login when it has ended."""
    return f"() => {{ ({SHORTCUTS_JS.strip()})(); ({SESSION_JS.strip()})(); }}"


def _engineer_tabs(station: Station):
    def engineer_tabs(request: gr.Request):
        try:
            user = station.access.user(getattr(request, "username", None))
        except VitaTouchError:
            return gr.update(visible=False), gr.update(visible=False)
        can = PERMISSIONS.get(user.role, set())
        return gr.update(visible="adapt" in can), gr.update(visible=bool({"import", "export"} & can))

    return engineer_tabs


def _who(station: Station):
    def who(request: gr.Request):
        name = getattr(request, "username", None)
        try:
            user = station.access.user(name)
        except VitaTouchError:
            return '<a href="/">Log in</a>'
        return (
            f"Logged in as <b>{html.escape(user.name)}</b> ({html.escape(user.role)}) · "
            '<a href="/logout" id="logout">Log out</a>'
        )

    return who


def _disk_notice(station: Station):
    def notice():
        problem = station.disk_problem()
        if problem is None:
            return gr.update(value="", visible=False)
        return gr.update(value=f"**New work is refused:** {html.escape(problem)}.", visible=True)

    return notice


def launch(
    station: Station,
    *,
    host: str = "127.0.0.1",
    port: int = 7860,
    block: bool = True,
    login_throttle: LoginThrottle | None = None,
    allowed_hosts: Iterable[str] = (),
):
    """Start the app and return its Blocks (with ``block=False``, once it serves). Without an auth
    file it listens on 127.0.0.1 only; with one, failed logins back off by ``login_throttle``
    (default: :class:`LoginThrottle`'s). Requests are served under ``localhost``, the machine's
    name, an IP address and the names in ``allowed_hosts`` only (:func:`served_hosts`)."""
    check_host(host, open_access=station.access.open)
    # Gradio keeps uploads and the files it serves in GRADIO_TEMP_DIR: inside the data dir, so
    # the app serves nothing from outside it (and a station's uploads stay with its data).
    os.environ["GRADIO_TEMP_DIR"] = str((station.data_dir / "cache").resolve())
    demo = build(station)
    # Other sites' pages and oversized bodies are refused in front of everything, open or not.
    # So is an upload while the disk is under its floor, before Gradio writes a byte of it.
    # So is a request under a host name the station does not serve (DNS rebinding).
    # Behind the login the disk's state is told after it, to logged-in users only.
    open_disk = station.disk_problem if station.access.open else None
    app_kwargs: dict = {
        "lifespan": guard_lifespan(disk_problem=open_disk, allowed_hosts=served_hosts(allowed_hosts))
    }
    auth = None
    if not station.access.open:  # every route behind the login, not only those Gradio checks itself
        from starlette.middleware import Middleware

        throttle = login_throttle or LoginThrottle()
        auth = login_gate(station.access, throttle, station.store.record_login_backoff)
        app_kwargs["middleware"] = [
            Middleware(LoginWall, access=station.access, disk_problem=station.disk_problem)
        ]
    demo.queue(default_concurrency_limit=4)
    demo.launch(
        server_name=host,
        server_port=port,
        auth=auth,
        prevent_thread_lock=not block,
        max_file_size=f"{25}mb",
        # Pages are served inline only from here (3D views); everything else a user might name
        # is refused or sent as a download by Gradio's file route, behind the same login.
        allowed_paths=[str(_views_dir(station))],
        js=page_js(),
        footer_links=["api"],
        ssr_mode=False,
        auth_message="VitaTouch Workstation: log in with your station account.",
        app_kwargs=app_kwargs,
    )
    return demo
