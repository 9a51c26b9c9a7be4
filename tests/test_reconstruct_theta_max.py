"""Grids whose theta_max differs from the placement's: the grid kernels follow the pointwise
formula, which gives a theta above the placement's theta_max the value at theta_max."""

import jax.numpy as jnp
import numpy as np
import pytest

from slicejax import reconstruct as R
from slicejax import sampling as S
from slicejax.grid import Grid
from slicejax.slices import Placement, build_structure

RTOL = 1e-10


def lobe(dirs_deg):
    """A smooth anisotropic test BRDF: a coloured lobe around the mirror direction."""
    d = np.deg2rad(np.asarray(dirs_deg, np.float64))
    ti, pi, tv, pv = d.T
    wi = np.stack([np.sin(ti) * np.cos(pi), np.sin(ti) * np.sin(pi), np.cos(ti)], 1)
    wv = np.stack([np.sin(tv) * np.cos(pv), np.sin(tv) * np.sin(pv), np.cos(tv)], 1)
    c = np.sum(wi * np.array([-1.0, -1.0, 1.0]) * wv, 1)
    return (0.1 + 3.0 * np.exp(-(1.0 - c) * 20.0 * (1.0 + 0.5 * np.cos(2.0 * pi))))[:, None] * np.array(
        [1.0, 0.6, 0.3])


def state(pl, n):
    st = build_structure(pl)
    s = S.run_jit(S.Sampler(S.geometry(st), jnp.asarray(S.schedule(n, st.n0)), jnp.asarray(n, jnp.int32)),
                  jnp.asarray(lobe(st.dirs)))
    return st, s


def grid_dirs(grid):
    th, ph = grid.theta, grid.phi
    ti, tv, pi, pv = np.meshgrid(th, th, ph, ph, indexing="ij")
    return np.stack([ti, pi, tv, pv], -1).reshape(-1, 4).astype(np.float64)


def assert_close(got, want):
    got, want = np.asarray(got), np.asarray(want)
    np.testing.assert_array_less(np.abs(got - want).max(), RTOL * np.abs(want).max())


LOW = Placement.from_elevations([0, 12, 26, 40, 53, 64.5], 60)  # grid thetas 70, 80 above it
HIGH = Placement.from_elevations([0, 14, 30, 46, 62, 75, 86], 60)  # the grid stops below it


def test_pointwise_formula_takes_the_value_at_theta_max_above_it():
    st, s = state(LOW, 1500)
    d = grid_dirs(Grid(theta_step=10, phi_step=30))
    clamped = d.copy()
    clamped[:, [0, 2]] = np.minimum(d[:, [0, 2]], LOW.theta_max)
    a = R.reconstruct_points(st, s.measured, s.values, d, "pchip")
    b = R.reconstruct_points(st, s.measured, s.values, clamped, "pchip")
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("pl, grid, interp, fast", [
    (LOW, Grid(theta_step=10, phi_step=30), "pchip", True),
    (Placement.from_elevations(LOW.elevations, 60, hv=False), Grid(theta_step=10, phi_step=30), "linear", True),
    (LOW, Grid(theta_step=20, phi_step=20), "pchip", False),
    (HIGH, Grid(theta_step=10, phi_step=30), "linear", True),
])
def test_grid_kernels_equal_points_when_theta_max_differs(pl, grid, interp, fast):
    st, s = state(pl, 1500)
    rg = R.recon_geometry(st, grid)
    assert rg.fast == fast
    rec = R.reconstruct_grid_jit(rg, s.measured, s.values, interp)
    want = R.reconstruct_points(st, s.measured, s.values, grid_dirs(grid), interp)
    assert_close(np.asarray(rec).reshape(-1, 3), want)
    # the MRE terms against a reference read the same reconstruction
    ref = lobe(grid_dirs(grid)).reshape(np.asarray(rec).shape)
    mre, _ = R.mre_from_terms(R.grid_mre_jit(rg, s.measured, s.values, R.prepare_reference(rg, ref), interp))
    want_mre = 100.0 * np.mean(np.abs(want - ref.reshape(-1, 3)) / ref.reshape(-1, 3))
    assert abs(mre - want_mre) < 1e-8 * want_mre
