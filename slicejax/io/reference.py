"""Reference tabulation of a BRDF on the evaluation grid, cached on disk as HDF5.

Cache files are entries of the ``reference`` namespace of :class:`slicejax.io.cache.Cache`
(``$SLICEJAX_CACHE/reference/``, default ``~/.cache/slicejax``), named by the key parts:

* ``<name>-<fingerprint[:16]>-<grid>.h5``: dataset ``/brdf`` float32
  [theta_i, theta_v, phi_i, phi_v, channel], the source on the grid;
* ``<name>-<fingerprint[:16]>-<grid>-cells<a_s>-<layout>.h5``: the same prepared for the
  grid kernel of placements with azimuthal step a_s (:func:`prepared_reference`; datasets
  ``inv``, ``inv_row``, ``n_ok``, ``n_out`` of :class:`slicejax.reconstruct.CellReference`;
  ``layout`` is :func:`slicejax.reconstruct.prepared_layout_key`, so a code change that moves
  values never meets an old file). Written by ``slicejax simulate`` only: 650 MB per
  material and a_s on the full grid.

Both are written atomically (:meth:`slicejax.io.cache.Cache.writing`), so an interruption
never leaves a partial cache behind, and stored contiguously with 4 KiB-aligned datasets, so
that reading one is a memory map (no copy until the values are used). Older chunked caches
are read, then rewritten contiguously.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import h5py
import numpy as np

import slicejax
from slicejax.brdf import evaluate
from slicejax.grid import FULL_GRID, Grid
from slicejax.io.cache import cache, cache_dir
from slicejax.io.sources import Source

__all__ = ["cache_dir", "tabulate", "reference_grid", "prepared_reference"]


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


def _key(source: Source, grid: Grid, *layout: str) -> tuple[str, ...]:
    """The cache key: source, fingerprint, grid and, for a prepared copy, its kernel layout."""
    return (source.name, source.fingerprint[:16], _grid_tag(grid), *layout)


def _cache_path(source: Source, grid: Grid, *layout: str) -> Path:
    return cache().path("reference", *_key(source, grid, *layout), ext=".h5")


def _write_cache(key: tuple[str, ...], datasets: dict, attrs: dict) -> Path:
    """Write datasets contiguously (4 KiB-aligned, for :func:`_read_cache`'s memory map) as
    the cache entry ``key``, atomically."""
    c = cache()
    with c.writing("reference", *key, ext=".h5") as tmp:
        with h5py.File(tmp, "w", alignment_threshold=4096, alignment_interval=4096) as f:
            for name, data in datasets.items():
                f.create_dataset(name, data=np.asarray(data))
            for k, v in {**attrs, "slicejax_version": slicejax.__version__}.items():
                f.attrs[k] = v
    return c.path("reference", *key, ext=".h5")


def _read_cache(path: Path, names) -> tuple[dict, bool] | None:
    """The datasets of a cache file, memory-mapped where stored contiguously (read-only
    arrays), and whether all were; None when the file is missing or unreadable."""
    if not path.is_file():
        return None
    try:
        out, mapped = {}, True
        with h5py.File(path, "r") as f:
            for name in names:
                ds = f[name]
                off = ds.id.get_offset() if ds.chunks is None and ds.compression is None else None
                if off is None or ds.size == 0:
                    out[name] = ds[...]
                    mapped &= ds.size == 0
                else:
                    out[name] = (ds.dtype, ds.shape, off)
        for name, v in out.items():
            if isinstance(v, tuple):
                out[name] = np.memmap(path, dtype=v[0], mode="r", offset=v[2], shape=v[1])
        return out, mapped
    except (OSError, KeyError, ValueError):  # ValueError: a map past the end of the file
        return None  # unreadable cache: recompute and replace it


def reference_grid(source: Source, grid: Grid = FULL_GRID, progress: bool = True) -> np.ndarray:
    """The source tabulated on the grid (read-only), from the cache when it is there."""
    path = _cache_path(source, grid)
    got = _read_cache(path, ["brdf"])
    if got is not None and got[0]["brdf"].shape == grid.shape:
        data, mapped = got[0]["brdf"], got[1]
        if mapped:
            return data
    else:
        if progress:
            print(f"reference grid for {source.name}: not cached, tabulating {grid.size:,} values",
                  file=sys.stderr)
        data = tabulate(source.brdf, grid, progress=progress)
    _write_cache(_key(source, grid), {"brdf": data},
                 {"source": source.name, "source_path": source.path, "fingerprint": source.fingerprint,
                  "grid": str(grid.to_dict())})
    return _read_cache(path, ["brdf"])[0]["brdf"]


_PREPARED = ("inv", "inv_row", "n_ok", "n_out")


def prepared_reference(source: Source, placement, grid: Grid = FULL_GRID, progress: bool = True):
    """The reference prepared for the grid kernel of this placement
    (:func:`slicejax.pipeline.prepare_reference`), from its own cache when it is there; else
    prepared from :func:`reference_grid` and cached. Saves reading and reordering the
    reference on every ``slicejax simulate``."""
    from slicejax import pipeline
    from slicejax import reconstruct as rec
    from slicejax._jit import device_array

    rg = pipeline.recon_geometry(placement, grid)
    key = rec.prepared_layout_key(rg)
    if key is None:  # no cell layout: the kernel reads the reference as it is
        return pipeline.prepare_reference(placement, reference_grid(source, grid, progress), grid)
    layout = (f"cells{placement.a_s:g}", key)
    got = _read_cache(_cache_path(source, grid, *layout), _PREPARED)
    if got is None:
        prep = pipeline.prepare_reference(placement, reference_grid(source, grid, progress), grid)
        _write_cache(_key(source, grid, *layout), {k: getattr(prep, k) for k in _PREPARED},
                     {"source": source.name, "fingerprint": source.fingerprint,
                      "grid": str(grid.to_dict()), "a_s": placement.a_s, "layout": key})
        return prep
    # an aligned read-only map goes to the CPU device without a copy
    return rec.CellReference(*(device_array(got[0][k]) for k in _PREPARED))
