"""The studies' results files (docs/formats.md): the placement study's ``results.h5`` (arrays
indexed material x a_s x e_s x budget, rewritten whole after every task) and the JSONL
journals of the comparison, tuning and acquisition studies (one record a line, appended as
each finishes). Both are keyed by the study's configuration: the HDF5 file by its ``config``
attribute, each journal record by its ``config`` fingerprint.

The formats know nothing of the studies' configuration classes: the placement study hands
over plain arrays and the configuration's JSON, and rebuilds its own objects from what
:func:`read_placement` returns.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from slicejax.errors import FormatError
from slicejax.io.files import atomic_path

__all__ = ["PLACEMENT_RESULTS", "PLACEMENT_CELLS", "PLACEMENT_TIMING", "PlacementArrays", "write_placement",
           "read_placement", "read_journal", "JsonlJournal"]

PLACEMENT_RESULTS = "results.h5"
PLACEMENT_CELLS = ("err", "se", "n_used", "exhausted", "done")
"""(M, A, E, B) datasets, in the order they are written."""
PLACEMENT_TIMING = {"seconds": "task_seconds", "cpu_seconds": "task_cpu", "compile_seconds": "task_compile"}
"""``timing/NAME`` (A, E, B) datasets and the array each holds."""
_AXES = "err[material, a_s, e_s, budget]: MRE in percent; se: standard error"
_OWN_ATTRS = ("config", "axes", "evaluation_mode")

PlacementArrays = dict[str, np.ndarray]
"""err, se, n_used, exhausted, done, skipped, n0, capacity, task_seconds, task_cpu, task_compile."""


def write_placement(path, arrays: PlacementArrays, *, config_json: str, evaluation_mode: str,
                    a_s, e_s, budgets, materials, attrs: dict) -> None:
    """Write a placement ``results.h5`` atomically: a temporary file in the same folder,
    flushed and synced, then renamed over the old one, so a kill at any moment leaves either
    the old or the new complete file."""
    import h5py

    with atomic_path(Path(path)) as tmp:
        with h5py.File(tmp, "w") as f:
            for name in PLACEMENT_CELLS:
                f.create_dataset(name, data=arrays[name])
            f.create_dataset("skipped", data=arrays["skipped"])
            f.create_dataset("n0", data=arrays["n0"])
            f.create_dataset("capacity", data=arrays["capacity"])
            f.create_dataset("a_s", data=np.asarray(a_s))
            f.create_dataset("e_s", data=np.asarray(e_s))
            f.create_dataset("budgets", data=np.asarray(budgets, np.int64))
            f.create_dataset("materials", data=np.asarray(materials, dtype=object), dtype=h5py.string_dtype())
            g = f.create_group("timing")
            for name, key in PLACEMENT_TIMING.items():
                g.create_dataset(name, data=arrays[key])
            f.attrs["config"] = config_json
            f.attrs["axes"] = _AXES
            f.attrs["evaluation_mode"] = evaluation_mode
            for k, v in attrs.items():
                f.attrs[k] = v


def read_placement(path, error: type[Exception] = FormatError) -> tuple[str, PlacementArrays, dict]:
    """(configuration JSON, arrays, provenance attributes) of a placement ``results.h5``; a
    folder means its ``results.h5``. A file from before ``capacity`` was recorded reads as
    capacity 0 (never built).

    Raises:
        error: the file is missing or not a placement results file (one line).
    """
    import h5py

    path = Path(path)
    if path.is_dir():
        path = path / PLACEMENT_RESULTS
    if not path.is_file():
        raise error(f"{path}: no such file")
    try:
        with h5py.File(path, "r") as f:
            config_json = f.attrs["config"]
            arr = {k: f[k][...] for k in (*PLACEMENT_CELLS, "skipped", "n0")}
            arr["capacity"] = f["capacity"][...] if "capacity" in f else np.zeros(arr["n0"].shape, np.int64)
            for name, key in PLACEMENT_TIMING.items():
                arr[key] = f["timing"][name][...]
            attrs = {k: (v.item() if hasattr(v, "item") else v) for k, v in f.attrs.items() if k not in _OWN_ATTRS}
    except (OSError, KeyError, TypeError, ValueError) as e:
        raise error(f"{path}: not a placement-study results file ({e})") from None
    for k in ("exhausted", "done", "skipped"):
        arr[k] = arr[k].astype(bool)
    return config_json, arr, attrs


def read_journal(path, keep: Callable[[dict], bool] = lambda rec: True) -> list[dict]:
    """The records of a JSONL journal that ``keep`` accepts, in file order (a line cut by a
    kill is dropped: that record is computed again). A missing file holds none."""
    path = Path(path)
    out = []
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if keep(rec):
                out.append(rec)
    return out


class JsonlJournal:
    """A JSONL journal opened for appending: ``put(record)`` writes one line and flushes it,
    so a kill loses at most the line being written. Use as a context manager."""

    def __init__(self, path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = None

    def __enter__(self) -> JsonlJournal:
        cut = False
        if self.path.is_file() and self.path.stat().st_size:
            with open(self.path, "rb") as f:
                f.seek(-1, 2)
                cut = f.read(1) != b"\n"
        self._fh = open(self.path, "a")
        if cut:  # a line cut by a kill: end it, so the next record starts a line of its own
            self._fh.write("\n")
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def put(self, record: dict) -> None:
        self._fh.write(json.dumps(record) + "\n")
        self._fh.flush()

    def put_all(self, records: Iterable[dict]) -> None:
        for r in records:
            self.put(r)

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
