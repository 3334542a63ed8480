"""The tactile half of the command-line contract, run as a real process:

``vitatouch calibrate``, ``vitatouch reconstruct`` and ``vitatouch bench reconstruct``; bad input ends
with exit status 2 and one line on stderr, never a traceback.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import struct
import subprocess
import sys
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.realdata import TAXIM
from vitatouch.imageio import load_rgb, save_rgb
from vitatouch.tactile import contact, optics
from vitatouch.tactile.specs import GELSIGHT_MINI

REPO = Path(__file__).resolve().parents[1]
REAL = TAXIM
SPEC = GELSIGHT_MINI
BALL_MM = 2.5


def vitatouch(*args: str | Path, timeout: float = 120) -> subprocess.CompletedProcess:
    # The benchmark reads its real presses from the tests' own copy, never from beside the clone.
    env = {**os.environ, "VITATOUCH_REAL_DATA": str(REAL.parent)}
    return subprocess.run(
        [sys.executable, "-m", "cli", *map(str, args)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def assert_clean_error(proc: subprocess.CompletedProcess, command: str, *words: str) -> str:
    """Exit status 2, exactly one line on stderr naming the command, no traceback."""
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"vitatouch {command}: error: "), lines[0]
    for word in words:
        assert word in lines[0], (word, lines[0])
    assert proc.stdout == ""
    return lines[0]


def png_header_only(width: int, height: int) -> bytes:
    """A PNG claiming ``width`` x ``height`` RGB pixels that holds almost no data."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + kind
            + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
        )

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\x00" * 64))
        + chunk(b"IEND", b"")
    )


# --------------------------------------------------------------------------------------------
# A rendered sensor unit: ball presses on a grid, its background, one unseen press


class Rendered:
    def __init__(self, root: Path) -> None:
        rng = np.random.default_rng(11)
        self.unit = optics.Optics.random(rng)
        self.presses = root / "presses"
        self.presses.mkdir()
        # The background lives in the presses folder: calibrate must leave it out.
        self.background = self.presses / "background.png"
        save_rgb(self.background, optics.render_background(SPEC, self.unit, rng=rng))
        h, w = SPEC.shape
        self.circles: dict[str, tuple[float, float, float]] = {}
        k = 0
        for fy in (0.25, 0.5, 0.75):
            for fx in (0.2, 0.5, 0.8):
                centre = (fx * w + rng.uniform(-5, 5), fy * h + rng.uniform(-5, 5))
                depth = rng.uniform(0.35, 0.6)
                image, _, r = self.render(centre, depth, rng)
                name = f"press_{k:02d}.png"
                save_rgb(self.presses / name, image)
                self.circles[name] = (*centre, r)
                k += 1
        self.test_centre = (0.42 * w, 0.58 * h)
        image, self.test_height, _ = self.render(self.test_centre, 0.5, rng)
        self.test_image = root / "unseen.png"
        save_rgb(self.test_image, image)

    def render(
        self, centre: tuple[float, float], depth: float, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, float]:
        surf = contact.sphere_surface(SPEC.shape, centre, BALL_MM, SPEC.mm_per_px)
        height = contact.press(surf, SPEC, depth_mm=depth).deformation_mm
        radius_px = np.sqrt(BALL_MM**2 - (BALL_MM - depth) ** 2) / SPEC.mm_per_px
        return optics.render_tactile(height, SPEC, self.unit, rng=rng), height, float(radius_px)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> Rendered:
    return Rendered(tmp_path_factory.mktemp("rendered"))


@pytest.fixture(scope="module")
def calibration(rendered: Rendered, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("calib") / "sub" / "unit.safetensors"
    proc = vitatouch(
        "calibrate",
        "--images",
        rendered.presses,
        "--background",
        rendered.background,
        "--ball-radius-mm",
        BALL_MM,
        "--mm-per-px",
        SPEC.mm_per_px,
        "--out",
        out,
        "--epochs",
        30,
        "--sensor",
        "gelsight_mini",
    )
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["presses"] == 9  # the background in the same folder was not taken as a press
    assert summary["skipped"] == 0
    assert summary["frame"] == [SPEC.width, SPEC.height]
    assert summary["mm_per_px"] == SPEC.mm_per_px
    assert summary["train_l1"] < 0.2
    assert out.is_file()
    return out


def test_calibrate_writes_a_loadable_calibration(calibration: Path) -> None:
    from vitatouch.tactile.calibration import Calibration

    cal = Calibration.load(calibration)
    assert cal.shape == SPEC.shape
    assert cal.mm_per_px == SPEC.mm_per_px
    assert cal.meta["sensor"] == "gelsight_mini"
    assert cal.meta["background"] == "background.png"
    assert cal.meta["presses"] == 9 and cal.meta["epochs"] == 30


def test_reconstruct_writes_heightmap_and_png(rendered: Rendered, calibration: Path, tmp_path: Path) -> None:
    out = tmp_path / "deep" / "height.npy"
    png = tmp_path / "height.png"
    proc = vitatouch(
        "reconstruct",
        "--calib",
        calibration,
        "--background",
        rendered.background,
        "--image",
        rendered.test_image,
        "--out",
        out,
        "--png",
        png,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    summary = json.loads(proc.stdout)
    assert summary["heightmap"] == str(out)
    assert summary["shape"] == [SPEC.height, SPEC.width]

    height = np.load(out, allow_pickle=False)
    assert height.dtype == np.float32
    assert height.shape == load_rgb(rendered.test_image).shape[:2] == SPEC.shape
    truth = rendered.test_height
    assert float(height.max()) == pytest.approx(float(truth.max()), rel=0.25)
    assert summary["max_depth_mm"] == pytest.approx(float(height.max()), abs=1e-3)
    # Positive where pressed in, and the deepest point is where the ball was.
    assert float(height[truth > 0.5 * truth.max()].min()) > 0.1
    iy, ix = np.unravel_index(np.argmax(height), height.shape)
    assert np.hypot(ix - rendered.test_centre[0], iy - rendered.test_centre[1]) < 6
    assert float(np.abs(height[truth == 0]).mean()) < 0.01
    assert not list(out.parent.glob("*.tmp*"))

    with Image.open(png) as plot:
        assert plot.format == "PNG"
        assert plot.width > 200 and plot.height > 150


def test_calibrate_with_manual_circles(rendered: Rendered, tmp_path: Path) -> None:
    # The real labels.csv layout: png, orig_name, center_x_px, center_y_px, contact_radius_px.
    # Only some presses are labelled; the rest are detected.
    labelled = sorted(rendered.circles)[:5]
    labels = tmp_path / "labels.csv"
    with open(labels, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["png", "orig_name", "center_x_px", "center_y_px", "contact_radius_px"])
        for i, name in enumerate(labelled):
            x, y, r = rendered.circles[name]
            writer.writerow([name, f"frame_{i}.jpg", f"{x:.1f}", f"{y:.1f}", f"{r:.0f}"])
    out = tmp_path / "manual.safetensors"
    proc = vitatouch(
        "calibrate",
        "--images",
        rendered.presses,
        "--background",
        rendered.background,
        "--ball-radius-mm",
        BALL_MM,
        "--mm-per-px",
        SPEC.mm_per_px,
        "--out",
        out,
        "--epochs",
        3,
        "--circles",
        labels,
        "--verbose",
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])["presses"] == 9
    used = {}
    for line in proc.stderr.splitlines():
        if ": circle x=" in line:
            name, rest = line.removeprefix("calibrate: ").split(": circle ")
            used[name] = tuple(float(kv.split("=")[1]) for kv in rest.removesuffix(" px").split())
    assert set(used) == set(rendered.circles)
    for name in labelled:
        x, y, r = rendered.circles[name]
        assert used[name] == (round(x, 1), round(y, 1), round(r)), name


def test_calibrate_with_the_real_labels_csv(tmp_path: Path) -> None:
    with open(REAL / "labels.csv", newline="") as f:
        rows = {r["png"]: r for r in csv.DictReader(f)}
    folder = tmp_path / "real"
    folder.mkdir()
    names = sorted(rows)[:6]
    for name in names:
        shutil.copy(REAL / name, folder / name)
    out = tmp_path / "real.safetensors"
    proc = vitatouch(
        "calibrate",
        "--images",
        folder,
        "--background",
        REAL / "background_f0.png",
        "--ball-radius-mm",
        2.0,
        "--mm-per-px",
        0.1245,
        "--out",
        out,
        "--epochs",
        3,
        "--circles",
        REAL / "labels.csv",
        "--verbose",
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["presses"] == 6 and summary["frame"] == [160, 120]
    for name in names:
        r = rows[name]
        expected = (
            f"calibrate: {name}: circle x={float(r['center_x_px']):.1f} "
            f"y={float(r['center_y_px']):.1f} r={float(r['contact_radius_px']):.1f} px"
        )
        assert expected in proc.stderr.splitlines()


# --------------------------------------------------------------------------------------------
# Bad input: exit 2, one line, no traceback


def _file(data: bytes, name: str = "input.png") -> Callable[[Path, Rendered], Path]:
    def make(tmp_path: Path, rendered: Rendered) -> Path:
        (tmp_path / name).write_bytes(data)
        return tmp_path / name

    return make


def _grey(tmp_path: Path, rendered: Rendered) -> Path:
    grey = load_rgb(rendered.test_image).mean(axis=2).astype(np.uint8)
    Image.fromarray(grey, "L").save(tmp_path / "grey.png")
    return tmp_path / "grey.png"


def _smaller(tmp_path: Path, rendered: Rendered) -> Path:
    save_rgb(tmp_path / "small.png", load_rgb(rendered.test_image)[:120, :160])
    return tmp_path / "small.png"


RECONSTRUCT_BAD_IMAGE = [
    ("text-file", _file(b"pressure readings: 1, 2, 3\n" * 10), ["tactile image", "not an image"]),
    ("empty-file", _file(b""), ["tactile image", "empty file"]),
    ("grey-image", _grey, ["single-channel"]),
    ("image-smaller-than-background", _smaller, ["background is 320x240", "160x120"]),
    ("20000x20000", _file(png_header_only(20000, 20000)), ["tactile image", "megapixel"]),
    ("missing-image", lambda tmp_path, rendered: tmp_path / "nowhere.png", ["does not exist"]),
    ("image-is-a-folder", lambda tmp_path, rendered: tmp_path, ["folder"]),
]


@pytest.mark.parametrize(
    ("make", "words"), [c[1:] for c in RECONSTRUCT_BAD_IMAGE], ids=[c[0] for c in RECONSTRUCT_BAD_IMAGE]
)
def test_reconstruct_bad_image(
    rendered: Rendered,
    calibration: Path,
    tmp_path: Path,
    make: Callable[[Path, Rendered], Path],
    words: list[str],
) -> None:
    image = make(tmp_path, rendered)
    out = tmp_path / "h.npy"
    proc = vitatouch(
        "reconstruct",
        "--calib",
        calibration,
        "--background",
        rendered.background,
        "--image",
        image,
        "--out",
        out,
    )
    line = assert_clean_error(proc, "reconstruct", *words)
    if "does not exist" not in words:
        assert str(image) in line or "background is" in line
    assert not out.exists()


def test_reconstruct_missing_or_bad_calibration(rendered: Rendered, tmp_path: Path) -> None:
    out = tmp_path / "h.npy"
    missing = tmp_path / "absent.safetensors"
    assert_clean_error(
        vitatouch(
            "reconstruct",
            "--calib",
            missing,
            "--background",
            rendered.background,
            "--image",
            rendered.test_image,
            "--out",
            out,
        ),
        "reconstruct",
        "does not exist",
        str(missing),
    )
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 2048, dtype=np.uint8).tobytes())
    assert_clean_error(
        vitatouch(
            "reconstruct",
            "--calib",
            junk,
            "--background",
            rendered.background,
            "--image",
            rendered.test_image,
            "--out",
            out,
        ),
        "reconstruct",
        "not a readable calibration",
    )
    assert not out.exists()


def test_reconstruct_background_of_another_size(
    rendered: Rendered, calibration: Path, tmp_path: Path
) -> None:
    small_bg = _smaller(tmp_path, rendered)
    proc = vitatouch(
        "reconstruct",
        "--calib",
        calibration,
        "--background",
        small_bg,
        "--image",
        rendered.test_image,
        "--out",
        tmp_path / "h.npy",
    )
    assert_clean_error(proc, "reconstruct", "background is 160x120", "320x240")


def _calibrate(images: Path, background: Path, out: Path, *extra: str | Path) -> subprocess.CompletedProcess:
    return vitatouch(
        "calibrate",
        "--images",
        images,
        "--background",
        background,
        "--ball-radius-mm",
        BALL_MM,
        "--mm-per-px",
        SPEC.mm_per_px,
        "--out",
        out,
        "--epochs",
        2,
        *extra,
    )


def test_calibrate_images_is_a_file(rendered: Rendered, tmp_path: Path) -> None:
    proc = _calibrate(rendered.test_image, rendered.background, tmp_path / "c.safetensors")
    assert_clean_error(proc, "calibrate", "--images", str(rendered.test_image), "not a folder")


def test_calibrate_empty_images_folder(rendered: Rendered, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no images here")
    proc = _calibrate(empty, rendered.background, tmp_path / "c.safetensors")
    assert_clean_error(proc, "calibrate", "holds no images")
    # A folder holding only the background is just as empty.
    only_bg = tmp_path / "only_bg"
    only_bg.mkdir()
    shutil.copy(rendered.background, only_bg / "bg.png")
    proc = _calibrate(only_bg, only_bg / "bg.png", tmp_path / "c.safetensors")
    assert_clean_error(proc, "calibrate", "holds no images")
    assert not (tmp_path / "c.safetensors").exists()


def test_calibrate_bad_background(rendered: Rendered, tmp_path: Path) -> None:
    grey = _grey(tmp_path, rendered)
    assert_clean_error(
        _calibrate(rendered.presses, grey, tmp_path / "c.safetensors"),
        "calibrate",
        "background",
        "single-channel",
    )
    assert_clean_error(
        _calibrate(rendered.presses, tmp_path / "nope.png", tmp_path / "c.safetensors"),
        "calibrate",
        "does not exist",
    )


def test_calibrate_bad_circles_file(rendered: Rendered, tmp_path: Path) -> None:
    labels = tmp_path / "labels.csv"
    labels.write_text("png,x,y\npress_00.png,1,2\n")
    proc = _calibrate(rendered.presses, rendered.background, tmp_path / "c.safetensors", "--circles", labels)
    assert_clean_error(proc, "calibrate", "--circles", "center_x_px")


def test_calibrate_with_a_background_of_another_size(rendered: Rendered, tmp_path: Path) -> None:
    # Every press disagrees with the background: one error naming both sizes, not a line per
    # press.
    folder = tmp_path / "wrong_size"
    folder.mkdir()
    small = load_rgb(rendered.test_image)[:120, :160]
    for i in range(3):
        save_rgb(folder / f"p{i}.png", small)
    proc = _calibrate(folder, rendered.background, tmp_path / "c.safetensors")
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vitatouch calibrate: error: ")
    assert "160x120" in lines[0] and "background is 320x240" in lines[0]
    assert not (tmp_path / "c.safetensors").exists()


def test_missing_subcommand_arguments_are_usage_errors() -> None:
    proc = vitatouch("reconstruct", "--calib", "x")
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "required" in proc.stderr


# --------------------------------------------------------------------------------------------
# The benchmark


@pytest.mark.slow
def test_bench_reconstruct_quick(tmp_path: Path) -> None:
    out = tmp_path / "figures" / "reconstruct.json"
    proc = vitatouch("bench", "reconstruct", "--quick", "--json", out, timeout=600)
    assert proc.returncode == 0, proc.stderr
    figures = json.loads(out.read_text())
    assert json.loads(proc.stdout) == figures
    assert figures["machine"]["cpu_count"] >= 1
    rec = figures["reconstruct"]
    speed = {entry["sensor"]: entry for entry in rec["speed"]}
    assert set(speed) == {"gelsight_mini", "digit"}
    mini = speed["gelsight_mini"]
    assert mini["frame"] == [320, 240]
    assert mini["fps_one_core"] > 0
    assert mini["median_ms"] > 0 and mini["p90_ms"] >= mini["median_ms"]
    assert mini["frame_budget_ms"] == pytest.approx(40.0)
    synthetic = rec["synthetic_ball"]
    assert synthetic["ball_radius_mm"] == 2.5
    assert synthetic["test_presses"] == 6
    assert 0 < synthetic["height_rmse_mm_median"] < 0.03
    assert synthetic["radius_error_pct_median"] < 5
    real = rec["real_ball"]
    assert real["train_presses"] == 35 and real["test_presses"] == 14
    assert real["centre_error_px_median"] < 4
    assert real["radius_of_curvature_mm_median"] == pytest.approx(2.0, rel=0.2)


def _circles_csv(path: Path, rows: list[tuple[str, str, str, str]]) -> Path:
    path.write_text(
        "png,center_x_px,center_y_px,contact_radius_px\n" + "".join(",".join(r) + "\n" for r in rows)
    )
    return path


@pytest.mark.parametrize(
    ("rows", "words"),
    [
        ([("press_00.png", "100", "80", "0")], "not a circle inside"),
        ([("press_00.png", "100", "80", "nan")], "not a circle inside"),
        ([("press_00.png", "-5", "80", "20")], "not a circle inside"),
        ([("other.png", "100", "80", "20")], "names none of the images"),
    ],
    ids=["zero-radius", "nan-radius", "outside", "no-match"],
)
def test_calibrate_refuses_bad_manual_circles(rendered: Rendered, tmp_path: Path, rows, words: str) -> None:
    csv_path = _circles_csv(tmp_path / "circles.csv", rows)
    out = tmp_path / "c.safetensors"
    proc = _calibrate(rendered.presses, rendered.background, out, "--circles", csv_path)
    assert_clean_error(proc, "calibrate", words)
    assert not out.exists()


def test_calibrate_refuses_zero_epochs(rendered: Rendered, tmp_path: Path) -> None:
    proc = vitatouch(
        "calibrate",
        "--images",
        rendered.presses,
        "--background",
        rendered.background,
        "--ball-radius-mm",
        BALL_MM,
        "--mm-per-px",
        SPEC.mm_per_px,
        "--out",
        tmp_path / "c.safetensors",
        "--epochs",
        0,
    )
    assert_clean_error(proc, "calibrate", "--epochs")


def test_reconstruct_refuses_a_bad_plot_name_before_writing(rendered: Rendered, tmp_path: Path) -> None:
    calib = tmp_path / "c.safetensors"
    assert _calibrate(rendered.presses, rendered.background, calib).returncode == 0
    out = tmp_path / "h.npy"
    proc = vitatouch(
        "reconstruct",
        "--calib",
        calib,
        "--background",
        rendered.background,
        "--image",
        rendered.test_image,
        "--out",
        out,
        "--png",
        tmp_path / "x.xyz",
    )
    assert_clean_error(proc, "reconstruct", "must end in .png")
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["c.safetensors"]
