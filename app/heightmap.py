"""The tactile heightmap for the operator app: depth in millimetres, a 2D plot and a 3D viewer.

Three pieces, each callable without Gradio:

- :func:`depth_map` turns a tactile frame (and the sensor's flat-gel background, if captured) into
  a heightmap in mm, positive where the gel is pressed in, with the reconstruction in
  :mod:`vitatouch.tactile.reconstruct`.
- :func:`depth_figure_png` draws it with a millimetre scale bar (:mod:`vitatouch.tactile.viz`).
- :class:`HeightmapViewer` shows it as a coloured mesh in viser, one scene per browser session.

Without a calibration of the station's own sensor, the depth is read with the shipped
calibration of the nearest simulated GelSight Mini unit (:mod:`vitatouch.tactile.sim_units`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vitatouch.errors import ImageError, VitaTouchError
from vitatouch.tactile.calibration import Calibration, remove_markers
from vitatouch.tactile.difference import estimate_background
from vitatouch.tactile.reconstruct import Reconstructor
from vitatouch.tactile.sim_units import (
    DEFAULT_CALIBRATION_DIR,
    UNIT_MATCH_DISTANCE,
    nearest_calibration,
)
from vitatouch.tactile.specs import SENSORS

#: Contact threshold (colour distance, 0..1) handed to the reconstruction. Its automatic threshold
#: takes the frame's median as the untouched gel; the simulated presses of flat parts and of
#: textures cover most of the frame, where that estimate rejects everything and the map comes out
#: flat. 0.045 is about four times the smoothed noise of a GelSight Mini frame (noise std <= 5/255).
CONTACT_THRESHOLD = 0.045

_MIN_SIDE_PX = 16


# --------------------------------------------------------------------------------------------
# Depth


#: The deepest press any known sensor's gel takes before it bottoms out, mm; a reconstruction
#: beyond half as much again is flagged as implausible (:func:`depth_map`'s note).
GEL_DEPTH_MM = max(s.max_depth_mm for s in SENSORS.values())
PLAUSIBLE_DEPTH_MM = 1.5 * GEL_DEPTH_MM


@dataclass(frozen=True)
class DepthResult:
    """A reconstructed tactile heightmap.

    Attributes:
        height_mm: (H, W) float32, mm, positive where the gel is pressed in.
        mm_per_px: size of one pixel of ``height_mm`` on the gel, mm.
        max_depth_mm: deepest point, mm (0 when nothing is pressed in).
        note: caveats an operator should read (background estimated, frame resized, sensor not
            calibrated); empty when there are none.
        image: (H, W, 3) uint8, the tactile frame the map was made from, at the map's size (what
            the 3D view is coloured with).
        calibration: which calibration was used, in words.
    """

    height_mm: np.ndarray
    mm_per_px: float
    max_depth_mm: float
    note: str
    image: np.ndarray
    calibration: str

    @property
    def size_mm(self) -> tuple[float, float]:
        """(width, height) of the imaged gel area, mm."""
        h, w = self.height_mm.shape
        return (w * self.mm_per_px, h * self.mm_per_px)


def depth_map(
    tactile: np.ndarray | None,
    background: np.ndarray | None,
    *,
    calibration: Calibration | str | os.PathLike | None = None,
    mm_per_px: float | None = None,
    threshold: float | None = CONTACT_THRESHOLD,
) -> DepthResult:
    """The gel's heightmap in mm from a tactile frame.

    Args:
        tactile: the sensor's RGB frame (H, W, 3), uint8 (float in 0..1 or 0..255 is converted;
            an alpha channel is dropped).
        background: the same sensor's frame with nothing pressed, or ``None`` (then estimated from
            the frame itself, approximately; the result's ``note`` says so). Resized to the tactile
            frame when the sizes differ.
        calibration: a :class:`Calibration` or the path of one; default: the shipped calibration of
            the simulated GelSight Mini unit nearest to this background
            (:func:`vitatouch.tactile.sim_units.default_calibration`).
        mm_per_px: pixel size of ``tactile`` on the gel; default: the calibration's (for a frame
            of the calibration's size).
        threshold: contact threshold for the reconstruction (see :data:`CONTACT_THRESHOLD`);
            ``None`` uses the reconstruction's automatic one.

    Returns:
        A :class:`DepthResult` at the calibration's frame size.

    Raises:
        ImageError: a missing, greyscale, tiny or malformed image.
        CalibrationError: a calibration that cannot be read.
        VitaTouchError: a pixel size that is not a positive number.
    """
    image = _as_rgb(tactile, "tactile image")
    notes: list[str] = []
    if mm_per_px is not None and not (math.isfinite(mm_per_px) and mm_per_px > 0):
        raise VitaTouchError(f"mm per pixel must be a positive number, got {mm_per_px}")

    # 1. The flat-gel background: captured, or estimated from the frame.
    if background is None:
        image = _clean_uint8(image)
        bg = estimate_background(image)
        notes.append("no background captured: estimated from the frame, so depths are approximate")
    else:
        bg = _as_rgb(background, "background")
        if bg.shape != image.shape:
            bg = cv2.resize(bg, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_AREA)
            notes.append("the background was resized to the tactile frame")

    # 2. The calibration, and the frame brought to the size it was fitted on.
    cal, cal_name, cal_note = _resolve_calibration(calibration, bg)
    if cal_note:
        notes.append(cal_note)
    h, w = image.shape[:2]
    ch, cw = (int(v) for v in cal.shape)
    px = cal.mm_per_px if mm_per_px is None else mm_per_px * w / cw
    if (h, w) != (ch, cw):
        if abs(h / w - ch / cw) > 0.02 * ch / cw:
            notes.append(
                f"the frame's aspect ({w}x{h}) differs from the calibration's ({cw}x{ch}): "
                "lengths are approximate"
            )
        interp = cv2.INTER_AREA if w > cw else cv2.INTER_LINEAR
        image = cv2.resize(image, (cw, ch), interpolation=interp)
        bg = cv2.resize(bg, (cw, ch), interpolation=interp)
        notes.append(f"the frame was resized from {w}x{h} to the calibration's {cw}x{ch}")
    if px != cal.mm_per_px:
        cal = dataclasses.replace(cal, mm_per_px=float(px))

    # 3. Reconstruct.
    rec = Reconstructor(cal, bg, threshold=threshold)(image)
    height = np.ascontiguousarray(rec.height_mm, dtype=np.float32)
    deepest = max(float(height.max()), 0.0)
    if deepest > PLAUSIBLE_DEPTH_MM:
        # No gel takes this: the usual cause is a background of another unit, or one captured
        # with something on the gel.
        notes.append(
            f"a depth of {deepest:.2f} mm is more than any known gel takes ({GEL_DEPTH_MM:.1f} mm): "
            "is the background this sensor's, captured with nothing pressed?"
        )
    return DepthResult(
        height_mm=height,
        mm_per_px=float(px),
        max_depth_mm=deepest,
        note="; ".join(notes),
        image=image,
        calibration=cal_name,
    )


def _clean_uint8(image: np.ndarray) -> np.ndarray:
    """The frame with its marker dots filled in, as uint8 (to pair with an estimated background)."""
    return np.clip(np.rint(remove_markers(image)), 0, 255).astype(np.uint8)


def _as_rgb(arr: np.ndarray | None, what: str) -> np.ndarray:
    """Check and convert an image array to (H, W, 3) uint8, or raise a one-line ImageError."""
    if arr is None:
        raise ImageError(f"no {what}: capture or upload one first")
    a = np.asarray(arr)
    if a.dtype == object or a.dtype == bool or not np.issubdtype(a.dtype, np.number):
        raise ImageError(f"the {what} is not an image (array of {a.dtype})")
    if a.ndim == 3 and a.shape[2] == 4:
        a = a[..., :3]
    if a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 1):
        raise ImageError(f"the {what} is greyscale; the heightmap needs the sensor's colour image")
    if a.ndim != 3 or a.shape[2] != 3:
        raise ImageError(f"the {what} must be an RGB image (height, width, 3), got shape {a.shape}")
    h, w = a.shape[:2]
    if min(h, w) < _MIN_SIDE_PX:
        raise ImageError(f"the {what} is only {w}x{h} px; at least {_MIN_SIDE_PX} px a side are needed")
    if a.dtype != np.uint8:
        f = a.astype(np.float64)
        if not np.isfinite(f).all():
            raise ImageError(f"the {what} has non-finite pixel values")
        if np.issubdtype(a.dtype, np.floating) and f.max() <= 1.0:
            f = f * 255.0
        a = np.clip(np.rint(f), 0, 255).astype(np.uint8)
    if np.array_equal(a[..., 0], a[..., 1]) and np.array_equal(a[..., 1], a[..., 2]):
        raise ImageError(f"the {what} is greyscale; the heightmap needs the sensor's colour image")
    return np.ascontiguousarray(a)


# --------------------------------------------------------------------------------------------
# The default calibration


def _resolve_calibration(
    calibration: Calibration | str | os.PathLike | None, background: np.ndarray
) -> tuple[Calibration, str, str]:
    """(calibration, its name, a note or '')."""
    if isinstance(calibration, Calibration):
        return calibration, str(calibration.meta.get("name", "given calibration")), ""
    if calibration is not None:
        return Calibration.load(calibration), Path(calibration).name, ""
    cal, distance = nearest_calibration(background, DEFAULT_CALIBRATION_DIR)
    name = f"simulated GelSight Mini unit {cal.meta.get('sim_unit', '?')} (shipped default)"
    note = ""
    if distance > UNIT_MATCH_DISTANCE:
        note = (
            "this sensor is not one the shipped calibration knows: depths are rough; "
            "calibrate it with `vitatouch calibrate`"
        )
    return cal, name, note


# --------------------------------------------------------------------------------------------
# 2D plot


def depth_figure_png(
    result: DepthResult, path: str | os.PathLike | None = None, *, title: str | None = None
) -> np.ndarray:
    """The depth plot with a millimetre scale bar and colour bar, as an RGB image.

    Args:
        result: from :func:`depth_map`.
        path: also write it there as a PNG, if given.
        title: shown above the plot (default: the maximum depth).

    Returns:
        (H, W, 3) uint8, ready for ``gr.Image``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from vitatouch.tactile.viz import depth_figure

    fig = depth_figure(
        result.height_mm, result.mm_per_px, title=title or f"max depth {result.max_depth_mm:.3f} mm"
    )
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    rgb = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    if path is not None:
        fig.savefig(os.fspath(path))
    return rgb


# --------------------------------------------------------------------------------------------
# 3D viewer


def heightmap_mesh(
    result: DepthResult,
    colours: np.ndarray | None = None,
    *,
    max_vertices: int = 160 * 120,
    z_scale: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A triangle mesh of the heightmap: (vertices (V, 3) mm, faces (F, 3), colours (V, 3) uint8).

    x runs right and y up the frame, centred on the frame's middle; z is ``-height * z_scale``, so a
    press is a dent seen from above. The grid is shrunk to at most ``max_vertices`` vertices.
    """
    height = result.height_mm
    h, w = height.shape
    step = max(1.0, math.sqrt(h * w / max_vertices))
    gw, gh = max(int(w / step), 2), max(int(h / step), 2)
    z = cv2.resize(height, (gw, gh), interpolation=cv2.INTER_AREA) if (gw, gh) != (w, h) else height
    rgb = _as_rgb(result.image if colours is None else colours, "colour image")
    rgb = cv2.resize(rgb, (gw, gh), interpolation=cv2.INTER_AREA)
    # Pixel centres of the shrunk grid, in mm on the gel.
    xs = (np.arange(gw) + 0.5) * (w / gw) * result.mm_per_px - w * result.mm_per_px / 2
    ys = h * result.mm_per_px / 2 - (np.arange(gh) + 0.5) * (h / gh) * result.mm_per_px
    xx, yy = np.meshgrid(xs, ys)
    vertices = np.stack([xx, yy, -z * z_scale], axis=-1).reshape(-1, 3).astype(np.float32)
    # Two triangles per grid cell, counter-clockwise seen from +z (the camera above the gel).
    idx = np.arange(gh * gw).reshape(gh, gw)
    v00, v01 = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    v10, v11 = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([v00, v10, v01], 1), np.stack([v01, v10, v11], 1)]).astype(np.uint32)
    return vertices, faces, rgb.reshape(-1, 3)


@dataclass
class _Session:
    server: object  # viser.ViserServer, imported lazily
    lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)
    mesh: object | None = None
    caption: object | None = None
    stopped: bool = False


class HeightmapViewer:
    """A viser viewer of tactile heightmaps, one scene per Gradio session.

    viser gives each browser tab its own ``client.scene``, but it cannot tell which session a tab
    belongs to: the page's URL (query or path) never reaches the server, and ``on_client_connect``
    sees only a numeric client id (viser issue #365: passing URL parameters would take a new
    message type in viser itself). So each session key gets its own small ``ViserServer`` on its
    own port of 127.0.0.1, whose shared scene every tab of that session shows. Servers start on
    first use and the least recently shown are stopped beyond ``max_sessions``; a stopped session
    gets a new server (and URL) when it is shown again. All methods may be called from several
    threads at once.

    Args:
        host: address the servers bind to.
        max_sessions: most servers kept running.
        max_vertices: most mesh vertices (a 320x240 frame becomes 160x120).
        z_scale: vertical exaggeration of the mesh (a 0.3 mm press on a 20 mm frame is hard to see
            at 1:1); the panel in the view states it.
    """

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        max_sessions: int = 8,
        max_vertices: int = 160 * 120,
        z_scale: float = 5.0,
    ) -> None:
        if max_sessions < 1:
            raise ValueError("HeightmapViewer.max_sessions must be at least 1")
        if not z_scale > 0:
            raise ValueError("HeightmapViewer.z_scale must be positive")
        self.host = host
        self.max_sessions = max_sessions
        self.max_vertices = max_vertices
        self.z_scale = z_scale
        self._sessions: OrderedDict[str, _Session] = OrderedDict()
        self._lock = threading.Lock()
        self._closed = False

    # -- public API ------------------------------------------------------------------------

    def show(
        self,
        session_key: str,
        result: DepthResult,
        colours: np.ndarray | None = None,
        *,
        title: str | None = None,
    ) -> str:
        """Show a heightmap to one session's browsers and return that session's viewer URL.

        Args:
            session_key: identifies the browser session (Gradio: ``request.session_hash``).
            result: from :func:`depth_map`.
            colours: RGB image to colour the mesh with (any size); default: ``result.image``.
            title: first line of the caption in the view (e.g. the sample id).
        """
        vertices, faces, rgb = heightmap_mesh(
            result, colours, max_vertices=self.max_vertices, z_scale=self.z_scale
        )
        caption = self._caption(result, title)
        for _ in range(2):  # a second try if another thread evicted the session in between
            session, evicted = self._session(session_key)
            for old in evicted:
                self._stop(old)
            with session.lock:
                if session.stopped:
                    continue
                self._draw(session, vertices, faces, rgb, caption, result)
                return self._url(session)
        raise VitaTouchError("the 3D viewer is too busy; try again")

    def snapshot_html(
        self,
        session_key: str,
        result: DepthResult,
        colours: np.ndarray | None = None,
        *,
        title: str | None = None,
    ) -> str:
        """The session's view as one self-contained HTML page: viser's own client with the scene
        inside, orbitable, needing no server or websocket. The app serves it as a file behind its
        login, so operators on other machines see it too (the live servers listen on 127.0.0.1).
        """
        self.show(session_key, result, colours, title=title)
        with self._lock:
            session = self._sessions.get(session_key)
        if session is None:
            raise VitaTouchError("the 3D viewer is too busy; try again")
        with session.lock:
            if session.stopped:
                raise VitaTouchError("the 3D viewer is too busy; try again")
            return session.server.scene.as_html()

    def url(self, session_key: str) -> str:
        """The viewer URL of a session already shown (for an ``<iframe>``).

        Raises:
            KeyError: the session has not been shown, or was stopped since.
        """
        with self._lock:
            session = self._sessions.get(session_key)
        if session is None:
            raise KeyError(f"no 3D view for session {session_key!r}")
        return self._url(session)

    def sessions(self) -> list[str]:
        """Session keys with a running server, least recently shown first."""
        with self._lock:
            return list(self._sessions)

    def forget(self, session_key: str) -> None:
        """Stop one session's server (e.g. when its browser tab is closed)."""
        with self._lock:
            session = self._sessions.pop(session_key, None)
        if session is not None:
            self._stop(session)

    def close(self) -> None:
        """Stop every server. The viewer cannot be used afterwards; calling it again is harmless."""
        with self._lock:
            self._closed = True
            sessions = list(self._sessions.values())
            self._sessions.clear()
        for session in sessions:
            self._stop(session)

    def __enter__(self) -> HeightmapViewer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------------

    def _session(self, key: str) -> tuple[_Session, list[_Session]]:
        """The session's entry (started if new) and the entries evicted to make room for it."""
        with self._lock:
            if self._closed:
                raise VitaTouchError("the 3D viewer has been closed")
            session = self._sessions.get(key)
            if session is not None:
                self._sessions.move_to_end(key)
                return session, []
            session = _Session(self._start_server())
            self._sessions[key] = session
            evicted = []
            while len(self._sessions) > self.max_sessions:
                evicted.append(self._sessions.popitem(last=False)[1])
            return session, evicted

    def _start_server(self):
        import viser

        # Port 0: the OS picks a free port (viser reports it), so sessions never race for one.
        server = viser.ViserServer(host=self.host, port=0, verbose=False)
        # No share button: it would open a public tunnel to the station.
        server.gui.configure_theme(show_logo=False, show_share_button=False)
        server.scene.set_up_direction("+z")
        return server

    @staticmethod
    def _stop(session: _Session) -> None:
        with session.lock:
            if not session.stopped:
                session.stopped = True
                session.server.stop()

    def _url(self, session: _Session) -> str:
        return f"http://{self.host}:{session.server.get_port()}/"

    def _caption(self, result: DepthResult, title: str | None) -> str:
        w_mm, h_mm = result.size_mm
        lines = [f"**{title}**"] if title else []
        lines.append(
            f"max depth {result.max_depth_mm:.3f} mm · {w_mm:.1f} x {h_mm:.1f} mm"
            f" · depth shown x{self.z_scale:g}"
        )
        if result.note:
            lines.append(f"_{result.note}_")
        return "  \n".join(lines)

    @staticmethod
    def _draw(session: _Session, vertices, faces, rgb, caption: str, result: DepthResult) -> None:
        import trimesh

        server = session.server
        mesh = trimesh.Trimesh(
            vertices=vertices,
            faces=faces,
            vertex_colors=np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1),
            process=False,
        )
        if session.mesh is not None:
            session.mesh.remove()
        # add_mesh_simple takes one colour; per-vertex colours go through trimesh (as GLB).
        session.mesh = server.scene.add_mesh_trimesh("/tactile/heightmap", mesh)
        if session.caption is None:
            session.caption = server.gui.add_markdown(caption)
        else:
            session.caption.content = caption
        w_mm, h_mm = result.size_mm
        span = max(w_mm, h_mm)
        server.initial_camera.look_at = (0.0, 0.0, 0.0)
        server.initial_camera.position = (0.0, -0.9 * span, 0.9 * span)
        server.initial_camera.up = (0.0, 0.0, 1.0)
