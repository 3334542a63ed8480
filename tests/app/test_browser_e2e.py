"""The operator's day in headless Chromium (Debian's, through playwright): upload a pair, ask
the four questions, correct an answer, create a defect class, label examples, adapt on the
``test`` preset to completion, and see the 3D viewer. Screenshots go to ``$VITATOUCH_ARTIFACTS``
(default: the test's temporary folder)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from app.services import Station
from app.ui import launch
from tests.app.helpers import (
    add_defect_examples,
    free_port,
    open_station_page,
    play_recording_as_sensor,
    tinted_png,
)
from tests.realdata import TAXIM

REAL = TAXIM
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed"),
]


def test_operator_flow_in_the_browser(tmp_path, test_checkpoint):
    from playwright.sync_api import expect, sync_playwright

    shots = Path(os.environ.get("VITATOUCH_ARTIFACTS", tmp_path / "screens"))
    shots.mkdir(parents=True, exist_ok=True)
    station = Station(tmp_path / "data", checkpoint=test_checkpoint, worker_idle_exit_s=2)
    add_defect_examples(station, tmp_path)  # Normal and Scratch on three parts each
    port = free_port()
    launch(station, port=port, block=False)
    try:
        with sync_playwright() as p:
            browser, page = open_station_page(p, port, CHROMIUM)
            # Inspect: a pair, the four questions.
            page.locator("#rgb-input input[type=file]").set_input_files(
                tinted_png(tmp_path / "rgb.png", 99, 0)
            )
            # The tactile image comes from the sensor panel: a recording of real presses plays
            # as the sensor; background first, then a press.
            play_recording_as_sensor(page, str(REAL))
            page.wait_for_timeout(1500)
            page.screenshot(path=str(shots / "sensor.png"), full_page=True)
            page.get_by_label("Live depth preview").uncheck()
            page.wait_for_timeout(1500)
            page.click("#inspect-btn")
            expect(page.locator("#inspect-status")).to_contain_text("stored", timeout=120_000)
            expect(page.locator("#viewer iframe")).to_be_visible(timeout=60_000)
            for n, task in enumerate(["hardness", "roughness", "material", "defect"], 1):
                page.click(f"#quick-{task}")
                expect(page.locator("#chat .bot")).to_have_count(n, timeout=120_000)
                page.wait_for_timeout(500)
            page.wait_for_timeout(3000)
            page.screenshot(path=str(shots / "inspect.png"), full_page=True)
            # Correct the last answer in words.
            page.get_by_text("Correct the last answer").click()
            page.get_by_label("Or the right answer, in words").fill("Normal, no visible defect")
            page.click("#correct-btn")
            expect(page.locator("#correct-status")).to_contain_text("saved", timeout=60_000)
            # Labels: a new defect class, then two examples of it on two parts.
            page.get_by_role("tab", name="Labels").click()
            page.get_by_label("Class name").fill("Dent")
            page.click("#class-btn")
            expect(page.locator("#label-status")).to_contain_text("added", timeout=60_000)
            assert "Dent" in station.store.label_set("defect").classes
            for i in range(3):  # K=3 (every example trains) on three parts: measured by part
                sid, _, _ = station.store.add_labelled_sample(
                    rgb=Path(tinted_png(tmp_path / f"d{i}.png", 50 + i, 2)).read_bytes(),
                    part=f"dent-{i}",
                )
                page.locator("#label-sample input").fill(str(sid))
                page.locator("#label-set input").fill("defect")
                page.locator("#label-set input").press("Enter")
                page.wait_for_timeout(800)
                page.locator("#label-value input").click()
                page.get_by_role("option", name="Dent", exact=True).click()
                page.click("#label-btn")
                expect(page.locator("#label-status")).to_contain_text(f"Sample {sid}", timeout=60_000)
            page.click("#audit-btn")
            expect(page.locator("#audit-table")).to_contain_text("new class", timeout=60_000)
            expect(page.locator("#audit-table")).to_contain_text("correction")
            page.screenshot(path=str(shots / "labels.png"), full_page=True)
            # Adapt: K=3 on the test preset, to completion.
            page.get_by_role("tab", name="Adapt").click()
            page.locator("#adapt-set input").fill("defect")
            page.locator("#adapt-set input").press("Enter")
            page.wait_for_timeout(800)
            page.locator("#adapt-k input[type=number]").fill("3")
            page.locator("#adapt-k input[type=number]").press("Enter")
            page.click("#adapt-btn")
            expect(page.locator("#adapt-result")).to_contain_text("succeeded", timeout=240_000)
            page.screenshot(path=str(shots / "adapt.png"), full_page=True)
            browser.close()
        first = station.store.get_sample(1 + 6)  # after the six examples already there
        assert first.tactile_sha and first.background_sha  # the captured press and background
        run = station.store.runs()[0]
        assert run.status == "succeeded"
        assert set(run.hyperparameters["classes"]) == {"Normal", "Scratch", "Dent"}
        # the four questions are turns 1-4 of the conversation; the defect answer was corrected
        assert station.store.corrections(4)[0].new_answer == "Normal, no visible defect"
    finally:
        import gradio as gr

        gr.close_all()
        station.close()


def _drop(page, selector: str, path: Path) -> None:
    """Drop a file on the element ``selector`` as a browser does (drag enter, over, drop)."""
    mime = {".png": "image/png", ".txt": "text/plain"}[path.suffix]
    page.evaluate(
        """([selector, data, name, mime]) => {
            const files = new DataTransfer();
            files.items.add(new File([new Uint8Array(data)], name, {type: mime}));
            const el = document.querySelector(selector);
            for (const type of ['dragenter', 'dragover', 'drop'])
                el.dispatchEvent(new DragEvent(type, {dataTransfer: files, bubbles: true, cancelable: true}));
        }""",
        [selector, list(path.read_bytes()), path.name, mime],
    )


def test_a_file_that_is_not_an_image_is_refused_in_one_toast(tmp_path, test_checkpoint):
    """A text file in the RGB or tactile slot: one toast with its one-line reason (the page's own
    check of the type, or the station's of the bytes for a text file renamed .png), the slot
    cleared and the panels as they were."""
    from playwright.sync_api import expect, sync_playwright

    lines = "pressure readings: 1, 2, 3\n" * 20
    for name in ("notes.txt", "touch.txt", "notes.png", "touch.png", "drop.txt"):  # .png: renamed
        (tmp_path / name).write_text(lines)
    cases = [  # chosen in the file dialogue, or dropped on the slot
        ("#rgb-input", "notes.txt", "Invalid file type: notes.txt", False),
        ("#tactile-input", "touch.txt", "Invalid file type: touch.txt", False),
        ("#rgb-input", "notes.png", "RGB image is not an image", False),
        ("#tactile-input", "touch.png", "tactile image is not an image", False),
        ("#rgb-input", "drop.txt", "Invalid file type: drop.txt", True),
        ("#tactile-input", "notes.png", "tactile image is not an image", True),
    ]
    station = Station(tmp_path / "data", checkpoint=test_checkpoint, spawn_workers=False)
    port = free_port()
    launch(station, port=port, block=False)
    try:
        with sync_playwright() as p:
            browser, page = open_station_page(p, port, CHROMIUM)
            toasts = page.locator("[data-testid='toast-text']")  # one per message, also when grouped
            for slot, name, message, dropped in cases:
                said = toasts.filter(has_text=message)
                expect(said).to_have_count(0, timeout=60_000)  # an earlier one has gone
                box = page.locator(slot).bounding_box()
                if dropped:
                    _drop(page, f"{slot} .wrap", tmp_path / name)
                else:
                    page.locator(f"{slot} input[type=file]").set_input_files(str(tmp_path / name))
                expect(said).to_have_count(1, timeout=60_000)
                for _ in range(3):  # and no second one after it
                    page.wait_for_timeout(1000)
                    expect(said).to_have_count(1)
                expect(page.locator(f"{slot} img")).to_have_count(0, timeout=60_000)  # the slot is empty
                assert page.locator(slot).bounding_box() == box, slot
            browser.close()
        assert station.store.page_samples(per_page=1).total == 0
    finally:
        import gradio as gr

        gr.close_all()
        station.close()


def test_the_readme_screenshots_are_taken_by_a_script_that_runs(tmp_path, test_checkpoint):
    """docs/screens/take.py walks the current page: it fails here when a tab it visits changes."""
    out = tmp_path / "screens"
    script = Path(__file__).resolve().parents[2] / "docs" / "screens" / "take.py"
    proc = subprocess.run(
        [sys.executable, str(script), "--out", str(out), "--checkpoint", str(test_checkpoint),
         "--draw-wait", "1"],
        capture_output=True, text=True, timeout=900, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert sorted(p.name for p in out.glob("*.png")) == [
        "adapt.png", "data.png", "inspect.png", "labels.png", "review.png", "sensor.png"
    ]  # fmt: skip
    assert (out / "model.txt").read_text().strip() in proc.stdout
