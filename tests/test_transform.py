"""The value transform (slicejax.transform) in the sampler and the reconstruction: applied
consistently, its offset fixed by the first batch, every grid path equal to the pointwise
reference, and the identity equal to the untransformed method."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_reconstruct_fast import assert_close, grid_dirs, highlight

from slicejax import metrics
from slicejax import reconstruct as R
from slicejax import sampling as S
from slicejax.grid import Grid
from slicejax.slices import Placement, build_structure
from slicejax.transform import TransformSpec, ValueTransform, offset_from

SMALL = Grid(theta_step=10, phi_step=30)
LOG = TransformSpec("log", 1e-3)


def narrow(dirs_deg):
    """A narrow lobe over a dark base: values spanning four decades."""
    d = np.deg2rad(np.asarray(dirs_deg, np.float64))
    ti, pi, tv, pv = d.T
    wi = np.stack([np.sin(ti) * np.cos(pi), np.sin(ti) * np.sin(pi), np.cos(ti)], 1)
    wv = np.stack([np.sin(tv) * np.cos(pv), np.sin(tv) * np.sin(pv), np.cos(tv)], 1)
    c = np.sum(wi * np.array([-1.0, -1.0, 1.0]) * wv, 1)
    return (1e-3 + 50.0 * np.exp(-(1.0 - c) * 300.0))[:, None] * np.array([1.0, 0.5, 0.25])


_RUNS = {}


def run(placement, n, spec, fn=narrow, dtype=jnp.float32):
    """A simulated acquisition; float64 where a grid path is compared with the pointwise
    reference to 1e-10 (tests/conftest.py enables x64)."""
    key = (placement, n, spec, fn, dtype)
    if key not in _RUNS:
        st = build_structure(placement)
        g = S.geometry(st, 0, spec)
        tab = jnp.asarray(fn(st.dirs), dtype)
        s = S.run_jit(S.Sampler(g, jnp.asarray(S.schedule(n, st.n0)), jnp.asarray(n)), tab)
        _RUNS[key] = (st, g, s, tab)
    return _RUNS[key]


def test_offset_is_rel_times_the_channel_maximum_of_the_batch():
    v = jnp.asarray([[1.0, 0.0, 4.0], [3.0, 0.0, 2.0], [100.0, 100.0, 100.0]])
    mask = jnp.asarray([True, True, False])
    np.testing.assert_allclose(offset_from(v, mask, 0.01), [0.03, 0.04, 0.04], rtol=1e-6)  # black channel: max
    np.testing.assert_allclose(offset_from(jnp.zeros((2, 3)), jnp.ones(2, bool), 0.01), [1e-12] * 3)


def test_spec_rejects_unknown_kind_and_bad_rel():
    with pytest.raises(ValueError, match="'sqrt'"):
        TransformSpec("sqrt")
    for rel in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="rel"):
            TransformSpec("log", rel)


def test_log_sampler_decides_as_the_plain_sampler_on_log_values():
    """The transform enters the decisions only through the leave-one-out weights, with the
    offset of the intersections: the plain sampler given log(f + d) decides the same."""
    placement, n = Placement(20, 60), 1500
    st, g, s_log, tab = run(placement, n, LOG)
    d = offset_from(tab, jnp.asarray(st.initial), LOG.rel)
    np.testing.assert_array_equal(np.asarray(s_log.offset), np.asarray(d))
    plain = S.geometry(st)
    s_ref = S.run_jit(S.Sampler(plain, jnp.asarray(S.schedule(n, st.n0)), jnp.asarray(n)), jnp.log(tab + d))
    np.testing.assert_array_equal(np.asarray(s_log.measured), np.asarray(s_ref.measured))
    np.testing.assert_array_equal(np.asarray(s_log.step_of), np.asarray(s_ref.step_of))
    # and it decides differently from the untransformed method on this material
    s_none = S.run_jit(S.Sampler(plain, jnp.asarray(S.schedule(n, st.n0)), jnp.asarray(n)), tab)
    assert (np.asarray(s_none.measured) != np.asarray(s_log.measured)).any()


def test_host_loop_with_transform_replays_simulation():
    """A device that answers only the requests: the offset comes from the first batch alone."""
    placement, n = Placement(20, 60), 1500
    st, g, s_sim, tab = run(placement, n, LOG)
    targets = jnp.asarray(S.schedule(n, st.n0))
    step = jax.jit(S.step)
    state = S.init(g, tab.dtype)  # the simulation's dtype: the logs then round alike
    full = np.asarray(tab)
    while True:
        ids = np.flatnonzero(np.asarray(state.pending))
        meas = np.zeros_like(full)
        meas[ids] = full[ids]
        state = step(g, targets, jnp.asarray(n), state, jnp.asarray(meas))
        if bool(S.is_done(state, n)):
            break
    np.testing.assert_array_equal(np.asarray(state.measured), np.asarray(s_sim.measured))
    np.testing.assert_array_equal(np.asarray(state.step_of), np.asarray(s_sim.step_of))
    np.testing.assert_array_equal(np.asarray(state.offset), np.asarray(s_sim.offset))


@pytest.mark.parametrize("placement, interp", [(Placement(20, 60), "pchip"), (Placement(28, 180, hv=False), "linear")])
def test_grid_with_transform_equals_points(placement, interp):
    st, _, s, _ = run(placement, 1500 if placement.a_s == 60 else 400, LOG, highlight, jnp.float64)
    tf = ValueTransform(s.offset, "log")
    rg = R.recon_geometry(st, SMALL)
    assert rg.fast
    got = R.reconstruct_grid_jit(rg, s.measured, s.values, interp, tf)
    want = R.reconstruct_points(st, s.measured, s.values, grid_dirs(SMALL), interp, tf)
    assert_close(np.asarray(got).reshape(-1, 3), want)
    # the transform changes the result, and the reconstruction still returns measured values
    plain = R.reconstruct_points(st, s.measured, s.values, grid_dirs(SMALL), interp)
    assert np.abs(plain - want).max() > 1e-4 * np.abs(want).max()
    ids = np.flatnonzero(np.asarray(s.measured))[:200]
    back = R.reconstruct_points(st, s.measured, s.values, st.dirs[ids], interp, tf)
    np.testing.assert_allclose(back, np.asarray(s.values)[ids], rtol=1e-12)


def test_gather_path_with_transform_equals_points():
    st, _, s, _ = run(Placement(20, 60), 1500, LOG, highlight, jnp.float64)
    tf = ValueTransform(s.offset, "log")
    grid = Grid(theta_step=20, phi_step=20)
    rg = R.recon_geometry(st, grid)
    assert not rg.fast
    got = R.reconstruct_grid_jit(rg, s.measured, s.values, "pchip", tf)
    want = R.reconstruct_points(st, s.measured, s.values, grid_dirs(grid), "pchip", tf)
    assert_close(np.asarray(got).reshape(-1, 3), want)


def test_grid_mre_with_transform_equals_numpy_mre_of_its_dense_grid():
    st, _, s, _ = run(Placement(28, 180), 400, LOG, highlight, jnp.float64)
    tf = ValueTransform(s.offset, "log")
    grid = Grid(theta_step=10, phi_step=10)
    rg = R.recon_geometry(st, grid)
    rec = np.asarray(R.reconstruct_grid_jit(rg, s.measured, s.values, "pchip", tf), np.float64)
    ref = highlight(grid_dirs(grid)).reshape(rec.shape)
    want = 100.0 * np.mean(np.abs(ref - rec) / ref)
    got, left = R.mre_from_terms(R.grid_mre_jit(rg, s.measured, s.values, R.prepare_reference(rg, ref), "pchip", tf))
    assert left == 0
    np.testing.assert_allclose(got, want, rtol=1e-9)


def test_identity_transform_is_the_untransformed_method():
    st, _, s, _ = run(Placement(28, 180), 400, TransformSpec(), highlight, jnp.float64)
    rg = R.recon_geometry(st, SMALL)
    a = np.asarray(R.reconstruct_grid_jit(rg, s.measured, s.values, "pchip"))
    b = np.asarray(R.reconstruct_grid_jit(rg, s.measured, s.values, "pchip", ValueTransform(s.offset, "none")))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.asarray(s.offset), 0.0)


def test_log_rmse_jax_and_numpy_agree_and_ignore_dark_blowups():
    rng = np.random.default_rng(3)
    ref = rng.random((5, 4, 6, 3)) * 10.0
    rec = ref * (1 + 0.1 * rng.standard_normal(ref.shape))
    theta = np.array([0.0, 20.0, 40.0, 60.0, 80.0])
    cos = np.cos(np.radians(theta))
    s_j, n_j = metrics.log_rmse_terms(jnp.asarray(ref), jnp.asarray(rec), jnp.asarray(cos))
    s_n, n_n = metrics.log_rmse_terms_np(ref, rec, cos)
    np.testing.assert_allclose(float(s_j), s_n, rtol=1e-5)
    assert n_j == n_n == ref.size
    assert metrics.log_rmse(ref, rec, theta) == pytest.approx(np.sqrt(s_n / n_n))
    # a reference of 1e-9 reconstructed as 1e-6: MRE 1e5 %, log-RMSE tiny
    dark = np.full((1, 1, 1, 3), 1e-9)
    assert metrics.log_rmse(dark, dark * 1e3, [0.0]) < 1e-5
    assert metrics.log_rmse(ref, ref, theta) == 0.0
