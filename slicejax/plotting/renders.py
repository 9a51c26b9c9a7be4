"""Rendered images side by side, with a caption (the figure ``slicejax render`` writes)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure

__all__ = ["render_figure"]


def render_figure(columns: Sequence[tuple[str, Sequence[np.ndarray]]], *, caption: str | None = None,
                  row_labels: Sequence[str] | None = None, title: str | None = None,
                  dpi: int = 100, min_side: int = 240) -> Figure:
    """Display images in a grid: one column per entry of ``columns``, one row per image.

    Args:
        columns: (heading, [image, ...]) per column; images are (H, W, 3) display values
            in [0, 1] (e.g. :func:`slicejax.render.tonemap` output); every column holds the
            same number of images.
        caption: text under the images (e.g. ΔE2000 and PSNR).
        row_labels: a label per row (e.g. "sphere", "patch at 75 deg").
        title: text above the images.
        dpi: the figure's resolution; the figure is sized so that images show at about
            one image pixel per output pixel.
        min_side: images smaller than this (pixels) are shown enlarged to it.

    Returns:
        The figure.
    """
    if not columns:
        raise ValueError("no images to show")
    n_rows = len(columns[0][1])
    if any(len(imgs) != n_rows for _, imgs in columns):
        raise ValueError("every column must hold the same number of images")
    H, W = np.asarray(columns[0][1][0]).shape[:2]
    # small renderings are shown enlarged (nearest neighbour) so headings and captions fit
    zoom = max(1.0, min_side / max(H, W))
    H, W = H * zoom, W * zoom
    n_cols = len(columns)
    top = 0.35 + (0.3 if title else 0.0)
    bottom = 0.1 + (0.22 * (1 + (caption or "").count("\n")) if caption else 0.0)
    left = 0.35 if row_labels else 0.05
    w_in = n_cols * W / dpi + left + 0.05
    h_in = n_rows * H / dpi + top + bottom
    fig = Figure(figsize=(w_in, h_in), dpi=dpi, facecolor="white")
    for j, (heading, imgs) in enumerate(columns):
        for i, img in enumerate(imgs):
            x0 = (left + j * W / dpi) / w_in
            y0 = (bottom + (n_rows - 1 - i) * H / dpi) / h_in
            ax = fig.add_axes((x0, y0, W / dpi / w_in * 0.985, H / dpi / h_in * 0.985))
            ax.imshow(np.clip(np.asarray(img), 0.0, 1.0), interpolation="nearest")
            ax.set_axis_off()
            if i == 0:
                ax.set_title(heading, fontsize=9)
            if row_labels and j == 0:
                ax.text(-0.02, 0.5, row_labels[i], rotation=90, ha="right", va="center", fontsize=9,
                        transform=ax.transAxes)
    if title:
        fig.suptitle(title, fontsize=10, y=1.0 - 0.08 / h_in)
    if caption:
        fig.text(0.5, 0.04 / h_in + 0.0, caption, ha="center", va="bottom", fontsize=8, family="monospace")
    return fig
