"""Rendering a touch: the tactile frame (through the sensor's optics) and the camera view.

Both views come from the same object: the tactile frame images a ~20 mm patch at the sensor's
resolution through contact mechanics; the camera sees the whole part at ~0.3 mm/px, where fine
textures blur into a matte or speckled look, glossy finishes throw glare that can wash a defect
out, the gripper can hide the touched spot, and colours vary within every material. So some
properties and defects read from touch, some from vision, and some need both.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from vitatouch.sim.defects import relief
from vitatouch.sim.objects import SimObject, Touch
from vitatouch.sim.surfaces import spectral_noise, texture
from vitatouch.tactile import contact, optics
from vitatouch.tactile.specs import SensorSpec

VIEW_SHAPE = (240, 320)  # camera frame (H, W)

# How strongly each texture shows up as albedo (colour) variation in the camera view.
_ALBEDO = {
    "grain": 0.35,
    "weave": 0.25,
    "porous": 0.3,
    "grit": 0.3,
    "cells": 0.25,
    "fibres": 0.25,
    "beads": 0.1,
    "leather": 0.15,
    "layers": 0.1,
    "brushed": 0.15,
}


def _site_frame(obj: SimObject, touch: Touch) -> tuple[float, tuple[float, float]]:
    """Edge position and defect centre in the touch site's frame (mm)."""
    edge = touch.edge_distance_mm if touch.site == "edge" else np.inf
    centre = (edge - 1.2, 0.0) if touch.site == "edge" else (0.0, 0.0)
    return edge, centre


def _defect_for_site(obj: SimObject):
    d = obj.defect
    if d is not None and d.kind == "burr" and d.location == "edge":
        # A burr at an edge runs along it (the edge is the line x = E in the site frame).
        d = replace(d, angle=np.pi / 2)
    return d


def tactile_surface(obj: SimObject, touch: Touch, spec: SensorSpec) -> np.ndarray:
    """The object's surface (mm, toward the gel) under the sensor; NaN beyond the part's edge."""
    h, w = spec.shape
    p = spec.mm_per_px
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    u, v = (xx - w / 2) * p, (yy - h / 2) * p
    c, s = np.cos(touch.rotation), np.sin(touch.rotation)
    xo = u * c - v * s + touch.offset_mm[0]
    yo = u * s + v * c + touch.offset_mm[1]
    ct, st = np.cos(obj.texture_angle), np.sin(obj.texture_angle)
    xt, yt = xo * ct + yo * st, -xo * st + yo * ct
    trng = np.random.default_rng(obj.texture_seed)
    surf = texture(obj.material.texture, xt, yt, obj.texture_pitch_mm, obj.texture_depth_mm, trng)
    surf = surf + spectral_noise(spec.shape, p, obj.rms_mm, obj.corr_mm, np.random.default_rng(touch.seed))
    if np.isfinite(obj.curvature_mm):
        surf -= yo**2 / (2 * obj.curvature_mm)  # a cylinder whose axis runs along x
    edge, centre = _site_frame(obj, touch)
    d = _defect_for_site(obj)
    if d is not None:
        surf += relief(d, xo, yo, *centre)
    if np.isfinite(edge):
        # A broken (rounded) edge, then nothing: the gel there meets air.
        rho = 0.6
        over = np.clip(xo - (edge - rho), 0, None)
        surf -= rho - np.sqrt(np.clip(rho**2 - np.minimum(over, rho) ** 2, 0, None))
        surf = np.where(xo > edge, np.nan, surf)
    return surf


def render_tactile_frame(
    obj: SimObject, touch: Touch, spec: SensorSpec, unit: optics.Optics
) -> tuple[np.ndarray, contact.Press]:
    """The tactile image of a touch and the press behind it (ground-truth deformation)."""
    surf = tactile_surface(obj, touch, spec)
    pr = contact.press(surf, spec, force_n=touch.force_n, stiffness_ratio=obj.stiffness)
    img = optics.render_tactile(pr.deformation_mm, spec, unit, rng=np.random.default_rng(touch.seed + 7))
    return img, pr


#: Approach speed of the station's press (mm/s), drawn per touch in this range: a robot presses
#: at a steady speed until the force is reached, and the speed differs a little between cells.
PRESS_SPEED_MM_S = (0.4, 0.6)
#: Most frames a press clip keeps (the last ones, ending at the deepest contact).
CLIP_FRAMES = 16


def render_press_clip(
    obj: SimObject, touch: Touch, spec: SensorSpec, unit: optics.Optics, *, max_frames: int = CLIP_FRAMES
) -> tuple[list[np.ndarray], list[float], contact.Press]:
    """The touch as a press: the frames from first contact to the touch's force at the sensor's
    frame rate, the sensor moving in at a steady speed, with the force of each frame.

    The gel and the part compress in series (:mod:`vitatouch.tactile.contact`), so a soft part
    needs a longer approach to reach the same force: its press lasts more frames, and each frame
    deepens the imprint by less, where a hard part's imprint grows a full step a frame. At most
    ``max_frames`` are kept, the last ones. The last frame is the touch's single frame
    (:func:`render_tactile_frame`, the same pixels): single-frame data is unchanged. Returns
    (frames, forces in N, the full press)."""
    last, full = render_tactile_frame(obj, touch, spec, unit)
    surf = tactile_surface(obj, touch, spec)
    speed = float(np.random.default_rng(touch.seed + 13).uniform(*PRESS_SPEED_MM_S))
    step = speed / spec.fps  # mm of approach a frame
    n = min(max(int(np.ceil(full.approach_mm / step)), 1), max_frames)
    frames, forces = [], []
    for k in range(n - 1, 0, -1):  # approaches k steps short of the full one
        pr = contact.press(surf, spec, depth_mm=full.approach_mm - k * step, stiffness_ratio=obj.stiffness)
        rng = np.random.default_rng(touch.seed + 7 + 1000 * k)
        frames.append(optics.render_tactile(pr.deformation_mm, spec, unit, rng=rng))
        forces.append(round(pr.force_n, 3))
    frames.append(last)
    forces.append(round(full.force_n, 3))
    return frames, forces, full


def defect_footprint(
    obj: SimObject, touch: Touch, spec: SensorSpec, unit: optics.Optics, frame: np.ndarray
) -> int:
    """How many pixels of a touch's tactile ``frame`` its part's defect visibly changes.

    The touch is rendered again with the defect taken off the part (the same press, optics and
    noise seed, so the noise cancels), and a pixel counts where the two frames differ, averaged
    over its 3x3 neighbourhood and the three channels, by more than the unit's noise std: a
    change as large as the noise a reader of one frame faces. 0 for a part without a defect,
    and for a defect whose change stays below that everywhere (a shallow dent in a foam that
    gives under the gel). The count is taken on the frame before it is saved as JPEG. It is an
    oracle's measure: a reader of the frame alone, without the clean one, can do at most this.
    """
    if obj.defect is None:
        return 0
    clean, _ = render_tactile_frame(replace(obj, defect=None), touch, spec, unit)
    change = cv2.blur(np.abs(frame.astype(np.float32) - clean.astype(np.float32)).mean(-1), (3, 3))
    return int((change > max(unit.noise_std, 1.0)).sum())


# --------------------------------------------------------------------------------------------
# Camera view


def _bench(kind: int, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    low = spectral_noise(shape, 1.0, 1.0, 60.0, rng)
    if kind == 0:  # grey steel bench
        base = np.array([120, 122, 125]) * rng.uniform(0.7, 1.2)
        img = base * (1 + 0.06 * low[..., None]) + rng.normal(0, 3, (h, w, 3))
    elif kind == 1:  # green cutting mat with a grid
        base = np.array([40, 95, 70]) * rng.uniform(0.7, 1.2)
        img = base * (1 + 0.05 * low[..., None])
        pitch = rng.uniform(25, 45)
        grid = (np.abs((xx % pitch) - pitch / 2) > pitch / 2 - 0.8) | (
            np.abs((yy % pitch) - pitch / 2) > pitch / 2 - 0.8
        )
        img = np.where(grid[..., None], img * 1.5, img)
    elif kind == 2:  # wooden bench
        base = np.array([150, 110, 70]) * rng.uniform(0.7, 1.2)
        grain = np.sin(yy / rng.uniform(3, 8) + 3 * low) * 0.12
        img = base * (1 + grain[..., None])
    else:  # white paper sheet
        base = np.array([225, 225, 220]) * rng.uniform(0.8, 1.05)
        img = base * (1 + 0.03 * low[..., None])
    return img


def _part_sdf(obj: SimObject, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Signed distance (mm) to the part's outline in its own frame; negative inside."""
    a, b = obj.size_mm[0] / 2, obj.size_mm[1] / 2
    if obj.shape == "disc":
        r = min(a, b)
        return np.hypot(x, y) - r
    corner = 4.0 if obj.shape == "plate" else 1.5
    qx = np.abs(x) - (a - corner)
    qy = np.abs(y) - (b - corner)
    return np.hypot(np.clip(qx, 0, None), np.clip(qy, 0, None)) + np.minimum(np.maximum(qx, qy), 0) - corner


def _site_point(obj: SimObject, touch: Touch, rng: np.random.Generator) -> tuple[float, float, float]:
    """Where the touched spot is on the part (mm, part frame) and the outward edge direction."""
    if touch.site == "centre":
        return (float(rng.normal(0, 0.08 * obj.size_mm[0])), float(rng.normal(0, 0.08 * obj.size_mm[1])), 0.0)
    phi = float(rng.uniform(0, 2 * np.pi))
    ux, uy = np.cos(phi), np.sin(phi)
    t = 0.0
    while t < 200:  # march out to the outline
        if _part_sdf(obj, np.array(t * ux), np.array(t * uy)) > -touch.edge_distance_mm:
            break
        t += 0.25
    return t * ux, t * uy, phi


def render_view(obj: SimObject, touch: Touch, shape: tuple[int, int] = VIEW_SHAPE) -> np.ndarray:
    """The camera's RGB view (uint8, H x W x 3) of the part at the moment of the touch."""
    rng = np.random.default_rng(touch.seed + 1)
    h, w = shape
    mat = obj.material
    img = _bench(touch.bench, shape, rng)
    s = touch.view_scale
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    cx = w / 2 + touch.view_offset[0] * w
    cy = h / 2 + touch.view_offset[1] * h
    cr, sr = np.cos(touch.view_rotation), np.sin(touch.view_rotation)
    px, py = (xx - cx) * s, (yy - cy) * s
    x, y = px * cr + py * sr, -px * sr + py * cr  # part frame, mm
    sdf = _part_sdf(obj, x, y)
    alpha = np.clip(0.5 - sdf / s, 0, 1)

    # Surface relief at camera resolution. Textures finer than ~2.5 px cannot be resolved: they
    # only make the surface look matte and speckled.
    ct, st = np.cos(obj.texture_angle), np.sin(obj.texture_angle)
    xt, yt = x * ct + y * st, -x * st + y * ct
    height = np.zeros(shape)
    albedo_mod = np.zeros(shape)
    if mat.texture != "none" and obj.texture_depth_mm > 0:
        if obj.texture_pitch_mm >= 2.5 * s:
            tex = texture(
                mat.texture,
                xt,
                yt,
                obj.texture_pitch_mm,
                obj.texture_depth_mm,
                np.random.default_rng(obj.texture_seed),
            )
            height += tex
            albedo_mod += _ALBEDO.get(mat.texture, 0.08) * tex / obj.texture_depth_mm
        else:
            speck = rng.normal(0, 1, shape)
            albedo_mod += _ALBEDO.get(mat.texture, 0.08) * 0.5 * cv2.GaussianBlur(speck, (0, 0), 0.7)
    albedo_mod += 0.04 * spectral_noise(shape, s, 1.0, rng.uniform(2, 10), rng)
    if np.isfinite(obj.curvature_mm):
        height -= np.clip(y, -obj.curvature_mm * 0.9, obj.curvature_mm * 0.9) ** 2 / (2 * obj.curvature_mm)

    # The defect, drawn where it is on the part; sub-pixel grooves are widened to one pixel with
    # their depth scaled down, so their visibility stays proportionate.
    sx, sy, phi = _site_point(obj, touch, rng)
    d = _defect_for_site(obj)
    defect_map = np.zeros(shape)
    if d is not None:
        inflate = max(1.0, 1.2 * s / max(d.width_mm, 1e-3)) if d.width_mm > 0 else 1.0
        dv = replace(d, width_mm=d.width_mm * inflate, depth_mm=d.depth_mm / inflate)
        # The site frame has its x axis along the outward edge normal (phi).
        cp, sp = np.cos(phi), np.sin(phi)
        lx, ly = (x - sx) * cp + (y - sy) * sp, -(x - sx) * sp + (y - sy) * cp
        # The site point lies edge_distance inside the outline, as in the tactile frame, so the
        # defect sits at the same place on the part in both views.
        _, centre = _site_frame(obj, touch)
        defect_map = relief(dv, lx, ly, *centre)
        height += defect_map
    gy, gx = np.gradient(height, s)
    n = np.stack([-gx, -gy, np.ones_like(gx)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    light = np.array(
        [
            np.cos(touch.light_elevation) * np.cos(touch.light_azimuth),
            np.cos(touch.light_elevation) * np.sin(touch.light_azimuth),
            np.sin(touch.light_elevation),
        ]
    )
    lam = np.clip(n @ light, 0, None)
    colour = np.asarray(obj.colour)
    diffuse = 0.35 if mat.metallic else 1.0
    shade = 0.3 + 0.7 * lam / max(light[2], 0.3)
    part = colour * diffuse * (1 + albedo_mod)[..., None] * shade[..., None]
    if mat.metallic:
        # Metals mirror the room: a smooth environment gradient tinted by the metal.
        env = 0.5 + 0.5 * np.tanh(
            (x * np.cos(touch.light_azimuth) + y * np.sin(touch.light_azimuth)) / (0.5 * obj.size_mm[0])
        )
        part += colour * 0.75 * env[..., None]
    # Visible defects: grooves and holes darken (or catch light on metal), burrs shine.
    if d is not None:
        contrast = float(np.exp(rng.normal(np.log(0.35), 0.8)))
        contrast *= 0.5 if mat.texture in _ALBEDO else 1.0  # busy surfaces mask defects
        sign = 1.0 if (mat.metallic and d.kind == "scratch") or d.kind == "burr" else -1.0
        norm = defect_map / max(np.abs(defect_map).max(), 1e-9)
        part *= (1 + sign * contrast * np.abs(norm))[..., None]
    # Glare: the reflection of the lamp on glossy finishes, strong enough to wash out detail.
    if mat.gloss > 0.05:
        gx0, gy0 = rng.normal(0, 0.25 * obj.size_mm[0]), rng.normal(0, 0.25 * obj.size_mm[1])
        rad = rng.uniform(5, 18) * (1.5 - mat.gloss)
        if np.isfinite(obj.curvature_mm):
            blob = np.exp(-((y - gy0) ** 2) / (2 * (0.3 * rad) ** 2))  # a stripe on a cylinder
        else:
            blob = np.exp(-((x - gx0) ** 2 + (y - gy0) ** 2) / (2 * rad**2))
        tint = colour if mat.metallic else np.array([255.0, 255.0, 255.0])
        part += (touch.glare * mat.gloss * 1.6 * blob)[..., None] * (0.4 * tint + 0.6 * 255)
    if mat.transparency > 0:
        part = (1 - mat.transparency) * part + mat.transparency * img * (colour / 255)
        rim = np.exp(-((sdf / 0.8) ** 2))
        part += 120 * mat.transparency * rim[..., None]
    # Parts cast a soft shadow on the bench away from the light.
    shift = (
        np.array([np.cos(touch.light_azimuth), np.sin(touch.light_azimuth)])
        * 3.0
        / max(np.tan(touch.light_elevation), 0.3)
    )
    shadow = cv2.GaussianBlur(alpha.astype(np.float32), (0, 0), 4)
    m = np.float32([[1, 0, -shift[0]], [0, 1, -shift[1]]])
    shadow = cv2.warpAffine(shadow, m, (w, h), borderValue=0)
    img = img * (1 - 0.45 * shadow[..., None])
    img = img * (1 - alpha[..., None]) + part * alpha[..., None]
    img = _occlude(img, touch, (sx, sy), (cx, cy), s, cr, sr, rng)
    # Camera: exposure, white balance, defocus, noise.
    img = img * touch.exposure * np.asarray(touch.white_balance)
    if touch.blur > 0.3:
        img = cv2.GaussianBlur(img, (0, 0), touch.blur)
    img = img + rng.normal(0, touch.noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _occlude(
    img: np.ndarray,
    touch: Touch,
    site: tuple[float, float],
    centre: tuple[float, float],
    s: float,
    cr: float,
    sr: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Draw what stands between the camera and the part: the gripper holding the sensor, a
    cable, or a gloved hand."""
    if touch.occluder == "none":
        return img
    h, w = img.shape[:2]
    # Site in image pixels (inverse of the part-frame transform).
    sx, sy = site
    px = (sx * cr - sy * sr) / s + centre[0]
    py = (sx * sr + sy * cr) / s + centre[1]
    over = np.zeros((h, w), np.float32)
    colour = np.array([55.0, 55.0, 60.0])
    if touch.occluder == "gripper":
        # The finger carrying the sensor sits on the touched spot and reaches out of the frame.
        ang = rng.uniform(0, 2 * np.pi)
        length, width = rng.uniform(40, 80) / s, rng.uniform(12, 20) / s
        start = (px + rng.normal(0, 4 / s), py + rng.normal(0, 4 / s))
        end = (start[0] + length * np.cos(ang), start[1] + length * np.sin(ang))
        cv2.line(
            over,
            (int(start[0]), int(start[1])),
            (int(end[0]), int(end[1])),
            1.0,
            thickness=max(int(width), 2),
        )
        colour = np.array([70.0, 72.0, 78.0]) * rng.uniform(0.6, 1.3)
    elif touch.occluder == "cable":
        pts = np.array([[rng.uniform(0, w), rng.uniform(0, h)] for _ in range(4)], np.int32)
        cv2.polylines(over, [pts], False, 1.0, thickness=int(rng.uniform(5, 12)))
        colour = np.array([25.0, 25.0, 28.0])
    else:  # glove
        cv2.ellipse(
            over,
            (int(rng.uniform(0, w)), int(rng.uniform(0, h))),
            (int(rng.uniform(30, 70)), int(rng.uniform(20, 45))),
            rng.uniform(0, 180),
            0,
            360,
            1.0,
            -1,
        )
        colour = np.array([60.0, 80.0, 170.0]) * rng.uniform(0.7, 1.2)
    over = cv2.GaussianBlur(over, (0, 0), 1.2)
    shade = 0.8 + 0.2 * np.linspace(0, 1, w)[None, :]
    return img * (1 - over[..., None]) + (colour * shade[..., None]) * over[..., None]
