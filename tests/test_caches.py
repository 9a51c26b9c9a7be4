"""The on-disk caches that make a `slicejax simulate` process start fast: traces kept by
slicejax.io.compiled (export + deserialize) for slicejax._jit, host values (persisted), the
prepared reference and the memory-mapped reference grid. Each is checked against the
computation it replaces. Also the one cache object they sit behind (slicejax.io.cache) and
the atomic writes (slicejax.io.files)."""

import json
from pathlib import Path

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from slicejax import _jit, pipeline
from slicejax import reconstruct as rec
from slicejax.grid import Grid
from slicejax.io import compiled, reference
from slicejax.io.cache import Cache, cache
from slicejax.io.files import atomic_path, atomic_write
from slicejax.io.sources import resolve
from slicejax.slices import Placement

PLACEMENT = Placement(16, 36)
GRID = Grid(4, 6)  # a_s / phi_step = 6: the cell layout applies


@pytest.fixture
def trace_dir(tmp_path, monkeypatch):
    d = tmp_path / "export"
    monkeypatch.setattr(compiled, "export_dir", lambda: d)
    old = _jit.set_trace_store(compiled.ExportStore())
    yield d
    _jit.set_trace_store(old)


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
    assert compiled.export_dir() is None


def test_no_store_keeps_nothing(tmp_path, monkeypatch):
    """The core alone writes no file: without an installed store, persisted just builds."""
    old = _jit.set_trace_store(None)
    try:
        monkeypatch.setattr(compiled, "export_dir", lambda: tmp_path / "export")
        calls = []
        for _ in range(2):
            _jit.persisted("thing", "k", lambda: calls.append(1))
        f = _jit.backend_jit(lambda x: x + 1, persist=True)
        assert float(f(jnp.float32(1.0))) == 2.0
        assert len(calls) == 2 and not any(tmp_path.iterdir())
    finally:
        _jit.set_trace_store(old)


def test_setup_jax_installs_the_export_store(monkeypatch, tmp_path):
    old = _jit.set_trace_store(None)
    old_dir = jax.config.jax_compilation_cache_dir
    try:
        monkeypatch.setenv("SLICEJAX_JAX_CACHE", str(tmp_path / "jax"))
        compiled.setup_jax()
        assert isinstance(_jit._store, compiled.ExportStore)
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "jax")
        assert compiled.export_dir().parent == tmp_path / "jax" / "slicejax-export"
    finally:
        _jit.set_trace_store(old)
        jax.config.update("jax_compilation_cache_dir", old_dir)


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


def test_cache_keys_name_the_files_they_always_had(tmp_path, monkeypatch):
    """Existing cache entries stay valid: the cache composes the names writers used to."""
    monkeypatch.setenv("SLICEJAX_CACHE", str(tmp_path))
    src = resolve("kurt-purple-satin")
    base = f"{src.name}-{src.fingerprint[:16]}-t4-p6-m{GRID.theta_max:g}"
    assert reference._cache_path(src, GRID) == tmp_path / "reference" / f"{base}.h5"
    assert (reference._cache_path(src, GRID, "cells36", "abc")
            == tmp_path / "reference" / f"{base}-cells36-abc.h5")
    assert cache().path("capacity", "placement_capacity", ext=".json") == tmp_path / "placement_capacity.json"
    monkeypatch.delenv("SLICEJAX_CACHE")
    assert cache().root == Path.home() / ".cache" / "slicejax"


def test_cache_put_get_list_size(tmp_path):
    c = Cache(tmp_path)
    assert c.get("things", "a", "1", ext=".bin") is None
    path = c.put("things", "a", "1", data=b"abc", ext=".bin")
    assert path == tmp_path / "things" / "a-1.bin"
    assert c.get("things", "a", "1", ext=".bin") == b"abc"
    c.put("capacity", "placement_capacity", data=b"{}", ext=".json")
    (tmp_path / "things" / ".a-1.bin.tmp99").write_bytes(b"partial")  # a writer's temporary
    assert [(e.namespace, e.name, e.size) for e in c.list()] == [
        ("capacity", "placement_capacity.json", 2), ("things", "a-1.bin", 3)]
    assert [e.name for e in c.list("things")] == ["a-1.bin"]
    assert c.size() == 5 and c.size("things") == 3 and c.size("none") == 0
    with pytest.raises(ValueError):
        c.path("things")


def test_cache_put_on_a_read_only_cache_is_a_no_op(tmp_path):
    (tmp_path / "file").write_bytes(b"")
    c = Cache(tmp_path / "file")  # its folders cannot be made
    assert c.put("things", "a", data=b"abc") is None
    assert c.get("things", "a") is None


def test_placement_capacity_cache(tmp_path, monkeypatch):
    from slicejax.slices import build_structure
    from slicejax.study.report import placement_capacity

    monkeypatch.setenv("SLICEJAX_CACHE", str(tmp_path))
    assert placement_capacity(PLACEMENT) == build_structure(PLACEMENT).n_samples
    table = json.loads((tmp_path / "placement_capacity.json").read_text())
    key = f"16,36,{PLACEMENT.theta_max:g},{PLACEMENT.min_step:g}"
    assert table == {key: build_structure(PLACEMENT).n_samples}
    table[next(iter(table))] = 7  # read back, not rebuilt
    (tmp_path / "placement_capacity.json").write_text(json.dumps(table))
    assert placement_capacity(PLACEMENT) == 7


def test_atomic_write_replaces_whole_or_not_at_all(tmp_path):
    p = tmp_path / "sub" / "f.txt"
    with atomic_write(p, "w") as f:
        f.write("one")
    assert p.read_text() == "one"
    with pytest.raises(RuntimeError):
        with atomic_write(p, "w") as f:
            f.write("two")
            raise RuntimeError("interrupted")
    assert p.read_text() == "one"
    assert [q.name for q in p.parent.iterdir()] == ["f.txt"]  # no temporary left


def test_atomic_path_for_h5py(tmp_path):
    p = tmp_path / "f.h5"
    with atomic_path(p) as tmp:
        assert tmp.parent == p.parent and not p.exists()
        with h5py.File(tmp, "w") as f:
            f["x"] = np.arange(3)
    with h5py.File(p) as f:
        np.testing.assert_array_equal(f["x"][...], np.arange(3))
    with pytest.raises(KeyError):
        with atomic_path(p) as tmp:
            tmp.write_bytes(b"partial")
            raise KeyError("x")
    assert [q.name for q in tmp_path.iterdir()] == ["f.h5"]


def test_release_compiled_drops_executables_past_the_mapping_limit(monkeypatch):
    counts = compiled._map_count()
    if counts is None:
        pytest.skip("no /proc/self/maps on this system")
    fs = [jax.jit(lambda x, i=i: jnp.sin(x) * i) for i in range(40)]
    for i, f in enumerate(fs):
        f(jnp.ones(7 + i)).block_until_ready()
    before = compiled._map_count()[0]
    assert not compiled.release_compiled(fraction=1.0)  # under the limit: nothing dropped
    monkeypatch.setattr(compiled, "_map_count", lambda: (before, before))
    assert compiled.release_compiled(fraction=0.5)
    monkeypatch.undo()
    after = compiled._map_count()[0]
    assert after < before - 40  # about three mappings per executable came back
    assert float(fs[3](jnp.ones(10))[0]) == pytest.approx(3 * np.sin(1.0))  # compiled again on use
