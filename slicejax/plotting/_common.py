"""Shared helpers of the figure functions.

Figures are built as :class:`matplotlib.figure.Figure` objects directly, never through
pyplot: no global state, no GUI backend, and ``fig.savefig`` renders with Agg whatever
backend the caller has selected (a notebook still displays the returned figure).
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

# colours of the slice types, as in the paper's figures
SLICE_COLOURS = {"axial": "tab:red", "diagonal": "tab:blue", "horizontal": "tab:green",
                 "vertical": "tab:cyan"}
CHANNEL_COLOURS = ("#d62728", "#2ca02c", "#1f77b4")
CHANNEL_NAMES = ("R", "G", "B")
# relative luminance of linear sRGB (the Y row of the sRGB matrix)
_Y = np.array([0.2126729, 0.7151522, 0.0721750])


def new_figure(width_in: float, height_in: float, dpi: int = 100) -> Figure:
    return Figure(figsize=(width_in, height_in), dpi=dpi, layout="constrained")


def scalar(values: np.ndarray, channel) -> np.ndarray:
    """One value per point: a channel (0, 1, 2) or the luminance (None)."""
    v = np.asarray(values, np.float64)
    if channel is None:
        return v @ _Y
    if channel not in (0, 1, 2):
        raise ValueError(f"channel = {channel!r}; expected 0, 1, 2 or None (luminance)")
    return v[..., channel]


def channel_name(channel) -> str:
    return "luminance" if channel is None else f"channel {CHANNEL_NAMES[channel]}"


def log_limits(*arrays, lo_pct: float = 1.0) -> tuple[float, float]:
    """Limits of log10 of the positive values over all arrays (1st percentile to max)."""
    pos = np.concatenate([np.asarray(a, np.float64).ravel() for a in arrays if a is not None])
    pos = pos[np.isfinite(pos) & (pos > 0)]
    if not len(pos):
        return -3.0, 0.0
    lo, hi = np.log10(np.percentile(pos, lo_pct)), np.log10(pos.max())
    return float(lo), float(max(hi, lo + 1e-3))


def log10_safe(x: np.ndarray, floor: float) -> np.ndarray:
    x = np.asarray(x, np.float64)
    return np.log10(np.maximum(x, 10.0**floor))


def relative_error(ref: np.ndarray, rec: np.ndarray) -> np.ndarray:
    """Signed relative error (rec - ref) / ref in percent; NaN where ref <= 0."""
    ref = np.asarray(ref, np.float64)
    rec = np.asarray(rec, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ref > 0, 100.0 * (rec - ref) / ref, np.nan)


def symmetric_limit(x: np.ndarray, pct: float = 99.0) -> float:
    a = np.abs(np.asarray(x, np.float64))
    a = a[np.isfinite(a)]
    return float(np.percentile(a, pct)) if len(a) and np.percentile(a, pct) > 0 else 1.0
