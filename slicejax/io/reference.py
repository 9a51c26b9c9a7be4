"""Reference tabulation of a BRDF on the evaluation grid, cached on disk as HDF5.

Cache files live in ``$SLICEJAX_CACHE`` (default ``~/.cache/slicejax``) under
``reference/<name>-<fingerprint[:16]>-<grid>.h5``, dataset ``/brdf`` float32
[theta_i, theta_v, phi_i, phi_v, channel]. They are written to a temporary file and renamed,
so an interrupted tabulation never leaves a partial cache behind.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import h5py
import numpy as np

import slicejax
from slicejax.brdf import evaluate
from slicejax.grid import FULL_GRID, Grid
from slicejax.io.sources import Source

__all__ = ["cache_dir", "tabulate", "reference_grid"]


def cache_dir() -> Path:
    return Path(os.environ.get("SLICEJAX_CACHE", Path.home() / ".cache" / "slicejax"))


def tabulate(brdf, grid: Grid = FULL_GRID, progress: bool = False) -> np.ndarray:
    """Values of a BRDF on the whole grid, float32 (G, G, N, N, 3), one theta_i slab at a
    time (peak memory: the result plus one slab)."""
    G = len(grid.theta)
    out = np.empty(grid.shape, np.float32)
    t0 = time.perf_counter()
    for gi in range(G):
        out[gi] = evaluate(brdf, grid.dirs_block(gi)).reshape(grid.shape[1:])
        if progress and (gi % 8 == 7 or gi == G - 1):
            el = time.perf_counter() - t0
            print(
                f"  tabulating reference: {gi + 1}/{G} slabs, {el:.1f} s, "
                f"~{el / (gi + 1) * (G - gi - 1):.0f} s left",
                file=sys.stderr,
            )
    return out


def _grid_tag(grid: Grid) -> str:
    return f"t{grid.theta_step:g}-p{grid.phi_step:g}-m{grid.theta_max:g}"


def reference_grid(source: Source, grid: Grid = FULL_GRID, progress: bool = True) -> np.ndarray:
    """The source tabulated on the grid, from the cache when it is there."""
    path = cache_dir() / "reference" / f"{source.name}-{source.fingerprint[:16]}-{_grid_tag(grid)}.h5"
    if path.is_file():
        try:
            with h5py.File(path, "r") as f:
                data = f["brdf"][...]
            if data.shape == grid.shape:
                return data
        except (OSError, KeyError):
            pass  # unreadable cache: recompute and replace it
    if progress:
        print(f"reference grid for {source.name}: not cached, tabulating {grid.size:,} values",
              file=sys.stderr)
    data = tabulate(source.brdf, grid, progress=progress)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    with h5py.File(tmp, "w") as f:
        f.create_dataset("brdf", data=data, chunks=(1, 1) + grid.shape[2:])
        f.attrs["source"] = source.name
        f.attrs["source_path"] = source.path
        f.attrs["fingerprint"] = source.fingerprint
        f.attrs["grid"] = str(grid.to_dict())
        f.attrs["slicejax_version"] = slicejax.__version__
    os.replace(tmp, path)
    return data
