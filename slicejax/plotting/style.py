"""One visual language for every figure: a colour per method (the same object in every
figure), the smallest font size, log axes with labelled minor ticks, a sequential colour
ramp without its near-white end, and a robust value range that ignores outliers."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from types import MappingProxyType

import matplotlib
import numpy as np
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

__all__ = ["METHOD_COLOURS", "METHOD_STYLE", "MIN_FONT_PT", "UNDER_TEST", "method_colour", "plain_number",
           "series_colours", "ramp", "log_axis", "robust_upper"]

MIN_FONT_PT = 8.0  # no text in a figure is smaller (at 100 % scale)
UNDER_TEST = "slices"  # the method the paper is about: drawn first in the eye, last in z-order

# Okabe-Ito colours (colour-blind safe); the method under test in the strongest one
METHOD_COLOURS: Mapping[str, str] = MappingProxyType({
    "slices": "#D55E00",       # vermillion
    "ref2": "#0072B2",         # blue
    "rbf": "#009E73",          # bluish green
    "barycentric": "#7F7F7F",  # grey
})
_SPARE = ("#CC79A7", "#E69F00", "#56B4E9", "#000000")
# line and bar emphasis: the method under test thicker, on top, with an outline
METHOD_STYLE: Mapping[str, Mapping] = MappingProxyType({
    "under_test": MappingProxyType({"lw": 2.4, "ms": 5, "zorder": 5}),
    "other": MappingProxyType({"lw": 1.3, "ms": 3.5, "zorder": 3}),
})


def method_colour(method: str) -> str:
    """The colour of a method in every figure (an unknown method gets a spare colour,
    stable by name)."""
    if method in METHOD_COLOURS:
        return METHOD_COLOURS[method]
    return _SPARE[sum(map(ord, str(method))) % len(_SPARE)]


def series_colours(methods: Iterable[str], labels: Mapping[str, str] | None = None) -> dict[str, str]:
    """{legend label: colour} of methods (the label of a method is ``labels[method]``)."""
    labels = labels or {}
    return {labels.get(m, m): method_colour(m) for m in methods}


def ramp(i: int, n: int):
    """The i-th of n colours on viridis without its yellow end (unreadable on white)."""
    return matplotlib.colormaps["viridis"](0.85 * i / max(n - 1, 1))


def plain_number(v: float) -> str:
    """A tick or limit as a plain number: 0.2, 30, 2,000."""
    if v >= 1000:
        return f"{v:,.0f}"
    return f"{v:g}"


def log_axis(axis, lo: float, hi: float, length_in: float, min_sep_in: float | None = None) -> None:
    """Log-scale ticks on ``axis`` (ax.xaxis or ax.yaxis) spanning [lo, hi]: every decade
    labelled, and as many of the minor ticks (2..9, or 2, 3, 5, or 2, 5, or 3) labelled too
    as keep neighbouring labels ``min_sep_in`` inches apart on an axis ``length_in`` inches
    long (default 0.55 in across, 0.22 in up) - so a short axis never shows a lone label."""
    lo, hi = float(lo), float(hi)
    decades = max(math.log10(hi / lo), 1e-3) if lo > 0 and hi > lo else 1.0
    inch_per_decade = max(length_in, 0.5) / decades
    if min_sep_in is None:
        min_sep_in = 0.22 if axis.axis_name == "y" else 0.55
    subs: tuple = ()
    for cand in (tuple(range(2, 10)), (2, 3, 5), (2, 5), (3,)):
        marks = (1,) + cand + (10,)
        gap = min(math.log10(b / a) for a, b in zip(marks, marks[1:]))
        if gap * inch_per_decade >= min_sep_in:
            subs = cand
            break
    axis.set_major_locator(LogLocator(base=10.0))
    axis.set_major_formatter(FuncFormatter(lambda v, _: plain_number(v)))
    axis.set_minor_locator(LogLocator(base=10.0, subs=tuple(range(2, 10))))
    if subs:
        def minor(v, _):
            m = v / 10.0 ** math.floor(math.log10(v) + 1e-9)
            return plain_number(v) if round(m) in subs and abs(m - round(m)) < 1e-6 else ""
        axis.set_minor_formatter(FuncFormatter(minor))
    else:
        axis.set_minor_formatter(NullFormatter())


def robust_upper(values, factor: float = 4.0, pct: float = 90.0) -> tuple[float, bool]:
    """An upper axis limit that outliers do not set: the largest finite positive value
    within ``factor`` times the ``pct`` percentile of them (the points above it are the
    outliers). Returns (limit, clipped: whether any value lies above the limit)."""
    v = np.asarray([x for x in np.ravel(values) if np.isfinite(x) and x > 0], float)
    if not len(v):
        return math.nan, False
    p = float(np.percentile(v, pct))
    kept = v[v <= factor * p]
    top = float(kept.max()) if len(kept) else p
    return top, bool(np.any(v > top))
