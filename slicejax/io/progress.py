"""Progress of long steps on stderr, in one format for every command (an edge module: the
core reports progress only through optional callbacks, which the commands connect here).

On a terminal a tqdm bar redraws in place; elsewhere (CI logs, files, pipes) every update
is one line, at most one per `interval` seconds, plus the last. Both read

    fit: 3/8 starts (38 %), 00:12 elapsed, ETA 00:20, best loss 1.234e+01

(done/total, elapsed, ETA, then an optional note). The ETA extrapolates the work done since
the start (a resumed job's earlier units do not count), from the count or from a work
fraction the caller gives when units differ in cost. A job of unknown length shows the
count and the elapsed time; `step` times a job without a count. `quiet=True` prints nothing.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from tqdm import tqdm

__all__ = ["DEFAULT_INTERVAL", "Progress", "progress", "step"]

DEFAULT_INTERVAL = 10.0
"""Seconds between two lines when stderr is not a terminal (a CI log stays readable)."""

_LINE = "{desc}: {n_fmt}/{total_fmt} {unit} ({percentage:.0f} %), {elapsed} elapsed, ETA {eta}{postfix}"
_LINE_OPEN = "{desc}: {n_fmt} {unit}, {elapsed} elapsed{postfix}"
_BAR = "{desc}: {n_fmt}/{total_fmt} {unit} |{bar:20}| {percentage:3.0f} %, {elapsed} elapsed, ETA {eta}{postfix}"


class _Bar(tqdm):
    """tqdm with the ETA of its `Progress` (weighted work, resumed jobs)."""

    def __init__(self, *args, owner: Progress, **kw):
        self.owner = owner  # before tqdm's first draw, which reads format_dict
        super().__init__(*args, **kw)

    @property
    def format_dict(self):
        d = super().format_dict
        d["eta"] = self.owner.eta()
        return d


def _interval(seconds: float | None) -> str:
    return "?" if seconds is None or not math.isfinite(seconds) else tqdm.format_interval(seconds)


class Progress:
    """A running count of `total` units (None: unknown) named `desc`.

    Use as a context manager or call `close`. `update(n)` adds n done, `set(n)` sets the
    count, `note(text)` sets the trailing note, `write(line)` prints a line of its own
    without breaking the bar. `callback` is a `(done, total=None, note=None)` function to
    hand to core code.
    """

    def __init__(self, desc: str, total: int | None = None, *, unit: str = "steps", quiet: bool = False,
                 interval: float | None = None, file=None, tty: bool | None = None, initial: int = 0,
                 initial_work: float | None = None):
        self.desc, self.total, self.unit, self.quiet = desc, total, unit, quiet
        self.n = self.n0 = int(initial)
        self._work = self._work0 = initial_work
        self.file = sys.stderr if file is None else file
        self.tty = bool(getattr(self.file, "isatty", lambda: False)()) if tty is None else tty
        self.interval = DEFAULT_INTERVAL if interval is None else float(interval)
        self._note = ""
        self._t0 = self._last = time.monotonic()
        self._printed: tuple | None = None
        self._closed = False
        self._bar = None
        if not quiet and self.tty:
            self._bar = _Bar(total=total, desc=desc, unit=unit, file=self.file, mininterval=0.5, leave=True,
                             dynamic_ncols=True, initial=self.n, bar_format=_BAR if total is not None else _LINE_OPEN,
                             owner=self)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def fraction(self) -> float | None:
        """Share of the whole job done (the caller's work fraction, else the count's)."""
        if self._work is not None:
            return self._work
        return self.n / self.total if self.total else None

    def eta(self) -> str:
        """Time left, extrapolated from the work done since the start ("?" before any)."""
        frac = self.fraction()
        if frac is None:
            return "?"
        frac0 = self._work0 if self._work is not None and self._work0 is not None else (
            self.n0 / self.total if self.total else 0.0)
        el = time.monotonic() - self._t0
        if frac >= 1.0:
            return _interval(0.0)
        rate = (frac - frac0) / el if el > 0 else 0.0
        return _interval((1.0 - frac) / rate) if rate > 0 else "?"

    def line(self) -> str:
        """The current state in the common format (what a non-terminal update prints)."""
        return tqdm.format_meter(self.n, self.total, time.monotonic() - self._t0, prefix=self.desc,
                                 unit=self.unit, postfix=self._note or None, eta=self.eta(),
                                 bar_format=_LINE if self.total is not None else _LINE_OPEN)

    def _show(self, force: bool = False) -> None:
        if self.quiet:
            return
        if self._bar is not None:
            self._bar.n = self.n
            if self._bar.total != self.total:
                self._bar.total = self.total
            self._bar.set_postfix_str(self._note, refresh=False)
            self._bar.refresh() if force else self._bar.update(0)
            return
        now = time.monotonic()
        state = (self.n, self.total, self._note)
        if (force and state != self._printed) or now - self._last >= self.interval:
            print(self.line(), file=self.file, flush=True)
            self._last, self._printed = now, state

    def update(self, n: int = 1, note: str | None = None) -> None:
        if note is not None:
            self._note = note
        self.set(self.n + n)

    def set(self, done: int, total: int | None = None) -> None:
        self.n = int(done)
        if total is not None:
            self.total = int(total)
        self._show(force=self.total is not None and self.n >= self.total)

    def work(self, fraction: float) -> None:
        self._work = float(fraction)

    def note(self, text: str) -> None:
        self._note = text
        self._show()

    def write(self, text: str) -> None:
        """A line of its own (a per-item result), above the bar on a terminal."""
        if self.quiet:
            return
        if self._bar is not None:
            self._bar.write(text, file=self.file)
        else:
            print(text, file=self.file, flush=True)

    def callback(self, done: int, total: int | None = None, note: str | None = None) -> None:
        if note is not None:
            self._note = note
        self.set(done, total)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._bar.n = self.n
            self._bar.set_postfix_str(self._note, refresh=False)
            self._bar.close()
        else:
            self._show(force=True)


def format_line(desc: str, done: int, total: int, unit: str, elapsed: float, eta: float | None,
                note: str = "") -> str:
    """One line in the common format, for code that routes its progress through its own log
    (the acquisition runner's journal log)."""
    return tqdm.format_meter(done, total, elapsed, prefix=desc, unit=unit, postfix=note or None,
                             eta=_interval(eta), bar_format=_LINE)


def progress(desc: str, total: int | None = None, **kw) -> Progress:
    """A `Progress` (same arguments)."""
    return Progress(desc, total, **kw)


@contextmanager
def step(desc: str, *, quiet: bool = False, file=None) -> Iterator[Callable[[str], None]]:
    """Time one job without a count: "desc ..." when it starts, "desc: done, 00:13 elapsed"
    when it ends. Yields a function that sets a note for the last line."""
    out = sys.stderr if file is None else file
    t0 = time.monotonic()
    note = [""]
    if not quiet:
        print(f"{desc} ...", file=out, flush=True)
    yield lambda text: note.__setitem__(0, text)
    if not quiet:
        el = tqdm.format_interval(time.monotonic() - t0)
        print(f"{desc}: done, {el} elapsed" + (f", {note[0]}" if note[0] else ""), file=out, flush=True)
