"""Plots of heightmaps for people: a depth image with a millimetre scale bar and colour bar."""

from __future__ import annotations

import os

import numpy as np


def depth_figure(height_mm: np.ndarray, mm_per_px: float, *, title: str | None = None):
    """A matplotlib Figure of a heightmap, axes in mm, depth colour bar in mm."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    h, w = height_mm.shape
    fig = Figure(figsize=(5.2, 4.0 * h / w + 0.6), dpi=100)
    ax = fig.add_subplot()
    vmax = max(float(np.nanmax(height_mm)), 1e-3)
    im = ax.imshow(height_mm, cmap="magma", vmin=0, vmax=vmax, extent=(0, w * mm_per_px, h * mm_per_px, 0))
    ax.set_xlabel("mm")
    ax.set_ylabel("mm")
    fig.colorbar(im, ax=ax, label="depth (mm)", shrink=0.85)
    # Scale bar: a round length about a fifth of the frame width.
    bar = _round_length(0.2 * w * mm_per_px)
    x0, y0 = 0.05 * w * mm_per_px, 0.92 * h * mm_per_px
    ax.plot([x0, x0 + bar], [y0, y0], color="white", lw=3)
    ax.text(
        x0 + bar / 2,
        y0 - 0.03 * h * mm_per_px,
        f"{bar:g} mm",
        color="white",
        ha="center",
        va="bottom",
        fontsize=9,
    )
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def _round_length(x: float) -> float:
    exp = np.floor(np.log10(x))
    for m in (5, 2, 1):
        if m * 10**exp <= x:
            return float(m * 10**exp)
    return float(10**exp)


def save_depth_png(
    path: str | os.PathLike, height_mm: np.ndarray, mm_per_px: float, title: str | None = None
) -> None:
    """Write :func:`depth_figure` as a PNG."""
    depth_figure(height_mm, mm_per_px, title=title).savefig(os.fspath(path))
