"""Take the README's screenshots from the running app, one per tab, on the shipped checkpoint.

    .venv/bin/python docs/screens/take.py [--out docs/screens] [--checkpoint DIR] [--draw-wait S]

Simulates a small VitaSim set with defects, imports it into a fresh data dir, starts the app on
a free port of 127.0.0.1 and walks through the tabs in headless Chromium (Debian's). Before the
first screenshot it checks that the page names the checkpoint the station serves, so a picture of
another model is never taken. Takes a few minutes on two cores; nothing is left running. The
browser test runs it on the ``test`` preset with a short draw wait, so it fails when this script
no longer runs against the app.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "screens"))
    ap.add_argument("--checkpoint", help="checkpoint to serve (default: the shipped one)")
    ap.add_argument(
        "--draw-wait", type=float, default=45.0, help="seconds for software WebGL to draw the 3D view"
    )
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    from playwright.sync_api import expect, sync_playwright

    from app.services import Station, read_clip_for_store
    from app.ui import launch
    from storage.importers import import_dataset
    from tests.app.helpers import free_port, play_recording_as_sensor

    tmp = Path(tempfile.mkdtemp(prefix="vitatouch-screens-"))
    sim = tmp / "sim"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "cli",
            "sim",
            "--out",
            str(sim),
            "--objects",
            "16",
            "--pairs-per-object",
            "2",
            "--seed",
            "11",
            "--defect-types",
            "scratch,dent",
            "--defect-rate",
            "0.6",
            "--no-baselines",
            "--quiet",
        ],
        check=True,
    )
    station = Station(tmp / "data", checkpoint=args.checkpoint, worker_idle_exit_s=5)
    import_dataset(station.store, "vitaset", str(sim), operator="ana", clip_reader=read_clip_for_store)
    pair = json.loads((sim / "pairs.jsonl").read_text().splitlines()[0])
    port = free_port()
    launch(station, port=port, block=False)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=shutil.which("chromium") or "/usr/bin/chromium", args=["--no-sandbox"]
            )
            page = browser.new_page(viewport={"width": 1400, "height": 1800})
            page.goto(f"http://127.0.0.1:{port}/", timeout=60_000)
            page.locator("#rgb-input input[type=file]").set_input_files(str(sim / pair["rgb"]))
            page.locator("#tactile-input input[type=file]").set_input_files(str(sim / pair["tactile"]))
            page.locator("#background-input input[type=file]").set_input_files(
                str(sim / pair["tactile_background"])
            )
            page.wait_for_timeout(1500)
            page.click("#inspect-btn")
            expect(page.locator("#inspect-status")).to_contain_text("stored", timeout=180_000)
            for n, task in enumerate(["hardness", "roughness", "material", "defect"], 1):
                page.click(f"#quick-{task}")
                expect(page.locator("#chat .bot")).to_have_count(n, timeout=180_000)
                page.wait_for_timeout(1000)
            # Every answer's badge names the checkpoint it came from: the pictures show this one.
            expect(page.locator("#chat")).to_contain_text(station.engine.revision, timeout=10_000)
            page.wait_for_timeout(args.draw_wait * 1000)  # software WebGL draws the 3D view slowly
            page.screenshot(path=str(out / "inspect.png"), full_page=True)

            page.get_by_role("tab", name="Review").click()
            page.get_by_role("button", name="Show samples").click()
            page.wait_for_timeout(4000)
            page.click("#review-next")
            page.wait_for_timeout(2500)
            page.screenshot(path=str(out / "review.png"), full_page=True)

            page.get_by_role("tab", name="Labels").click()
            page.get_by_label("Class name").fill("Crack")
            page.get_by_label("Description").fill("a hairline fissure")
            page.click("#class-btn")
            expect(page.locator("#label-status")).to_contain_text("added", timeout=60_000)
            page.click("#audit-btn")
            page.wait_for_timeout(2500)
            page.screenshot(path=str(out / "labels.png"), full_page=True)

            page.get_by_role("tab", name="Adapt").click()
            page.locator("#adapt-set input").fill("defect")
            page.locator("#adapt-set input").press("Enter")
            page.wait_for_timeout(3000)
            page.screenshot(path=str(out / "adapt.png"), full_page=True)

            page.get_by_role("tab", name="Data").click()
            page.wait_for_timeout(1500)
            page.screenshot(path=str(out / "data.png"), full_page=True)

            # The sensor panel: the tests' real GelSight presses played as a sensor.
            page.get_by_role("tab", name="Inspect").click()
            # A path relative to the repository, where the station runs, so the picture shows
            # no folder of this machine.
            os.chdir(ROOT)
            play_recording_as_sensor(page, "tests/data/real/taxim_ball_presses")
            page.wait_for_timeout(1500)
            page.screenshot(path=str(out / "sensor.png"), full_page=True)
            page.get_by_label("Live depth preview").uncheck()
            browser.close()
    finally:
        import gradio as gr

        gr.close_all()
        station.close()
        shutil.rmtree(tmp, ignore_errors=True)
    # What the pictures show, for the test that finds them stale when the default is retrained.
    (out / "model.txt").write_text(station.engine.revision + "\n")
    print(f"screenshots of {station.engine.revision} in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
