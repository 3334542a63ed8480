"""The app's heightmap module: depth in mm from tactile frames, the 2D plot, the per-session 3D viewer."""

from __future__ import annotations

import csv
import socket
import threading
import time
import urllib.request

import numpy as np
import pytest

from app.heightmap import (
    DepthResult,
    HeightmapViewer,
    depth_figure_png,
    depth_map,
    estimate_background,
    heightmap_mesh,
)
from tests.realdata import TAXIM
from vitatouch.errors import ImageError, VitaTouchError
from vitatouch.sim.writer import SimConfig, sensor_units
from vitatouch.tactile import contact, optics
from vitatouch.tactile.sim_units import default_calibration
from vitatouch.tactile.specs import GELSIGHT_MINI

REAL = TAXIM
SPEC = GELSIGHT_MINI


def _unit_background(k: int) -> np.ndarray:
    """Unit k's background exactly as ``vitatouch sim`` (default seed) writes it."""
    unit = sensor_units(SimConfig())[k]
    return optics.render_background(SPEC, unit, rng=np.random.default_rng([0, 3_000_017, k]))


def _ball_press(k: int, centre=(170.0, 110.0), radius_mm=3.0, depth_mm=0.4) -> tuple[np.ndarray, np.ndarray]:
    """A ball pressed into simulated unit k: (tactile frame, true deformation in mm)."""
    unit = sensor_units(SimConfig())[k]
    surf = contact.sphere_surface(SPEC.shape, centre, radius_mm, SPEC.mm_per_px)
    height = contact.press(surf, SPEC, depth_mm=depth_mm).deformation_mm
    return optics.render_tactile(height, SPEC, unit, rng=np.random.default_rng(11)), height


@pytest.fixture(scope="module")
def press_unit2():
    image, truth = _ball_press(2)
    return image, truth, _unit_background(2)


# --------------------------------------------------------------------------------------------
# depth_map


def test_depth_of_a_rendered_ball_press_is_a_plausible_dent(press_unit2):
    image, truth, bg = press_unit2
    r = depth_map(image, bg)
    assert isinstance(r, DepthResult)
    assert r.height_mm.shape == SPEC.shape and r.height_mm.dtype == np.float32
    assert r.mm_per_px == pytest.approx(SPEC.mm_per_px)
    assert r.note == ""
    assert "unit 2" in r.calibration  # the shipped calibration of that unit was picked
    # Depth within 35 % of the truth; the deepest point is in the dent, near the ball's centre.
    assert r.max_depth_mm == pytest.approx(float(truth.max()), rel=0.35)
    iy, ix = np.unravel_index(np.argmax(r.height_mm), r.height_mm.shape)
    assert np.hypot(ix - 170, iy - 110) < 15
    # Away from the press the gel reads as flat.
    assert abs(float(np.median(r.height_mm[truth == 0]))) < 0.02
    assert np.corrcoef(r.height_mm.ravel(), truth.ravel())[0, 1] > 0.9


def test_a_background_of_another_unit_gives_an_implausible_depth_and_says_so(press_unit2):
    """An operator uploaded unit 3's background for a unit 2 press and read 4.5 mm: deeper than
    any gel takes. The note says what is likely wrong."""
    image, _, _ = press_unit2
    r = depth_map(image, _unit_background(0))
    assert r.max_depth_mm > 2.0
    assert "more than any known gel takes" in r.note and "background" in r.note


def test_missing_background_is_estimated_and_said(press_unit2):
    image, truth, _ = press_unit2
    r = depth_map(image, None)
    assert "no background captured" in r.note
    assert "unit 2" in r.calibration  # the estimated background still identifies the unit
    assert 0.4 * truth.max() < r.max_depth_mm < 1.6 * truth.max()
    iy, ix = np.unravel_index(np.argmax(r.height_mm), r.height_mm.shape)
    assert np.hypot(ix - 170, iy - 110) < 20


def test_estimated_background_is_close_to_the_flat_gel(press_unit2):
    image, _, bg = press_unit2
    from vitatouch.tactile.calibration import remove_markers

    est = estimate_background(image)
    assert est.shape == bg.shape and est.dtype == np.uint8
    assert float(np.abs(est.astype(np.float32) - remove_markers(bg)).mean()) < 6.0


def test_default_calibration_picks_each_simulated_unit():
    for k in range(4):
        assert default_calibration(_unit_background(k)).meta["sim_unit"] == k
    assert default_calibration().shape == SPEC.shape


def test_background_of_another_size_is_resized(press_unit2):
    image, _, bg = press_unit2
    small_bg = bg[::2, ::2]
    r = depth_map(image, small_bg)
    assert "background was resized" in r.note
    assert r.height_mm.shape == SPEC.shape


def test_a_larger_frame_is_brought_to_the_calibration_and_keeps_its_scale(press_unit2):
    image, truth, bg = press_unit2
    big = np.repeat(np.repeat(image, 2, axis=0), 2, axis=1)  # 640x480, half the pixel size
    r = depth_map(big, np.repeat(np.repeat(bg, 2, axis=0), 2, axis=1), mm_per_px=SPEC.mm_per_px / 2)
    assert "resized from 640x480" in r.note
    assert r.height_mm.shape == SPEC.shape
    assert r.mm_per_px == pytest.approx(SPEC.mm_per_px)
    assert r.max_depth_mm == pytest.approx(float(truth.max()), rel=0.4)


def test_flat_frame_gives_no_depth():
    bg = _unit_background(1)
    frame = optics.render_background(SPEC, sensor_units(SimConfig())[1], rng=np.random.default_rng(5))
    r = depth_map(frame, bg)
    assert r.max_depth_mm < 0.02


BAD = [
    (None, "no tactile image"),
    (np.zeros((240, 320), np.uint8), "greyscale"),
    (np.zeros((240, 320, 1), np.uint8), "greyscale"),
    (np.full((240, 320, 3), 128, np.uint8), "greyscale"),
    (np.zeros((240, 320, 5), np.uint8), "must be an RGB image"),
    (np.zeros((4, 4, 3), np.uint8), "only 4x4 px"),
    (np.zeros((2, 240, 320, 3), np.uint8), "must be an RGB image"),
    (np.array([["a"]]), "not an image"),
    (np.full((240, 320, 3), np.nan), "non-finite"),
]


@pytest.mark.parametrize(("tactile", "message"), BAD)
def test_bad_tactile_input_is_one_clear_line(tactile, message, press_unit2):
    with pytest.raises(ImageError, match=message) as info:
        depth_map(tactile, press_unit2[2])
    assert "\n" not in str(info.value)


def test_bad_background_and_scale_are_one_clear_line(press_unit2):
    image, _, bg = press_unit2
    with pytest.raises(ImageError, match="background is greyscale"):
        depth_map(image, bg[..., 0])
    with pytest.raises(VitaTouchError, match="mm per pixel"):
        depth_map(image, bg, mm_per_px=-1.0)
    with pytest.raises(VitaTouchError, match="does not exist"):
        depth_map(image, bg, calibration="/nonexistent/calib.safetensors")


def test_float_and_rgba_frames_are_accepted(press_unit2):
    image, _, bg = press_unit2
    rgba = np.concatenate([image, np.full((*image.shape[:2], 1), 255, np.uint8)], axis=2)
    a = depth_map(rgba, bg.astype(np.float32) / 255.0)
    b = depth_map(image, bg)
    assert np.allclose(a.height_mm, b.height_mm, atol=1e-3)


def test_real_gelsight_press_gives_a_dent_at_the_labelled_circle():
    from vitatouch.imageio import load_rgb
    from vitatouch.tactile.calibration import Circle, fit_calibration

    with open(REAL / "labels.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    bg = load_rgb(REAL / "background_f0.png")
    presses = [
        (
            load_rgb(REAL / r["png"]),
            Circle(float(r["center_x_px"]), float(r["center_y_px"]), float(r["contact_radius_px"])),
        )
        for r in rows[:12]
    ]
    cal = fit_calibration(presses, bg, 2.0, 0.1245, epochs=25)
    test_row = rows[40]
    r = depth_map(load_rgb(REAL / test_row["png"]), bg, calibration=cal)
    assert r.mm_per_px == pytest.approx(0.1245)
    assert 0.1 < r.max_depth_mm < 2.0  # a 2 mm ball, contact radius about 2 mm
    iy, ix = np.unravel_index(np.argmax(r.height_mm), r.height_mm.shape)
    assert np.hypot(ix - float(test_row["center_x_px"]), iy - float(test_row["center_y_px"])) < 6


# --------------------------------------------------------------------------------------------
# 2D plot and mesh


def test_depth_figure_is_an_rgb_image_and_a_png(press_unit2, tmp_path):
    r = depth_map(press_unit2[0], press_unit2[2])
    img = depth_figure_png(r, tmp_path / "depth.png")
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
    assert img.shape[0] > 200 and img.shape[1] > 300
    assert (tmp_path / "depth.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_mesh_is_in_mm_downsampled_and_dented(press_unit2):
    r = depth_map(press_unit2[0], press_unit2[2])
    vertices, faces, colours = heightmap_mesh(r, max_vertices=160 * 120, z_scale=1.0)
    assert len(vertices) == 160 * 120 and colours.shape == (160 * 120, 3)
    assert faces.max() < len(vertices) and faces.shape == (2 * 159 * 119, 3)
    w_mm, h_mm = r.size_mm
    assert np.ptp(vertices[:, 0]) == pytest.approx(w_mm, rel=0.02)
    assert np.ptp(vertices[:, 1]) == pytest.approx(h_mm, rel=0.02)
    assert vertices[:, 2].min() == pytest.approx(-r.max_depth_mm, rel=0.15)  # a dent, below z=0
    # Faces wind counter-clockwise seen from above (+z), so the lit side faces the camera.
    a, b, c = (vertices[faces[:, i], :2] for i in range(3))
    cross = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]
    assert (cross > 0).all()


# --------------------------------------------------------------------------------------------
# 3D viewer


def _port_open(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=1):
            return True
    except OSError:
        return False


def _port(url: str) -> int:
    return int(url.split(":")[2].split("/")[0])


def _scene_as_a_browser_gets_it(url: str, timeout: float = 10.0) -> list[dict]:
    """Connect as viser's web client does and return the messages of the initial scene."""
    import msgspec
    import viser
    import zstandard
    from websockets.sync.client import connect

    messages: list[dict] = []
    with connect(
        url.replace("http://", "ws://").rstrip("/"), subprotocols=[f"viser-v{viser.__version__}"]
    ) as ws:
        end = time.time() + timeout
        while time.time() < end:
            raw = ws.recv(timeout=max(end - time.time(), 0.01))
            n, c = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
            inner = msgspec.msgpack.decode(
                zstandard.ZstdDecompressor().decompress(raw[16 : 16 + c], max_output_size=n)
            )
            messages.extend(inner["messages"])
            if any(m["type"] == "ReplayDoneMessage" for m in messages):
                break
    return messages


def _captions(messages: list[dict]) -> str:
    return " ".join(
        str(m["props"].get("_markdown", "")) for m in messages if m["type"] == "GuiMarkdownMessage"
    )


@pytest.fixture(scope="module")
def two_results():
    im0, _ = _ball_press(0, depth_mm=0.5)
    im3, _ = _ball_press(3, centre=(90.0, 80.0), depth_mm=0.2)
    return depth_map(im0, _unit_background(0)), depth_map(im3, _unit_background(3))


def test_each_session_gets_its_own_server_and_scene(two_results):
    a, b = two_results
    with HeightmapViewer() as viewer:
        url_a = viewer.show("session-a", a, title="sample-A")
        url_b = viewer.show("session-b", b, title="sample-B")
        assert url_a != url_b
        assert viewer.url("session-a") == url_a and viewer.url("session-b") == url_b
        for url in (url_a, url_b):
            assert url.startswith("http://127.0.0.1:")
            with urllib.request.urlopen(url, timeout=10) as resp:
                assert resp.status == 200
                assert b"<html" in resp.read(4096).lower()
        seen_a, seen_b = _scene_as_a_browser_gets_it(url_a), _scene_as_a_browser_gets_it(url_b)
        for seen in (seen_a, seen_b):
            assert any(m["type"] == "GlbMessage" and m["name"] == "/tactile/heightmap" for m in seen)
        assert "sample-A" in _captions(seen_a) and "sample-B" not in _captions(seen_a)
        assert "sample-B" in _captions(seen_b) and "sample-A" not in _captions(seen_b)
        assert f"{a.max_depth_mm:.3f} mm" in _captions(seen_a)

        # Showing a new sample to a session keeps its URL and replaces its scene.
        assert viewer.show("session-a", b, title="sample-A2") == url_a
        assert "sample-A2" in _captions(_scene_as_a_browser_gets_it(url_a))
        ports = [_port(url_a), _port(url_b)]
    assert not any(_port_open(p) for p in ports)  # close() stopped both
    with pytest.raises(VitaTouchError, match="closed"):
        viewer.show("session-a", a)
    viewer.close()  # harmless twice


def test_least_recently_shown_session_is_stopped_beyond_the_cap(two_results):
    a, _ = two_results
    with HeightmapViewer(max_sessions=2) as viewer:
        url_1 = viewer.show("s1", a)
        viewer.show("s2", a)
        viewer.show("s1", a)  # s1 is now the most recent
        viewer.show("s3", a)
        assert viewer.sessions() == ["s1", "s3"]
        with pytest.raises(KeyError):
            viewer.url("s2")
        assert viewer.url("s1") == url_1 and _port_open(_port(url_1))
        viewer.forget("s1")
        assert viewer.sessions() == ["s3"] and not _port_open(_port(url_1))


def test_viewer_is_safe_from_several_threads(two_results):
    a, b = two_results
    errors: list[BaseException] = []
    urls: dict[str, set[str]] = {}
    lock = threading.Lock()

    def work(i: int, viewer: HeightmapViewer) -> None:
        try:
            for j in range(3):
                key = f"s{(i + j) % 4}"
                url = viewer.show(key, a if j % 2 else b, title=key)
                with lock:
                    urls.setdefault(key, set()).add(url)
        except BaseException as exc:  # report failures from the worker to the test
            errors.append(exc)

    with HeightmapViewer(max_sessions=8) as viewer:
        threads = [threading.Thread(target=work, args=(i, viewer)) for i in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
        assert not errors
        assert sorted(viewer.sessions()) == ["s0", "s1", "s2", "s3"]
        assert all(len(u) == 1 for u in urls.values())  # one server per session, never two
        assert len({next(iter(u)) for u in urls.values()}) == 4
        ports = [_port(viewer.url(k)) for k in viewer.sessions()]
    assert not any(_port_open(p) for p in ports)


def test_snapshot_is_one_self_contained_page_per_session(two_results):
    """The page the app serves behind its login: viser's client with the session's scene inside
    (no server of its own needed), different for different samples."""
    a, b = two_results
    with HeightmapViewer() as viewer:
        page_a = viewer.snapshot_html("session-a", a, title="sample-A")
        page_b = viewer.snapshot_html("session-b", b, title="sample-B")
        again = viewer.snapshot_html("session-a", a, title="sample-A")
    for page in (page_a, page_b):
        assert page.lstrip().lower().startswith("<!doctype html") and "</html>" in page[-200:]
    assert page_a != page_b and page_a == again
    with pytest.raises(VitaTouchError, match="closed"):
        viewer.snapshot_html("session-a", a)
