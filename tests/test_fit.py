"""Model fitting (slicejax.fit): parameter recovery, agreement with SciPy, emcee posteriors,
FIT.h5 files and the `slicejax fit` command.

Compile time dominates on CPU, so the default tests share one Ward problem (same layout and
shapes: the jitted solve compiles once) and one Kurt problem; other variants are `slow`.
"""

import json
import time

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import RGL_DIR
from scipy.optimize import least_squares

from slicejax.brdf import evaluate
from slicejax.cli import main
from slicejax.fit import FitInputError, fit, layout_for, prepare_data, residuals
from slicejax.fit import _fit as F
from slicejax.fit._points import continuous_points, grid_directions, grid_points
from slicejax.fit.mcmc import run_ensemble, sample_posterior, summarize
from slicejax.grid import Grid
from slicejax.io import fit_file as fio
from slicejax.io.runs import write_brdf, write_run
from slicejax.io.sources import resolve
from slicejax.models import make_model
from slicejax.plotting import corner_figure

N_POINTS = 1500  # one size for every default Ward test, so they share a compiled solve
NOISE = 0.01  # "1 % noise": values multiplied by (1 + 0.01 ε), ε ~ N(0, 1)

WARD_TRUE = {"rho_d": [0.10, 0.12, 0.15], "rho_s": [0.33, 0.30, 0.25], "ax": [0.05, 0.06, 0.05],
             "ay": [0.16, 0.15, 0.16]}
KURT_TRUE = {"kd": [0.10, 0.12, 0.15],
             "lobes": [{"ks": [0.8, 0.7, 0.6], "F0": [0.3, 0.4, 0.5], "mx": 0.1, "my": 0.3, "alpha": 0.4}]}


def _synthetic(model, params, gamma_deg=0.0, n=N_POINTS, seed=1, noise=NOISE):
    d = continuous_points(n, seed=seed)
    clean = evaluate(make_model(model, params, gamma_deg), d).astype(np.float64)
    rng = np.random.default_rng(seed + 100)
    return d, clean * (1.0 + noise * rng.standard_normal(clean.shape)), clean


def _estimator_stderr(layout, x, data):
    """Standard errors of a least-squares estimate under the test's noise, to first order.

    With r = w (log(ε + f_m) − log(ε + f_d)) and f_d = f (1 + σ ε): δr_k ≈ −w_k σ f/(ε + f)
    ε_k, so Cov(r) = diag(s_k²) and the estimate's covariance is the sandwich
    (JᵀJ)⁻¹ Jᵀ diag(s²) J (JᵀJ)⁻¹ with J = ∂r/∂x at the truth. Only J comes from the
    library (its compiled Jacobian, to save a compile); the noise propagation is the test's.
    """
    _, J = F.linearised_covariance(layout, x, data)
    f = np.asarray(jax.vmap(F.model_from_physical(layout, jnp.asarray(x)))(data.dirs))
    s = (np.asarray(data.weight)[:, None] * NOISE * f / (np.asarray(data.eps) + f)).reshape(-1)
    a = np.linalg.inv(J.T @ J)
    cov = a @ (J.T * s**2) @ J @ a
    return np.sqrt(np.diag(cov))


@pytest.fixture(scope="module")
def ward_problem():
    d, v, clean = _synthetic("ward", WARD_TRUE, gamma_deg=0.0)
    res = fit(d, v, "ward", starts=8, seed=0)
    return d, v, clean, res


# --------------------------------------------------------------------------- recovery


def test_ward_recovers_parameters_within_noise(ward_problem):
    d, v, clean, res = ward_problem
    layout = res.layout
    x_true = F.physical_from_params(layout, WARD_TRUE)
    se = _estimator_stderr(layout, x_true, prepare_data(d, v))
    # 5 standard errors: a 12-parameter Gaussian estimate exceeds that with p ≈ 7e-6
    assert np.all(np.abs(res.x - x_true) < 5 * se), (res.x - x_true) / se
    assert res.converged
    # the library's linearised stderr agrees with the sandwich within a factor 2 (the
    # noise model differs: the library assumes iid weighted residuals)
    assert np.all((res.stderr / se > 0.5) & (res.stderr / se < 2.0))
    # MRE against the noisy data ≈ E|σ ε| = σ sqrt(2/π) ≈ 0.80 %
    assert abs(res.mre_percent - 100 * NOISE * np.sqrt(2 / np.pi)) < 0.1
    # and the fitted model reproduces the noiseless truth far better than the noise level
    fm = evaluate(res.brdf, d)
    assert 100 * np.mean(np.abs(fm - clean) / clean) < 0.2


@pytest.fixture(scope="module")
def kurt_problem():
    d, v, clean = _synthetic("kurt", KURT_TRUE, gamma_deg=25.0, seed=2)
    res = fit(d, v, "kurt", lobes=1, free_gamma=True, starts=6, seed=0)
    return d, v, clean, res


def test_kurt_recovers_parameters_and_orientation(kurt_problem):
    d, v, clean, res = kurt_problem
    layout = res.layout
    x_true = F.physical_from_params(layout, KURT_TRUE, 25.0)
    se = _estimator_stderr(layout, x_true, prepare_data(d, v))
    assert np.all(np.abs(res.x - x_true) < 5 * se), (res.x - x_true) / se
    assert abs(res.gamma_deg - 25.0) < 5 * se[-1]
    fm = evaluate(res.brdf, d)
    assert 100 * np.mean(np.abs(fm - clean) / clean) < 0.2


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["ward-duer", "ward-gmd"])
def test_ward_variants_recover(variant):
    d, v, clean = _synthetic(variant, WARD_TRUE, gamma_deg=-30.0, seed=3)
    res = fit(d, v, variant, free_gamma=True, starts=6)
    x_true = F.physical_from_params(res.layout, WARD_TRUE, -30.0)
    se = _estimator_stderr(res.layout, x_true, prepare_data(d, v))
    assert np.all(np.abs(res.x - x_true) < 5 * se), (res.x - x_true) / se


@pytest.mark.slow
def test_kurt_two_lobes_shared_shape_recovers():
    truth = {"kd": [0.05, 0.06, 0.08], "lobes": [
        {"ks": [0.3, 0.35, 0.4], "F0": 0.9, "mx": 0.05, "my": 0.08, "alpha": 0.5},
        {"ks": [0.6, 0.5, 0.4], "F0": 0.2, "mx": 0.3, "my": 0.4, "alpha": 0.2}]}
    d, v, clean = _synthetic("kurt", truth, n=3000, seed=4)
    res = fit(d, v, "kurt", lobes=2, shared_shape=True, starts=12, seed=1)
    fm = evaluate(res.brdf, d)
    # two lobes trade weight along near-flat valleys; the model itself must come back
    assert 100 * np.mean(np.abs(fm - clean) / clean) < 0.5
    assert res.params["lobes"][0]["mx"][0] < res.params["lobes"][1]["mx"][0]  # narrowest first


# --------------------------------------------------------------------------- scipy


def test_agrees_with_scipy_least_squares(ward_problem):
    d, v, _, _ = ward_problem
    layout = layout_for("ward")
    data = prepare_data(d, v)
    z0 = F.initial_points(layout, data, 8, 0)
    # Optimistix: the 8 starts in one vmapped call (the same compiled solve `fit` used)
    F.solve(layout, data, z0, 40)
    t = time.perf_counter()
    z_o, loss_o, steps_o, ok_o = F.solve(layout, data, z0, 40)
    t_optx = time.perf_counter() - t

    res_fn = jax.jit(lambda z: residuals(layout, z, data).reshape(-1))
    jac_fn = jax.jit(jax.jacfwd(lambda z: residuals(layout, z, data).reshape(-1)))
    res_fn(jnp.asarray(z0[0])), jac_fn(jnp.asarray(z0[0]))  # compile outside the timing
    t = time.perf_counter()
    def fun(z):
        return np.asarray(res_fn(jnp.asarray(z)))

    def jac(z):
        return np.asarray(jac_fn(jnp.asarray(z)))

    sols = [least_squares(fun, z, jac=jac, method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-12) for z in z0]
    t_scipy = time.perf_counter() - t
    loss_s = np.array([s.cost for s in sols])  # scipy's cost is 0.5 Σ r², as Optimistix's
    # under vmap every start runs until the slowest stops (max(steps) lockstep iterations)
    print(f"\nOptimistix LM (8 starts, vmapped: {int(steps_o.max())} lockstep steps) {t_optx * 1e3:.1f} ms; "
          f"scipy least_squares(lm) ({sum(s.nfev for s in sols)} evaluations over 8 runs) {t_scipy * 1e3:.1f} ms; "
          f"ratio optimistix/scipy = {t_optx / t_scipy:.2f}")
    bo, bs = int(np.argmin(loss_o)), int(np.argmin(loss_s))
    # same minimum: losses agree to 1e-9 relative (both solvers stop at ~1e-12 tolerances)
    assert abs(loss_o[bo] - loss_s[bs]) <= 1e-9 * loss_s[bs]
    x_o = np.asarray(F.to_physical(layout, jnp.asarray(z_o[bo])))
    x_s = np.asarray(F.to_physical(layout, jnp.asarray(sols[bs].x)))
    # same optimum: within 1e-3 of the statistical standard error of each parameter
    se = F.linearised_covariance(layout, x_s, data)[0].diagonal() ** 0.5
    assert np.all(np.abs(x_o - x_s) < 1e-3 * se)


# --------------------------------------------------------------------------- emcee


def test_emcee_recovers_linear_gaussian_posterior():
    # y = A θ + N(0, σ²), flat prior: posterior N(θ̂, σ² (AᵀA)⁻¹), known in closed form
    rng = np.random.default_rng(7)
    A = np.stack([np.ones(40), np.linspace(-1, 1, 40), np.linspace(-1, 1, 40) ** 2], axis=1)
    sigma = 0.3
    y = A @ np.array([1.0, -2.0, 0.5]) + sigma * rng.standard_normal(40)
    cov = sigma**2 * np.linalg.inv(A.T @ A)
    mean = np.linalg.solve(A.T @ A, A.T @ y)
    Aj, yj = jnp.asarray(A), jnp.asarray(y)
    lp = jax.jit(jax.vmap(lambda t: -0.5 * jnp.sum((Aj @ t - yj) ** 2) / sigma**2))
    p0 = mean + 1e-3 * rng.standard_normal((16, 3))
    sampler = run_ensemble(lambda t: np.asarray(lp(jnp.asarray(t))), p0, 2000, seed=3)
    chain = sampler.get_chain(discard=400)
    tau = float(np.max(sampler.get_autocorr_time(discard=400, quiet=True)))
    flat = chain.reshape(-1, 3)
    n_eff = len(flat) / tau
    sd = np.sqrt(np.diag(cov))
    # Monte Carlo errors: mean ± sd/sqrt(n_eff), sd ± sd/sqrt(2 n_eff); allow 4 of them
    assert np.all(np.abs(flat.mean(0) - mean) < 4 * sd / np.sqrt(n_eff))
    assert np.all(np.abs(flat.std(0) / sd - 1) < 4 / np.sqrt(2 * n_eff))
    # 68 % interval of a Gaussian: ±1 sd around the median
    s = summarize(flat, ["a", "b", "c"])
    hw = np.array([s[k]["half_width"] for k in "abc"])
    assert np.all(np.abs(hw / sd - 1) < 6 / np.sqrt(2 * n_eff))
    # fixed seeds: a rerun is identical
    again = run_ensemble(lambda t: np.asarray(lp(jnp.asarray(t))), p0, 50, seed=3).get_chain()
    assert np.array_equal(again, sampler.get_chain()[:50])


def test_fit_posterior_chains_and_corner(ward_problem, tmp_path):
    d, v, _, res = ward_problem
    data = prepare_data(d, v)
    post = sample_posterior(res, data, nsteps=400, burn=200, seed=0)
    x_true = F.physical_from_params(res.layout, WARD_TRUE)
    med = np.array([post.summary[n]["median"] for n in res.names])
    hw = np.array([post.summary[n]["half_width"] for n in res.names])
    # the posterior sits on the optimum, and for this well-determined fit its 68 % half
    # width is the linearised standard error (Laplace approximation); 400 steps of 32
    # walkers (τ ≈ 30-60) leave ~20 % Monte Carlo scatter on a width
    assert np.all(np.abs(med - res.x) < 1.0 * res.stderr)
    assert np.all((hw / res.stderr > 0.6) & (hw / res.stderr < 1.5)), hw / res.stderr
    assert np.all(np.abs(med - x_true) < 6 * res.stderr)
    assert 0.1 < post.acceptance < 0.7

    fit_path = tmp_path / "w.h5"
    fio.write_fit(fit_path, res, d, v, {"source": {"kind": "test"}}, posterior=post)
    cpath = fio.write_chains(fio.chains_path(fit_path), post)
    import emcee

    be = emcee.backends.HDFBackend(str(cpath), read_only=True)
    assert np.array_equal(be.get_chain(), post.chain_z)
    chain, names, burn = fio.read_chains(cpath)
    assert names == res.names and burn == 200 and np.allclose(chain, post.chain_x)
    ff = fio.read_fit(fit_path)
    assert np.allclose(ff.posterior["median"], med)
    assert ff.posterior["attrs"]["chains"] == cpath.name

    fig = corner_figure(post.samples, post.names, truths=res.x, max_params=4)
    from matplotlib.figure import Figure

    assert isinstance(fig, Figure) and len(fig.axes) == 16
    fig.savefig(tmp_path / "corner.png")
    assert (tmp_path / "corner.png").stat().st_size > 1000


# --------------------------------------------------------------------------- files, symmetry


def test_fit_file_round_trip_and_material(ward_problem, tmp_path):
    d, v, _, res = ward_problem
    path = fio.write_fit(tmp_path / "f.h5", res, d, v, {"source": {"kind": "test"}})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.h5"]  # no temporary left behind
    ff = fio.read_fit(path)
    assert ff.model == "ward" and ff.names == res.names and np.array_equal(ff.value, res.x)
    dirs = d[:50]
    np.testing.assert_allclose(evaluate(fio.load_fit(path), dirs), evaluate(res.brdf, dirs), rtol=1e-12)
    src = resolve(material=str(path))
    assert src.kind == "fit"
    np.testing.assert_allclose(evaluate(src.brdf, dirs), evaluate(res.brdf, dirs), rtol=1e-12)
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["format"] = "something"
    with pytest.raises(fio.FitFormatError, match="format attribute"):
        fio.read_fit(tmp_path / "other.h5")


@pytest.mark.parametrize("model", ["ward", "kurt"])
def test_canonical_form_is_the_same_brdf(model):
    layout = layout_for(model, lobes=2 if model == "kurt" else 1, free_gamma=True)
    rng = np.random.default_rng(0)
    lo = np.where(layout.bounded, layout.lo, 0.0)
    hi = np.where(layout.bounded, layout.hi, 1.0)
    x = lo + (hi - lo) * rng.uniform(0.05, 0.6, layout.size)
    x[-1] = 137.0  # γ: a quarter turn plus change away from canonical
    xc = F.canonical(layout, x)
    assert -45 <= xc[-1] < 45
    d = continuous_points(64, seed=5)
    fa = evaluate(F.model_from_physical(layout, jnp.asarray(x)), d)
    fb = evaluate(F.model_from_physical(layout, jnp.asarray(xc)), d)
    np.testing.assert_allclose(fa, fb, rtol=1e-10)


def test_sampling_points():
    d = continuous_points(400, seed=0)
    assert d.shape == (400, 4) and (d[:, [0, 2]] <= 80).all() and (d[:, [0, 2]] >= 0).all()
    spec = d[300:]  # the near-mirror quarter: half vector within 15° of the normal
    wi = np.stack([np.sin(np.radians(spec[:, 0])) * np.cos(np.radians(spec[:, 1])),
                   np.sin(np.radians(spec[:, 0])) * np.sin(np.radians(spec[:, 1])), np.cos(np.radians(spec[:, 0]))], 1)
    wv = np.stack([np.sin(np.radians(spec[:, 2])) * np.cos(np.radians(spec[:, 3])),
                   np.sin(np.radians(spec[:, 2])) * np.sin(np.radians(spec[:, 3])), np.cos(np.radians(spec[:, 2]))], 1)
    h = (wi + wv) / np.linalg.norm(wi + wv, axis=1, keepdims=True)
    assert np.degrees(np.arccos(h[:, 2])).max() < 15.0 + 1e-9
    g = Grid(10.0, 10.0, 80.0)
    idx = grid_points(g, 500, seed=1)
    assert idx.shape == (500, 4) and len(np.unique(idx, axis=0)) == 500
    assert grid_directions(g, idx).max() <= 350


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "dirs, values, model, msg",
    [
        (np.zeros((0, 4)), np.zeros((0, 3)), "ward", "empty"),
        ([[10, 0, 10, 180]] * 20, [[0.1, np.nan, 0.1]] + [[0.1] * 3] * 19, "ward", "non-finite values"),
        ([[10, 0, 10, 180]] * 20, [[0.1] * 3] * 20, "phong", "'phong' is unknown"),
        ([[10, 0, 95, 180]] * 20, [[0.1] * 3] * 20, "ward", "outside [0, 90]"),
        ([[10, 0, 10, 180]] * 2, [[0.1] * 3] * 2, "kurt", "6 residuals for 18 parameters"),
    ],
)
def test_bad_input_raises_one_line(dirs, values, model, msg):
    with pytest.raises(FitInputError) as e:
        fit(dirs, values, model)
    assert msg in str(e.value) and "\n" not in str(e.value)


def _write_table(path, d, v):
    write_run(path, d, v, np.zeros(len(d), np.int32), {"placement": {"e_s": 10, "a_s": 36}, "source": "test"})


@pytest.mark.parametrize("case", ["empty", "nan", "model", "lobes", "missing"])
def test_cli_bad_input_one_line_exit_2(case, tmp_path, capsys):
    run = tmp_path / "run.h5"
    argv = ["fit", "--model", "ward", str(run)]
    if case == "empty":
        _write_table(run, np.zeros((0, 4)), np.zeros((0, 3)))
        msg = "empty"
    elif case == "nan":
        _write_table(run, [[10, 0, 10, 180]] * 30, [[np.nan, 0.1, 0.1]] * 30)
        msg = "non-finite"
    elif case == "model":
        argv = ["fit", "--model", "phong", str(run)]
        msg = "'phong' is unknown (allowed: kurt, ward, ward-duer, ward-gmd)"
    elif case == "lobes":
        argv = ["fit", "--model", "ward", "--lobes", "2", str(run)]
        msg = "kurt only"
    else:
        msg = "no such file"
    rc = main(argv)
    _, err = capsys.readouterr()
    assert rc == 2
    assert msg in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


# --------------------------------------------------------------------------- CLI


def test_cli_fits_a_run_and_the_fit_is_a_material(ward_problem, tmp_path, capsys):
    d, v, _, res = ward_problem
    run, out = tmp_path / "run.h5", tmp_path / "fit.h5"
    _write_table(run, d, v)
    rc = main(["fit", "--model", "ward", str(run), "--out", str(out), "--json"])
    o = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert {"model", "params", "mre_percent", "iterations", "converged", "loss"} <= set(o)
    assert o["model"] == "ward" and o["source"]["kind"] == "run"
    np.testing.assert_allclose(o["params"]["ax"], res.params["ax"], rtol=1e-6)  # same data, same fit
    csv = tmp_path / "dirs.csv"
    np.savetxt(csv, d[:5], delimiter=",")
    assert main(["eval", "--material", str(out), str(csv), "--json"]) == 0
    vals = np.array(json.loads(capsys.readouterr().out)["values"])
    np.testing.assert_allclose(vals, evaluate(res.brdf, d[:5]), rtol=1e-6)


def test_cli_fits_a_dense_brdf(ward_problem, tmp_path, capsys):
    # a coarse dense BRDF.h5 of the true Ward material; N_POINTS grid points reuse the
    # compiled solve of the other Ward tests
    g = Grid(10.0, 10.0, 80.0)
    m = make_model("ward", WARD_TRUE)
    dense = np.stack([evaluate(m, g.dirs_block(i)).reshape(g.shape[1:]) for i in range(len(g.theta))])
    path = tmp_path / "brdf.h5"
    write_brdf(path, dense, g, {"source": "test"})
    rc = main(["fit", "--model", "ward", str(path), "--points", str(N_POINTS), "--holdout", "300", "--json"])
    o = json.loads(capsys.readouterr().out)
    assert rc == 0 and o["source"]["kind"] == "brdf" and o["n_points"] == N_POINTS
    # noiseless float32 data: the fit is exact up to float32 rounding (1e-7 relative)
    assert o["mre_percent"] < 1e-3 and o["mre_holdout_percent"] < 1e-3
    np.testing.assert_allclose(o["params"]["ay"], WARD_TRUE["ay"], rtol=1e-4)


@pytest.mark.slow
def test_cli_fit_measured_file_with_mcmc(tmp_path, capsys):
    bsdf = RGL_DIR / "paper_blue_rgb.bsdf"
    if not bsdf.is_file():
        pytest.skip("RGL data not present")
    out = tmp_path / "fit.h5"
    rc = main(["fit", "--model", "ward", "--bsdf", str(bsdf), "--points", "1000", "--holdout", "1000", "--mcmc",
               "--steps", "300", "--out", str(out), "--json"])
    o = json.loads(capsys.readouterr().out)
    assert rc == 0 and o["mre_percent"] < 50
    assert (tmp_path / "fit.chains.h5").is_file() and (tmp_path / "fit.corner.png").is_file()
    assert set(o["posterior"]["summary"]) == set(o["stderr"])
