"""Rendered images side by side, with a caption (the figure ``slicejax render`` writes)."""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib
import numpy as np
from matplotlib.figure import Figure

__all__ = ["render_figure", "render_comparison_figure", "sphere_coverage", "on_backdrop"]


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


def sphere_coverage(size: int, supersample: int = 8) -> np.ndarray:
    """(size, size) fraction of each pixel the sphere of :func:`slicejax.render.scene.sphere_surface`
    covers (its silhouette anti-aliased: ``supersample`` x ``supersample`` points a pixel)."""
    n, s = int(size), int(supersample)
    sub = (np.arange(s) + 0.5) / s  # sub-pixel offsets in [0, 1)
    u = (2.0 * (np.arange(n)[:, None] + sub[None, :]) / n - 1.0).ravel()  # (n*s,) pixel-major
    x2 = u[None, :] ** 2
    y2 = u[:, None] ** 2  # y's sign does not matter for a disc
    inside = (x2 + y2 < 1.0).reshape(n, s, n, s)
    return inside.mean(axis=(1, 3))


def on_backdrop(image: np.ndarray, coverage: np.ndarray, background: float = 0.15) -> np.ndarray:
    """An object's display image (H, W, 3) composited over a grey backdrop by its per-pixel
    coverage; edge pixels the renderer did not shade (their centre lies outside) take the
    mean colour of their shaded neighbours."""
    img = np.clip(np.asarray(image, np.float64), 0.0, 1.0)
    cov = np.clip(np.asarray(coverage, np.float64), 0.0, 1.0)
    if img.shape[:2] != cov.shape:
        raise ValueError(f"image {img.shape[:2]} and coverage {cov.shape} differ in size")
    H, W = cov.shape
    centre = _centre_inside(H, W) if H == W else cov > 0.5
    pad_i = np.pad(img * centre[..., None], ((1, 1), (1, 1), (0, 0)))
    pad_m = np.pad(centre.astype(np.float64), 1)
    acc, cnt = np.zeros_like(img), np.zeros((H, W))
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di or dj:
                acc += pad_i[1 + di:1 + di + H, 1 + dj:1 + dj + W]
                cnt += pad_m[1 + di:1 + di + H, 1 + dj:1 + dj + W]
    fill = np.where(cnt[..., None] > 0, acc / np.maximum(cnt, 1)[..., None], background)
    colour = np.where(centre[..., None], img, fill)
    return cov[..., None] * colour + (1.0 - cov[..., None]) * float(background)


def _centre_inside(H: int, W: int) -> np.ndarray:
    """Pixels whose centre lies on the sphere (the ones the renderer shades)."""
    s = (2.0 * np.arange(W) + 1.0) / W - 1.0
    t = (2.0 * np.arange(H) + 1.0) / H - 1.0
    return s[None, :] ** 2 + t[:, None] ** 2 < 1.0


def render_comparison_figure(reference: np.ndarray, tests: Sequence[tuple[str, np.ndarray]],
                             errors: Sequence[np.ndarray], *, coverage: np.ndarray | None = None,
                             background: float = 0.15, error_label: str = "ΔE00 per pixel",
                             colours: Sequence[str] | None = None, caption: str | None = None,
                             title: str | None = None, dpi: int = 100, min_side: int = 240) -> Figure:
    """The reference and each test rendering in the top row (on a grey backdrop,
    anti-aliased by ``coverage``), each test's per-pixel error map below it on one colour
    scale for the whole row (0 to the 99th percentile of the row's errors on the object),
    with the row's colour bar under the reference.

    Args:
        reference: (H, W, 3) display image in [0, 1].
        tests: (heading, (H, W, 3) display image) per method.
        errors: one (H, W) error map per test (e.g. ``Comparison.delta_e``).
        coverage: (H, W) object coverage (:func:`sphere_coverage`); None: the object covers
            the pixels where any error map or image is nonzero.
        background: grey level of the backdrop, display value.
        error_label: the colour bar's label.
        colours: optional heading colour per test (the method colours).
        caption, title, dpi, min_side: as :func:`render_figure`.
    """
    if len(errors) != len(tests):
        raise ValueError("one error map per test rendering")
    ref = np.asarray(reference, np.float64)
    H, W = ref.shape[:2]
    cov = (np.asarray(coverage, np.float64) if coverage is not None
           else (np.asarray(ref).max(axis=-1) > 0).astype(np.float64))
    obj = cov > 0.5  # the pixels the row's colour scale is taken over
    errs = [np.asarray(e, np.float64) for e in errors]
    vals = np.concatenate([e[obj] for e in errs]) if errs and obj.any() else np.zeros(1)
    vmax = float(np.percentile(vals[np.isfinite(vals)], 99)) if np.isfinite(vals).any() else 1.0
    vmax = vmax if vmax > 0 else 1.0
    zoom = max(1.0, min_side / max(H, W))
    Hd, Wd = H * zoom, W * zoom
    n_cols = 1 + len(tests)
    top = 0.4 + (0.3 if title else 0.0)
    bottom = 0.1 + (0.22 * (1 + (caption or "").count("\n")) if caption else 0.0)
    left = 0.35
    w_in = n_cols * Wd / dpi + left + 0.05
    h_in = 2 * Hd / dpi + top + bottom
    fig = Figure(figsize=(w_in, h_in), dpi=dpi, facecolor="white")
    cmap = matplotlib.colormaps["inferno"]

    def axes_at(col, row):
        x0 = (left + col * Wd / dpi) / w_in
        y0 = (bottom + (1 - row) * Hd / dpi) / h_in
        ax = fig.add_axes((x0, y0, Wd / dpi / w_in * 0.985, Hd / dpi / h_in * 0.985))
        ax.set_axis_off()
        return ax

    images = [("Reference", ref)] + list(tests)
    for j, (heading, img) in enumerate(images):
        ax = axes_at(j, 0)
        ax.imshow(on_backdrop(img, cov, background), interpolation="antialiased")
        col = "black" if j == 0 or not colours else colours[j - 1]
        ax.set_title(heading, fontsize=10, color=col, fontweight="bold" if j and colours else "normal")
        if j == 0:
            ax.text(-0.02, 0.5, "rendering", rotation=90, ha="right", va="center", fontsize=9,
                    transform=ax.transAxes)
    norm = matplotlib.colors.Normalize(0.0, vmax)
    im = matplotlib.cm.ScalarMappable(norm, cmap) if errs else None
    for j, e in enumerate(errs):
        ax = axes_at(j + 1, 1)
        # colour-mapped first, then anti-aliased onto the backdrop like the renderings
        rgb = cmap(norm(np.where(np.isfinite(e), e, 0.0)))[..., :3]
        ax.imshow(on_backdrop(rgb, cov, background), interpolation="antialiased")
    ax0 = axes_at(0, 1)
    ax0.text(-0.02, 0.5, "error", rotation=90, ha="right", va="center", fontsize=9, transform=ax0.transAxes)
    if im is not None:
        pos = ax0.get_position()
        cax = fig.add_axes((pos.x0 + pos.width * 0.42, pos.y0 + pos.height * 0.08, pos.width * 0.12,
                            pos.height * 0.84))
        cb = fig.colorbar(im, cax=cax, extend="max")
        cb.set_label(f"{error_label} (row scale)", fontsize=9)
        cb.ax.tick_params(labelsize=8)
    if title:
        fig.suptitle(title, fontsize=10, y=1.0 - 0.08 / h_in)
    if caption:
        fig.text(0.5, 0.04 / h_in, caption, ha="center", va="bottom", fontsize=8, family="monospace")
    return fig
