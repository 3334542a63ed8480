"""What the app tests share: images to upload, an auth file, a free port."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import numpy as np
from PIL import Image

from app.security import hash_password
from vitatouch.errors import SensorError
from vitatouch.tactile.capture import TactileSource

USERS = {"ana": ("operator", "op-pass"), "eve": ("engineer", "eng-pass")}


def png(path: Path, seed: int, size: tuple[int, int] = (48, 40)) -> str:
    """A random RGB PNG of (width, height), written to ``path``; returns the path as a string."""
    a = np.random.default_rng(seed).integers(0, 255, (size[1], size[0], 3)).astype(np.uint8)
    Image.fromarray(a).save(path)
    return str(path)


def tinted_png(path: Path, seed: int, tint: int) -> str:
    """A random 80x60 RGB PNG with channel ``tint % 3`` lifted (so classes can look apart),
    written to ``path``; returns the path as a string."""
    a = np.random.default_rng(seed).integers(0, 120, (60, 80, 3)).astype(np.uint8)
    a[..., tint % 3] += 120
    Image.fromarray(a).save(path)
    return str(path)


def add_defect_examples(station, folder: Path) -> None:
    """What a station holds before a shift: Normal and Scratch examples of the ``defect`` label
    set, on three parts each (``Normal-0`` ... ``Scratch-2``), labelled by ana; the images are
    written into ``folder``."""
    station.store.create_label_set("defect", ["Normal", "Scratch"], exist_ok=True)
    for i, cls in enumerate(["Normal"] * 3 + ["Scratch"] * 3):
        station.store.add_labelled_sample(
            rgb=Path(tinted_png(folder / f"r{i}.png", i, i // 3)).read_bytes(),
            tactile=Path(tinted_png(folder / f"t{i}.png", 10 + i, i // 3)).read_bytes(),
            part=f"{cls}-{i % 3}",
            labels={"defect": cls},
            operator="ana",
        )


def sim_pair(data: Path, index: int = 0, split: str = "train") -> tuple[str, str, str]:
    """A VitaSim folder's pair (RGB, tactile and background paths): an input the checkpoint
    trained on that folder finds familiar, where :func:`png`'s noise is not."""
    rows = [json.loads(line) for line in (data / "pairs.jsonl").read_text().splitlines() if line.strip()]
    row = [r for r in rows if r["split"] == split][index]
    return str(data / row["rgb"]), str(data / row["tactile"]), str(data / row["tactile_background"])


def write_users(path: Path) -> Path:
    """An auth file with an operator (ana) and an engineer (eve); passwords in :data:`USERS`."""
    users = [
        {"name": name, "role": role, "password_hash": hash_password(pw, iterations=1000)}
        for name, (role, pw) in USERS.items()
    ]
    path.write_text(json.dumps({"users": users}))
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def handler(demo, name: str):
    """The app's handler function called ``name``, to call as the page would (a plain function)."""
    fns = [f.fn for f in demo.fns.values() if getattr(f.fn, "__name__", "") == name]
    assert fns, f"no handler {name}"
    return fns[0]


class FlakySensor:
    """A sensor whose cable can be pulled: reads fail and opening fails while it is out."""

    def __init__(self) -> None:
        self.plugged = True
        self.opened = 0
        self.closed = 0
        self.n = 0

    def open(self, source, spec, **_kw) -> TactileSource:
        if not self.plugged:
            raise SensorError(f"cannot open video device {source} (missing, or busy in another program)")
        self.opened += 1

        def grab():
            if not self.plugged:
                raise SensorError(f"reading from {source} failed (unplugged, or stopped streaming)")
            self.n += 1
            frame = np.full((spec.raw_height or 480, spec.raw_width or 640, 3), 100, np.uint8)
            frame[:, :, 0] = self.n % 256  # frames differ, as a live sensor's do
            return frame

        def release():
            self.closed += 1

        return TactileSource(grab, release, spec, f"video device {source} (Flaky)")


def tiny_adapter(
    station,
    name: str,
    seed: int = 0,
    metrics: dict | None = None,
    temperature: float = 1.0,
    task: str = "defect",
    classes: tuple[str, ...] = ("Normal", "Scratch"),
) -> int:
    """A PEFT adapter for the defect task, as stage 3 writes one (random LoRA weights), in the
    station's adapters folder and registered in its store (with ``metrics``, what its run
    measured on held-out parts; a small ``temperature`` makes its answers decided); returns the
    adapter's id."""
    import copy

    import torch
    from peft import LoraConfig, get_peft_model

    from vitatouch.checkpoint import folder_sha256

    folder = station.data_dir / "adapters" / name
    torch.manual_seed(seed)
    peft_model = get_peft_model(
        copy.deepcopy(station.engine._base_llm),
        LoraConfig(r=2, lora_alpha=4, target_modules=["q_proj", "v_proj"], init_lora_weights=False),
    )
    peft_model.save_pretrained(folder)
    (folder / "vitatouch_task.json").write_text(
        json.dumps({"task": task, "classes": list(classes), "temperature": temperature})
    )
    return station.store.register_adapter(
        name=name,
        base_model=station.base_model,
        path=f"adapters/{name}",
        sha256=folder_sha256(folder),
        metrics=metrics,
    )


def run_adapter(station, name: str, like: int, *, before: dict, after: dict) -> int:
    """An adapter as a finished run registers it (the run measured ``before`` without it and
    ``after`` with it), sharing the weights folder of adapter ``like``; returns its id."""
    station.store.create_label_set("defect", ["Normal", "Scratch"], exist_ok=True)
    sample = station.start("ana", png(station.data_dir.parent / f"{name}-rgb.png", 1), None).sample_id
    station.set_label("ana", sample, "defect", "Normal")
    run = station.store.create_run(
        "defect", base_model=station.base_model, samples=[(sample, "train")], hyperparameters={}
    )
    station.store.update_run(run, status="running", metrics_before=before)
    like_view = station.store.get_adapter(like)
    return station.store.complete_run(
        run, name=name, path=like_view.path, sha256=like_view.sha256, metrics_after=after
    )


def play_recording_as_sensor(page, recording: str) -> None:
    """In the browser, open the Inspect tab's sensor panel, play ``recording`` (a folder of
    frames) as the sensor, capture its background and a press, and turn the live depth on."""
    from playwright.sync_api import expect

    page.locator("#sensor-panel").get_by_text("Tactile sensor", exact=True).click()
    expect(page.locator("#sensor-device input")).to_be_visible(timeout=60_000)
    page.locator("#sensor-device input").fill(recording)
    page.locator("#sensor-device input").press("Enter")
    page.click("#sensor-connect")
    expect(page.locator("#sensor-status")).to_contain_text("Connected", timeout=60_000)
    page.click("#sensor-bg")
    expect(page.locator("#sensor-status")).to_contain_text("Background captured", timeout=60_000)
    page.click("#sensor-press")
    expect(page.locator("#sensor-status")).to_contain_text("Press captured", timeout=60_000)
    page.get_by_label("Live depth preview").check()
    expect(page.locator("#sensor-status")).to_contain_text("Live:", timeout=60_000)


def open_station_page(p, port: int, chromium: str):
    """Debian's Chromium (playwright ``p``) on the station at ``port``, its page drawn:
    (browser, page). The page is drawn before the first click, and the sensor panel open before
    it is filled: on a loaded machine the panel once stayed shut for the whole 30 s."""
    from playwright.sync_api import expect

    browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
    page = browser.new_page(viewport={"width": 1400, "height": 1400})
    page.goto(f"http://127.0.0.1:{port}/", timeout=60_000)
    expect(page.locator("#inspect-btn")).to_be_visible(timeout=60_000)
    return browser, page
