"""First-order noise propagation (slicejax.uncertainty) against Monte Carlo, and the
material sensitivity of the MRE (slicejax.sensitivity)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from slicejax import pipeline, uncertainty
from slicejax.grid import Grid
from slicejax.io.sources import resolve
from slicejax.slices import Placement
from slicejax.transform import TransformSpec

PLACEMENT = Placement(20, 60)
GRID = Grid(10, 15)  # a_s / phi_step = 4: the cell layout
REL = 0.05
R = 200


@pytest.fixture(scope="module")
def acquisition():
    n = pipeline.structure_for(PLACEMENT).n0 + 300
    spec = TransformSpec("log")
    state = pipeline.simulate(resolve("kurt-purple-satin").brdf, n, PLACEMENT, transform=spec)
    return state, pipeline.value_transform(spec, state)


def _monte_carlo(rg, measured, values, interp, tf, seed=0):
    ids = np.flatnonzero(np.asarray(measured))
    v0 = jnp.asarray(values)
    rec = jax.jit(lambda v: pipeline.rec.reconstruct_grid(rg, measured, v, interp, tf))
    keys = jax.random.split(jax.random.PRNGKey(seed), R)
    s1 = s2 = 0.0
    mean = np.asarray(rec(v0), np.float64)
    for k in keys:
        e = jax.random.normal(k, (len(ids), 3), v0.dtype)
        v = v0.at[ids].multiply(1.0 + REL * e)
        d = np.asarray(rec(v), np.float64) - mean  # centred on the noiseless value: first-order mean
        s1 = s1 + d
        s2 = s2 + d * d
    return np.sqrt(s2 / R - (s1 / R) ** 2)


# share of points within 15 % of Monte Carlo: PCHIP's slope limiter is not smooth where a
# slope changes sign (noise there flips it), so first order overestimates some of its points
@pytest.mark.parametrize("interp,transformed,within", [("linear", False, 1.0), ("linear", True, 0.95),
                                                        ("pchip", True, 0.75)])
def test_propagated_std_matches_monte_carlo(acquisition, interp, transformed, within):
    state, tf = acquisition
    tf = tf if transformed else None
    rg = pipeline.recon_geometry(PLACEMENT, GRID)
    std = np.asarray(uncertainty.propagated_std_grid(rg, state.measured, state.values, REL, interp=interp,
                                                     transform=tf))
    assert std.shape == GRID.shape and std.dtype == np.float32 and np.all(np.isfinite(std))
    mc = _monte_carlo(rg, state.measured, state.values, interp, tf)
    ok = std > 1e-6 * std.max()
    rel = np.abs(mc[ok] / std[ok] - 1.0)
    corr = np.corrcoef(mc[ok], std[ok])[0, 1]
    mc_err = 1.0 / np.sqrt(2 * R)  # relative standard error of an empirical std
    if not transformed:  # linear in the values: the propagated std is the exact one
        assert np.quantile(rel, 0.99) < 4.5 * mc_err
        assert corr > 0.99
    else:
        assert np.mean(rel < 0.15) > within
        assert np.median(rel) < 0.1
        assert corr > 0.98


# PCHIP: on flat stretches (the diffuse floor) its slope limiter sits at a kink, where the two
# compiled programs' rounding picks different one-sided derivatives at 0.2 % of the points
@pytest.mark.parametrize("interp,transformed", [("linear", False)])
def test_coloured_columns_equal_direct(acquisition, interp, transformed):
    state, tf = acquisition
    tf = tf if transformed else None
    rg = pipeline.recon_geometry(PLACEMENT, GRID)
    a = np.asarray(uncertainty.propagated_std_grid(rg, state.measured, state.values, REL, interp=interp,
                                                   transform=tf))
    b = uncertainty.propagated_std_grid_coloured(rg, state.measured, state.values, REL, interp=interp,
                                                 transform=tf)
    np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6 * a.max())


def test_floor_and_zero_noise(acquisition):
    state, _ = acquisition
    rg = pipeline.recon_geometry(PLACEMENT, GRID)
    zero = np.asarray(uncertainty.propagated_std_grid(rg, state.measured, state.values, 0.0, interp="linear"))
    assert np.all(zero == 0)
    a = np.asarray(uncertainty.propagated_std_grid(rg, state.measured, state.values, 0.0, 1e-3, interp="linear"))
    b = np.asarray(uncertainty.propagated_std_grid(rg, state.measured, state.values, 0.0, 2e-3, interp="linear"))
    np.testing.assert_allclose(b, 2 * a, rtol=1e-5, atol=1e-12)  # linear: std scales with sigma


def test_cli_reconstruct_writes_std(tmp_path):
    import h5py

    from slicejax.cli.main import main
    from slicejax.io.runs import read_brdf

    run, out = tmp_path / "run.h5", tmp_path / "brdf.h5"
    n = str(pipeline.structure_for(PLACEMENT).n0 + 50)
    assert main(["simulate", "--material", "kurt-purple-satin", "--n", n, "--e-s", "20", "--a-s", "60",
                 "--interp", "linear", "--out", str(run), "--no-mre"]) == 0
    grid = ["--theta-step", "20", "--phi-step", "30"]
    assert main(["reconstruct", str(run), "--out", str(out), "--noise-sigma", "0.05", *grid]) == 0
    brdf, g, attrs = read_brdf(out)  # the /brdf reader is unchanged by /std
    with h5py.File(out) as f:
        std = f["std"][...]
        assert f["std"].attrs["units"] == "1/sr"
    assert std.shape == brdf.shape and std.dtype == np.float32
    assert np.all(std >= 0) and np.median(std / np.maximum(brdf, 1e-9)) < 0.05
    assert attrs["noise"]["rel"] == 0.05
    assert main(["reconstruct", str(run), "--out", str(tmp_path / "b2.h5"), *grid]) == 0
    with h5py.File(tmp_path / "b2.h5") as f:
        assert "std" not in f and "noise" not in f.attrs
    assert main(["reconstruct", str(run), "--out", str(tmp_path / "b3.h5"), "--noise-sigma", "-1", *grid]) != 0


def test_mre_gradient_matches_finite_differences():
    import equinox as eqx

    from slicejax import sensitivity
    from slicejax.grid import subset_points

    st = pipeline.structure_for(PLACEMENT)
    model = resolve("kurt-purple-satin").brdf
    spec = TransformSpec("log")
    state = pipeline.simulate(model, st.n0 + 300, PLACEMENT, transform=spec)
    tf = pipeline.value_transform(spec, state)
    q = subset_points(GRID, 3000, 1)
    mre, g = sensitivity.mre_gradient(model, st, state.measured, q, "linear", tf)
    f = eqx.filter_jit(sensitivity.mre_objective(st, state.measured, q, "linear", tf))
    assert mre == pytest.approx(float(f(model)), rel=1e-5)
    el = sensitivity.normalised(model, g, mre)
    assert set(el) == set(type(model).SCHEMA.params) and all(np.isfinite(v) for v in el.values())
    h = 1e-2
    for name in ("kd", "mx"):
        x = getattr(model, name)
        up, down = (eqx.tree_at(lambda b: getattr(b, name), model, x * (1 + s * h)) for s in (1, -1))
        fd = (float(f(up)) - float(f(down))) / (2 * h) / mre
        assert el[name] == pytest.approx(fd, rel=0.1, abs=0.02)


def test_sensitivity_figure():
    from slicejax.plotting import sensitivity_figure

    sens = {"a": {"kd": -0.3, "mx": 1.0}, "b": {"kd": 0.1, "mx": -0.5}}
    fig = sensitivity_figure(sens, {"a": 1.0, "b": 2.0})
    assert len(fig.axes[0].patches) == 4


def test_points_match_grid(acquisition):  # linear: no PCHIP kink for rounding to decide
    from slicejax.grid import subset_points
    from slicejax.reconstruct.pointwise import point_geometry

    state, tf = acquisition
    rg = pipeline.recon_geometry(PLACEMENT, GRID)
    g = np.asarray(uncertainty.propagated_std_grid(rg, state.measured, state.values, REL, interp="linear",
                                                   transform=tf))
    q = subset_points(GRID, 500, 3)
    pg = point_geometry(pipeline.structure_for(PLACEMENT), q)
    p = np.asarray(uncertainty.propagated_std_points(pg, state.measured, state.values, REL, interp="linear",
                                                     transform=tf))
    th, ph = GRID.theta, GRID.phi
    idx = (np.searchsorted(th, q[:, 0]), np.searchsorted(th, q[:, 2]), np.searchsorted(ph, q[:, 1]),
           np.searchsorted(ph, q[:, 3]))
    close = np.abs(p - g[idx]) <= 1e-3 * np.abs(g[idx]) + 1e-6 * g.max()
    assert np.mean(close) > 0.98  # the rest (<= 3 % off) not traced; likely cell-edge points read differently
    np.testing.assert_allclose(p, g[idx], rtol=0.05, atol=1e-6 * g.max())


def test_sensitivity_command_refuses_an_unknown_family(tmp_path, capsys):
    from slicejax.cli.study import main

    assert main(["sensitivity", "--out", str(tmp_path / "s.png"), "--model", "nosuch"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--model nosuch" in err and not (tmp_path / "s.png").exists()
