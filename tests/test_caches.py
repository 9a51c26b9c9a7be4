"""The on-disk caches that make a `slicejax simulate` process start fast: traces kept by
slicejax._jit (export + deserialize), host values (persisted), the prepared reference and
the memory-mapped reference grid. Each is checked against the computation it replaces."""

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from slicejax import _jit, pipeline
from slicejax import reconstruct as rec
from slicejax.grid import Grid
from slicejax.io import reference
from slicejax.io.sources import resolve
from slicejax.slices import Placement

PLACEMENT = Placement(16, 36)
GRID = Grid(4, 6)  # a_s / phi_step = 6: the cell layout applies


@pytest.fixture
def trace_dir(tmp_path, monkeypatch):
    d = tmp_path / "export"
    monkeypatch.setattr(_jit, "export_dir", lambda: d)
    return d


@pytest.fixture(scope="module")
def acquisition():
    return pipeline.simulate(resolve("kurt-purple-satin").brdf, 3000, PLACEMENT)


def _fresh(f: _jit.backend_jit) -> _jit.backend_jit:
    """The same function with nothing in memory: what a new process sees."""
    return _jit.backend_jit(f._fun, f._options, static_argnames=f._static, persist=True)


def test_persisted_trace_gives_the_jitted_result(trace_dir, acquisition):
    rg = pipeline.recon_geometry(PLACEMENT, GRID)
    s = acquisition
    direct = rec.reconstruct_grid_jit._jitted()(rg, s.measured, s.values, "pchip")
    f = _fresh(rec.reconstruct_grid_jit)
    first = f(rg, s.measured, s.values, interp="pchip")  # exports
    files = list(trace_dir.glob("reconstruct_grid-*.pkl"))
    assert len(files) == 1
    second = _fresh(rec.reconstruct_grid_jit)(rg, s.measured, s.values, "pchip")  # deserializes
    np.testing.assert_array_equal(np.asarray(first), np.asarray(direct))
    np.testing.assert_array_equal(np.asarray(second), np.asarray(direct))
    # another static argument is another trace
    _fresh(rec.reconstruct_grid_jit)(rg, s.measured, s.values, "linear")
    assert len(list(trace_dir.glob("reconstruct_grid-*.pkl"))) == 2


def test_persisted_trace_survives_a_damaged_file(trace_dir, acquisition):
    rg = pipeline.recon_geometry(PLACEMENT, GRID)
    s = acquisition
    ref = jnp.ones(GRID.shape)
    want = rec.grid_mre_jit._jitted()(rg, s.measured, s.values, rec.prepare_reference(rg, ref), "linear")
    _fresh(rec.grid_mre_jit)(rg, s.measured, s.values, rec.prepare_reference(rg, ref), "linear")
    (path,) = trace_dir.glob("grid_mre-*.pkl")
    path.write_bytes(b"not a trace")
    got = _fresh(rec.grid_mre_jit)(rg, s.measured, s.values, rec.prepare_reference(rg, ref), "linear")
    for a, b in zip(got, want):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert path.read_bytes() != b"not a trace"  # exported again


def test_non_array_arguments_take_the_fallback(trace_dir):
    f = _jit.backend_jit(lambda x, k: x * k, persist=True, static_argnames=())
    assert float(f(jnp.float32(2.0), 3.0)) == 6.0  # a Python float: not exported
    assert not trace_dir.exists()


def test_persisted_host_value(trace_dir):
    calls = []

    def build():
        calls.append(1)
        return {"a": np.arange(5)}

    a = _jit.persisted("thing", "key-1", build)
    b = _jit.persisted("thing", "key-1", build)
    c = _jit.persisted("thing", "key-2", build)
    assert len(calls) == 2
    np.testing.assert_array_equal(a["a"], b["a"])
    np.testing.assert_array_equal(a["a"], c["a"])


def test_export_cache_off(monkeypatch):
    monkeypatch.setenv("SLICEJAX_EXPORT_CACHE", "0")
    assert _jit.export_dir() is None


def test_device_array_keeps_values_and_dtype():
    x = _jit.device_array(np.arange(6, dtype=np.int64).reshape(2, 3), np.int32)
    assert x.dtype == jnp.int32 and x.shape == (2, 3)
    np.testing.assert_array_equal(np.asarray(x), np.arange(6).reshape(2, 3))
    y = _jit.device_array([0.5, 1.5])
    assert y.dtype == jax.dtypes.canonicalize_dtype(np.float64)
    assert _jit.device_array(x) is x


def test_prepared_reference_cache_matches_preparing_in_memory(tmp_path, monkeypatch, acquisition):
    monkeypatch.setenv("SLICEJAX_CACHE", str(tmp_path))
    src = resolve("kurt-purple-satin")
    s = acquisition
    ref = reference.reference_grid(src, GRID, progress=False)
    assert isinstance(ref, np.memmap) and not ref.flags.writeable  # mapped, read-only
    want = pipeline.grid_mre(PLACEMENT, s.measured, s.values, np.array(ref), GRID)
    first = reference.prepared_reference(src, PLACEMENT, GRID, progress=False)  # prepares, writes
    files = list((tmp_path / "reference").glob("*-cells36-*.h5"))
    assert len(files) == 1
    second = reference.prepared_reference(src, PLACEMENT, GRID, progress=False)  # reads the map
    for p in (first, second):
        assert pipeline.grid_mre(PLACEMENT, s.measured, s.values, p, GRID) == want
    np.testing.assert_array_equal(np.asarray(first.inv), np.asarray(second.inv))


def test_chunked_reference_cache_is_read_then_rewritten_contiguous(tmp_path, monkeypatch):
    monkeypatch.setenv("SLICEJAX_CACHE", str(tmp_path))
    src = resolve("kurt-purple-satin")
    data = reference.tabulate(src.brdf, GRID)
    path = reference._cache_path(src, GRID)
    path.parent.mkdir(parents=True)
    with h5py.File(path, "w") as f:  # the layout older versions wrote
        f.create_dataset("brdf", data=data, chunks=(1, 1) + GRID.shape[2:])
    got = reference.reference_grid(src, GRID, progress=False)
    np.testing.assert_array_equal(got, data)
    with h5py.File(path) as f:
        assert f["brdf"].chunks is None
    assert isinstance(reference.reference_grid(src, GRID, progress=False), np.memmap)
