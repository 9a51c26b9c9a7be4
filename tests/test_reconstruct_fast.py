"""The grid kernels of slicejax.reconstruct (cell layout, gather fallback) against the
readable point-by-point reference :func:`slicejax.reconstruct.reconstruct_points`."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from slicejax import reconstruct as R
from slicejax import sampling as S
from slicejax.grid import Grid
from slicejax.reconstruct import cells as C
from slicejax.slices import Placement, build_structure

SMALL = Grid(theta_step=10, phi_step=30)
RTOL = 1e-10


def highlight(dirs_deg):
    """A smooth anisotropic test BRDF: a coloured Gaussian lobe around the mirror direction
    on a constant base (independent of slicejax's models)."""
    d = np.deg2rad(np.asarray(dirs_deg, np.float64))
    ti, pi, tv, pv = d.T
    wi = np.stack([np.sin(ti) * np.cos(pi), np.sin(ti) * np.sin(pi), np.cos(ti)], 1)
    wv = np.stack([np.sin(tv) * np.cos(pv), np.sin(tv) * np.sin(pv), np.cos(tv)], 1)
    c = np.sum(wi * np.array([-1.0, -1.0, 1.0]) * wv, 1)  # cosine to the mirror direction
    lobe = 3.0 * np.exp(-(1.0 - c) * 20.0 * (1.0 + 0.5 * np.cos(2.0 * pi)))
    return (0.1 + lobe)[:, None] * np.array([1.0, 0.6, 0.3])


_STATES = {}


def state_for(placement):
    if placement not in _STATES:
        st = build_structure(placement)
        n = {60: 1500, 180: 400, 36: 8911}[int(placement.a_s)]
        s = S.run_jit(S.Sampler(S.geometry(st), jnp.asarray(S.schedule(n, st.n0)), jnp.asarray(n)),
                      jnp.asarray(highlight(st.dirs)))
        _STATES[placement] = (st, s)
    return _STATES[placement]


def grid_dirs(grid):
    """All direction pairs of a grid in its layout [theta_i, theta_v, phi_i, phi_v], (n, 4)."""
    th, ph = grid.theta, grid.phi
    ti, tv, pi, pv = np.meshgrid(th, th, ph, ph, indexing="ij")
    return np.stack([ti, pi, tv, pv], -1).reshape(-1, 4)


def assert_close(got, want):
    got, want = np.asarray(got), np.asarray(want)
    scale = np.abs(want).max()
    np.testing.assert_array_less(np.abs(got - want).max(), RTOL * scale)


# every placement, hv and interpolation once (each combination compiles anew: keep it short)
@pytest.mark.parametrize("placement, interp", [
    (Placement(20, 60), "linear"), (Placement(28, 180), "pchip"),
    (Placement(20, 60, hv=False), "pchip"), (Placement(28, 180, hv=False), "linear"),
])
def test_grid_equals_points_on_a_reduced_grid(placement, interp):
    st, s = state_for(placement)
    rg = R.recon_geometry(st, SMALL)
    assert rg.fast  # a_s / phi_step = 2 and 6: the cell layout applies
    rec = R.reconstruct_grid_jit(rg, s.measured, s.values, interp)
    want = R.reconstruct_points(st, s.measured, s.values, grid_dirs(SMALL), interp)
    assert_close(np.asarray(rec).reshape(-1, 3), want)


@pytest.mark.parametrize("hv", [True])
def test_gather_fallback_equals_points(hv):
    # a_s / phi_step = 3 (odd): the cells hold different point patterns, no cell layout
    st, s = state_for(Placement(20, 60, hv=hv))
    grid = Grid(theta_step=20, phi_step=20)
    rg = R.recon_geometry(st, grid)
    assert not rg.fast
    rec = R.reconstruct_grid_jit(rg, s.measured, s.values, "pchip")
    want = R.reconstruct_points(st, s.measured, s.values, grid_dirs(grid), "pchip")
    assert_close(np.asarray(rec).reshape(-1, 3), want)


@pytest.mark.parametrize("hv, interp", [(True, "pchip"), (False, "linear")])
def test_cell_path_equals_points_on_the_full_grid(hv, interp):
    """Blocks of the full 2-degree grid (Table 1's placement for n = 8911) and its collapsed
    theta = 0 slabs, at a random subset of their points."""
    st, s = state_for(Placement(14, 36, hv=hv))
    grid = Grid()
    rg = R.recon_geometry(st, grid)
    assert rg.fast
    G, N = len(grid.theta), len(grid.phi)
    rng = np.random.default_rng(0)
    sg, cg = rg.slices, rg.cells
    cp = C._cell_prep(sg, cg, R.slice_tables(sg, s.measured, s.values, interp))
    B, runs, blocks, _, _, ns = C._blocks(sg, cg)
    dirs, got = [], []
    for i in (ns, ns + 3, len(blocks[0]) // 2 + 5, len(blocks[0]) - 1):
        gi, b, s0, g0, g1 = (int(v[i]) for v in blocks)
        kcell = C._block_corners(sg, cp, gi, b, s0, B) if hv else None
        tb = C._block_factors(sg, cg, cp, gi, b, s0, B, kcell)
        wt = C._block_weights(sg, gi, s0, B, cp.az.dtype)
        v = np.asarray(C._block_values(cg, tb, wt)).reshape(B, N * N, 3)[:, np.asarray(cg.pos)]
        for g in range(g0, g1):
            q = rng.choice(N * N, 300, replace=False)
            got.append(v[g - s0, q])
            dirs.append(np.stack([np.full(300, grid.theta[gi]), grid.phi[q // N],
                                  np.full(300, grid.theta[g]), grid.phi[q % N]], 1))
    _, _, rows = C._scan_blocks(sg, cg, cp, lambda tb, wt, bl, acc: (acc, None), ())
    row, col = (np.asarray(a) for a in C._special_values(sg, cg, rows))
    for g in (0, 1, 17, G - 1):  # theta_i = 0: r(phi_i, phi_v) = row[g, phi_v]
        q = rng.choice(N * N, 100, replace=False)
        got.append(row[g, q % N])
        dirs.append(np.stack([np.zeros(100), grid.phi[q // N], np.full(100, grid.theta[g]),
                              grid.phi[q % N]], 1))
    for g in (1, 22, G - 1):  # theta_v = 0: r(phi_i, phi_v) = col[g - 1, phi_i]
        q = rng.choice(N * N, 100, replace=False)
        got.append(col[g - 1, q // N])
        dirs.append(np.stack([np.full(100, grid.theta[g]), grid.phi[q // N], np.zeros(100),
                              grid.phi[q % N]], 1))
    want = R.reconstruct_points(st, s.measured, s.values, np.concatenate(dirs), interp)
    assert_close(np.concatenate(got), want)


@pytest.mark.parametrize("placement", [Placement(28, 180)])
def test_grid_mre_equals_numpy_mre_of_the_dense_grid(placement):
    st, s = state_for(placement)
    grid = Grid(theta_step=10, phi_step=10)
    rg = R.recon_geometry(st, grid)
    rec = np.asarray(R.reconstruct_grid_jit(rg, s.measured, s.values, "pchip"))
    rng = np.random.default_rng(1)
    ref = rec * (1.0 + 0.2 * rng.standard_normal(rec.shape))
    ref[rng.random(rec.shape) < 0.05] = 0.0  # left out
    ref[1, 0] = -1.0  # left out, in a collapsed theta_v = 0 slab
    ok = ref > 0
    want = 100.0 * np.sum(np.abs(ref - rec)[ok] / ref[ok]) / ok.sum()
    for r in (R.prepare_reference(rg, ref), jnp.asarray(ref)):
        got, left_out = R.mre_from_terms(R.grid_mre_jit(rg, s.measured, s.values, r, "pchip"))
        assert left_out == (~ok).sum()
        np.testing.assert_allclose(got, want, rtol=1e-10)
    # the gather path gives the same
    slow = dataclasses.replace(rg, cells=None)
    got, _ = R.mre_from_terms(R.grid_mre_jit(slow, s.measured, s.values, jnp.asarray(ref), "pchip"))
    np.testing.assert_allclose(got, want, rtol=1e-10)
