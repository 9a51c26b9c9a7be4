"""2D subspaces (fixed theta_i, theta_v) as images over (phi_i, phi_v), with the slices and
the measured samples drawn on them (the paper's Figs. 2-3), and the whole 4D BRDF as a
mosaic of subspaces. Each figure has up to three panels: reference, reconstruction and
their difference (signed relative error, percent)."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from slicejax.metrics import mre_percent_np as mre_percent
from slicejax.plotting._common import (
    SLICE_COLOURS,
    channel_name,
    log10_safe,
    log_limits,
    new_figure,
    relative_error,
    scalar,
    symmetric_limit,
)
from slicejax.plotting.data import SubspaceImages, SubspaceSamples

__all__ = ["subspace_figure", "mosaic_figure"]


def _panels(reference, reconstruction):
    panels = []
    if reference is not None:
        panels.append(("reference", reference))
    if reconstruction is not None:
        panels.append(("reconstruction", reconstruction))
    if reference is not None and reconstruction is not None:
        panels.append(("difference", None))
    if not panels:
        raise ValueError("nothing to show: give a reference, a reconstruction or both")
    return panels


def _draw_slices(ax, samples: SubspaceSamples, lw: float = 0.6):
    for alpha in samples.axial:  # phi_i = phi_v - alpha (mod 360)
        for off in (-360.0, 0.0, 360.0):
            ax.plot([0, 360], [-alpha + off, 360 - alpha + off], color=SLICE_COLOURS["axial"], lw=lw,
                    alpha=0.7)
    for beta in samples.diagonal:  # phi_i = beta - phi_v (mod 360)
        for off in (0.0, 360.0):
            ax.plot([0, 360], [beta + off, beta + off - 360.0], color=SLICE_COLOURS["diagonal"],
                    lw=lw, alpha=0.7)


def _draw_samples(ax, samples: SubspaceSamples, size: float = 14.0):
    init = samples.initial
    ax.scatter(samples.phi_v[~init], samples.phi_i[~init], s=size * 0.5, c="white", edgecolors="black",
               linewidths=0.3, marker="o", label="adaptive samples", zorder=3)
    ax.scatter(samples.phi_v[init], samples.phi_i[init], s=size, c="yellow", edgecolors="black",
               linewidths=0.5, marker="s", label="intersections", zorder=4)


def subspace_figure(images: SubspaceImages, samples: SubspaceSamples | None = None, *, channel=None,
                    title: str | None = None, width: float = 12.0) -> Figure:
    """One subspace over (phi_i, phi_v): reference, reconstruction, difference.

    Args:
        images: from :func:`slicejax.plotting.subspace_images` (either image may be None).
        samples: from :func:`slicejax.plotting.subspace_samples`; draws the axial (red) and
            diagonal (blue) slices and the measured positions.
        channel: 0, 1, 2 or None (luminance) for the colour scale.
        title: the figure's title (default names the subspace).
        width: figure width in inches.

    Returns:
        The figure. Images are log10 of the value in 1/sr on a shared scale; the difference
        is (reconstruction - reference) / reference in percent.
    """
    panels = _panels(images.reference, images.reconstruction)
    fig = new_figure(width, width / len(panels) * 1.05 + 0.6)
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    phi = images.phi
    step = float(phi[1] - phi[0]) if len(phi) > 1 else 360.0
    ext = (-step / 2, 360 - step / 2, -step / 2, 360 - step / 2)
    ref = None if images.reference is None else scalar(images.reference, channel)
    rec = None if images.reconstruction is None else scalar(images.reconstruction, channel)
    lo, hi = log_limits(ref, rec)
    for ax, (name, _) in zip(axes, panels):
        if name == "difference":
            err = relative_error(ref, rec)
            lim = symmetric_limit(err)
            im = ax.imshow(err, origin="lower", extent=ext, cmap="RdBu_r", vmin=-lim, vmax=lim,
                           interpolation="nearest")
            mre = mre_percent(images.reference, images.reconstruction)
            ax.set_title(f"difference (MRE {mre:.2f} %)")
            fig.colorbar(im, ax=ax, shrink=0.8, label="relative error, %")
        else:
            z = ref if name == "reference" else rec
            im = ax.imshow(log10_safe(z, lo), origin="lower", extent=ext, cmap="magma", vmin=lo, vmax=hi,
                           interpolation="nearest")
            ax.set_title(name)
            fig.colorbar(im, ax=ax, shrink=0.8, label=f"log10 {channel_name(channel)}, 1/sr")
        if samples is not None:
            _draw_slices(ax, samples)
            _draw_samples(ax, samples)
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.set_xticks(range(0, 361, 90))
        ax.set_yticks(range(0, 361, 90))
        ax.set_xlabel(r"$\phi_v$, deg")
        ax.set_ylabel(r"$\phi_i$, deg")
    if samples is not None:
        axes[0].legend(loc="upper right", fontsize=8, framealpha=0.8)
    fig.suptitle(title or rf"subspace $\theta_i$ = {images.theta_i:g}°, $\theta_v$ = {images.theta_v:g}°")
    return fig


def _tile(stack: np.ndarray, gap: int) -> np.ndarray:
    """(ni, nv, P, P) tiles -> one image; theta_i down the rows, theta_v across, phi_i
    upwards inside each tile; NaN gaps between tiles."""
    ni, nv, P, _ = stack.shape
    out = np.full((ni * P + (ni - 1) * gap, nv * P + (nv - 1) * gap), np.nan)
    for i in range(ni):
        for j in range(nv):
            r, c = i * (P + gap), j * (P + gap)
            out[r : r + P, c : c + P] = stack[i, j][::-1]
    return out


def mosaic_figure(thetas_i, thetas_v, phi, reference=None, reconstruction=None, *, channel=None,
                  samples: dict | None = None, title: str | None = None, width: float = 15.0,
                  gap: int | None = None) -> Figure:
    """The 4D BRDF as a mosaic of subspaces: theta_i down the rows, theta_v across the
    columns, each tile an image over (phi_v across, phi_i up).

    Args:
        thetas_i, thetas_v: the tiles' elevations, degrees.
        phi: (P,) azimuths of each tile's axes, degrees.
        reference, reconstruction: (ni, nv, P, P, 3) values in 1/sr (either may be None),
            e.g. from :func:`slicejax.plotting.grid_subspaces`.
        channel: 0, 1, 2 or None (luminance).
        samples: optional {(i, j): SubspaceSamples} drawn on tile (i, j).
        title, width: as :func:`subspace_figure`.
        gap: pixels between tiles (default P / 20).
    """
    panels = _panels(reference, reconstruction)
    thetas_i = np.atleast_1d(np.asarray(thetas_i, float))
    thetas_v = np.atleast_1d(np.asarray(thetas_v, float))
    ni, nv = len(thetas_i), len(thetas_v)
    P = len(phi)
    gap = max(1, P // 20) if gap is None else gap
    step = 360.0 / P
    ref = None if reference is None else scalar(reference, channel)
    rec = None if reconstruction is None else scalar(reconstruction, channel)
    for name, arr in (("reference", ref), ("reconstruction", rec)):
        if arr is not None and arr.shape != (ni, nv, P, P):
            raise ValueError(f"{name} has shape {arr.shape[:4]}, expected ({ni}, {nv}, {P}, {P})")
    lo, hi = log_limits(ref, rec)
    aspect = ni / nv
    fig = new_figure(width, width / len(panels) * aspect * 1.05 + 0.8)
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (name, _) in zip(axes, panels):
        if name == "difference":
            err = relative_error(ref, rec)
            lim = symmetric_limit(err)
            im = ax.imshow(_tile(err, gap), cmap="RdBu_r", vmin=-lim, vmax=lim, interpolation="nearest")
            ax.set_title(f"difference (MRE {mre_percent(reference, reconstruction):.2f} %)")
            fig.colorbar(im, ax=ax, shrink=0.7, label="relative error, %")
        else:
            z = ref if name == "reference" else rec
            im = ax.imshow(_tile(log10_safe(z, lo), gap), cmap="magma", vmin=lo, vmax=hi,
                           interpolation="nearest")
            ax.set_title(name)
            fig.colorbar(im, ax=ax, shrink=0.7, label=f"log10 {channel_name(channel)}, 1/sr")
        if samples:
            for (i, j), s in samples.items():
                x = j * (P + gap) + s.phi_v / step
                y = i * (P + gap) + (P - 1) - s.phi_i / step
                ax.scatter(x, y, s=1.5, c=np.where(s.initial, "yellow", "white").tolist(), linewidths=0,
                           zorder=3)
        ax.set_xticks([j * (P + gap) + (P - 1) / 2 for j in range(nv)], [f"{t:g}" for t in thetas_v])
        ax.set_yticks([i * (P + gap) + (P - 1) / 2 for i in range(ni)], [f"{t:g}" for t in thetas_i])
        ax.set_xlabel(r"$\theta_v$, deg (each tile: $\phi_v$ across)")
        ax.set_ylabel(r"$\theta_i$, deg (each tile: $\phi_i$ up)")
        ax.tick_params(length=0, labelsize=8)
    fig.suptitle(title or "BRDF mosaic of subspaces")
    return fig
