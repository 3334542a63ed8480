"""The login in headless Chromium (Debian's, through playwright): who is logged in, and a login
that ends while the page is open (issue 54, 6)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from app.services import Station
from app.ui import launch
from tests.app.helpers import free_port, write_users

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed"),
]
WAIT = 60_000


def test_a_login_ended_elsewhere_takes_the_page_back_to_the_login_not_to_401_toasts(
    tmp_path, test_checkpoint
):
    """A session revoked while its page was open (logged out in another tab here) answered every
    click with ``HTTP 401: {"detail": ...}`` toasts and a bare "Error". The first click after
    now takes the page to the login, and logging in again gives a working page."""
    from playwright.sync_api import expect, sync_playwright

    station = Station(
        tmp_path / "data", checkpoint=test_checkpoint, auth_file=write_users(tmp_path / "u.json"),
        spawn_workers=False,
    )  # fmt: skip
    port = free_port()
    launch(station, host="127.0.0.1", port=port, block=False)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            context = browser.new_context(viewport={"width": 1400, "height": 1000})
            page = context.new_page()

            def log_in() -> None:
                page.get_by_label("username").fill("ana")
                page.get_by_label("password").fill("op-pass")
                page.get_by_role("button", name="Login").click()
                expect(page.locator("#inspect-btn")).to_be_visible(timeout=WAIT)

            page.goto(f"http://127.0.0.1:{port}/", timeout=WAIT)
            log_in()
            expect(page.locator("#who")).to_contain_text("Logged in as ana (operator)", timeout=WAIT)
            expect(page.locator("#logout")).to_be_visible()

            other = context.new_page()  # the same login, logged out in another tab
            other.goto(f"http://127.0.0.1:{port}/logout", timeout=WAIT)
            other.close()

            page.locator("#inspect-btn").click()
            expect(page.get_by_label("password")).to_be_visible(timeout=WAIT)
            assert "HTTP 401" not in page.content()
            log_in()  # and the way back in works
            expect(page.locator("#who")).to_contain_text("Logged in as ana", timeout=WAIT)
            browser.close()
    finally:
        import gradio as gr

        gr.close_all()
        station.close()
