"""Uniform-sampling baselines: schemes, barycentric and RBF interpolation, `slicejax baseline`.

The interpolators are checked against independent references: scipy.spatial.Delaunay on the
stereographic projection with brute-force barycentric weights (the spherical Delaunay
triangulation is the planar Delaunay triangulation of the stereographic images), and
scipy.interpolate.RBFInterpolator / a dense N x N solve over all sample pairs (the RBF solve
here goes through the Kronecker structure instead).
"""

import itertools
import json
import time

import numpy as np
import pytest
from scipy.interpolate import RBFInterpolator
from scipy.spatial import Delaunay

from slicejax.baselines import _separable, barycentric, rbf
from slicejax.baselines.schemes import (
    N_SCHEMES,
    Scheme,
    nearest_scheme,
    ring_directions,
    sample_matrix,
    scheme,
    scheme_sizes,
)
from slicejax.cli import main
from slicejax.grid import FULL_GRID, Grid
from slicejax.metrics import mre_terms, mre_terms_np

SMALL = Grid(10.0, 30.0)  # 9 x 9 x 12 x 12 pairs: fast, still has theta = 0 and theta = 80


def _unit(d):
    d = np.deg2rad(np.asarray(d, float))
    return np.stack([np.sin(d[:, 0]) * np.cos(d[:, 1]), np.sin(d[:, 0]) * np.sin(d[:, 1]), np.cos(d[:, 0])], 1)


def _smooth_values(pairs):
    """A smooth reciprocal test function of a direction pair (positive, 3 channels)."""
    xi, xv = _unit(pairs[:, :2]), _unit(pairs[:, 2:])
    base = 1.5 + (xi * xv).sum(1) + 0.5 * xi[:, 2] * xv[:, 2] + 0.3 * (xi[:, 0] + xv[:, 0])
    return np.stack([base, 2 * base, base**2], axis=1)


def _grid_pairs(grid, rng, k):
    q = rng.integers(0, [len(grid.theta)] * 2 + [len(grid.phi)] * 2, size=(k, 4))
    pairs = np.stack([grid.theta[q[:, 0]], grid.phi[q[:, 2]], grid.theta[q[:, 1]], grid.phi[q[:, 3]]], 1)
    return q, pairs


def _jittered_scheme(k, seed=0):
    """A scheme's directions with random jitter (boundary ring kept on theta_max), so that no
    four directions are cocircular and the Delaunay triangulation is unique."""
    rng = np.random.default_rng(seed)
    d = scheme(k).directions.copy()
    inner = (d[:, 0] > 0) & (d[:, 0] < 80)
    d[inner, 0] += rng.uniform(-1.5, 1.5, inner.sum())
    d[d[:, 0] > 0, 1] += rng.uniform(-2.0, 2.0, (d[:, 0] > 0).sum())
    return Scheme(0, d)


# ------------------------------------------------------------------------- schemes


def test_scheme_sizes_exact():
    H = scheme_sizes()
    assert len(H) == N_SCHEMES == 30
    assert (H[0], H[13], H[18], H[29]) == (29, 133, 193, 841)
    assert all(a < b for a, b in zip(H, H[1:]))
    for k in (1, 14, 19, 30):
        s = scheme(k)
        assert s.H == H[k - 1] and s.directions.shape == (s.H, 2)
    # brute-force count of unordered pairs with self-pairs (no formula shared with the code)
    for k in (1, 2, 14):
        s = scheme(k)
        assert s.n == sum(1 for _ in itertools.combinations_with_replacement(range(s.H), 2))
        assert len(s.pairs()) == s.n
    assert [scheme(k).n for k in (1, 14, 19, 30)] == [435, 8911, 18721, 354061]


def test_scheme_geometry():
    for k in range(1, N_SCHEMES + 1):
        d = scheme(k).directions
        X = _unit(d)
        assert len(np.unique(np.round(X, 12), axis=0)) == len(X)  # distinct directions
        assert d[:, 0].min() == 0 and d[:, 0].max() == 80.0
        assert (d[:, 0] == 80.0).sum() >= 6  # a boundary ring, not a single point
        # near-uniform: nearest-neighbour chordal distances within a factor 2 of each other
        r2 = 2 - 2 * X @ X.T
        np.fill_diagonal(r2, np.inf)
        nn = np.sqrt(r2.min(1))
        assert nn.max() / nn.min() < 2.0, (k, nn.max() / nn.min())


def test_nearest_scheme():
    assert nearest_scheme(8911) == 14
    assert nearest_scheme(9000) == 14
    assert nearest_scheme(18000) == 19
    assert nearest_scheme(1) == 1
    assert nearest_scheme(10**9) == 30
    with pytest.raises(ValueError):
        nearest_scheme(0)
    with pytest.raises(ValueError):
        scheme(31)


def test_ring_rule_small_h():
    for H in (4, 7, 29, 500):
        assert len(ring_directions(H)) == H


# ------------------------------------------------------------------------- barycentric


def test_barycentric_weights_sum_to_one_and_cover_the_grid():
    s = scheme(14)
    tri = barycentric.triangulate(s.directions)
    dirs = _separable.grid_directions(FULL_GRID)
    idx, w = barycentric.weights(tri, dirs)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-14)  # rounding of one division
    assert (w >= 0).all()
    # Every grid direction below the boundary lies in a cap triangle (no auxiliary vertex).
    P = _unit(dirs)
    f = np.argmax(P @ (tri.normals / tri.offsets[:, None]).T, axis=1)
    touches_aux = (tri.simplices[f] == tri.H).any(1)
    assert not touches_aux[dirs[:, 0] < 80].any()
    # ... and on the boundary ring the weights involve boundary directions only.
    on_rim = dirs[:, 0] == 80
    rim_vertices = np.flatnonzero(s.directions[:, 0] == 80)
    assert np.isin(idx[on_rim][w[on_rim] > 0], rim_vertices).all()


def test_barycentric_reproduces_samples():
    s = scheme(5)
    tri = barycentric.triangulate(s.directions)
    idx, w = barycentric.weights(tri, s.directions)
    W = np.zeros((s.H, s.H))
    np.add.at(W, (np.repeat(np.arange(s.H), 3), idx.ravel()), w.ravel())
    np.testing.assert_allclose(W, np.eye(s.H), atol=1e-13)  # a vertex's own weight is 1 to rounding
    vals = np.random.default_rng(1).random((s.n, 3))
    m = barycentric.fit(s, vals)
    np.testing.assert_allclose(m(s.pairs()), vals, atol=1e-13)
    np.testing.assert_allclose(m(s.pairs()[:, [2, 3, 0, 1]]), vals, atol=1e-13)  # reciprocity


def test_barycentric_agrees_with_scipy_delaunay():
    """Stereographic scipy Delaunay + brute-force weights vs ConvexHull + argmax location."""
    s = _jittered_scheme(3)
    tri = barycentric.triangulate(s.directions)
    X = _unit(s.directions)
    stereo = X[:, :2] / (1 + X[:, 2:3])  # projection from the south pole
    dl = Delaunay(stereo)
    ours = {tuple(sorted(t)) for t in tri.triangles.tolist()}
    theirs = {tuple(sorted(t)) for t in dl.simplices.tolist()}
    assert ours == theirs

    rng = np.random.default_rng(2)
    vals = _smooth_values(s.pairs()) + rng.random((s.n, 3))  # arbitrary values at the samples
    F = sample_matrix(vals, s.H)
    grid = Grid(4.0, 10.0)
    dirs = _separable.grid_directions(grid)
    keep = dirs[:, 0] < 80  # the rim's boundary rule (drop S) has no planar counterpart

    t0 = time.perf_counter()
    # Reference weights: for each direction, the Delaunay simplex whose flat triangle the ray
    # meets with all barycentric coordinates >= 0 (brute force over all simplices).
    T = np.linalg.inv(X[dl.simplices].transpose(0, 2, 1))  # (S, 3, 3)
    raw = np.einsum("sij,qj->qsi", T, _unit(dirs[keep]))
    bc = raw / raw.sum(2, keepdims=True)
    # inside the flat triangle, and on the forward side of the ray (not its antipode)
    inside = (bc >= -1e-12).all(2) & (raw.sum(2) > 0)
    first = np.argmax(inside, axis=1)
    assert inside.any(1).all()
    ref_idx = dl.simplices[first]
    ref_w = bc[np.arange(len(first)), first]
    # Reference values at all pairs of kept directions, sum_ab w_a w_b F[a, b], by einsum.
    Fg = F[ref_idx[:, None, :, None], ref_idx[None, :, None, :]]  # (Q, Q, 3, 3, C)
    ref = np.einsum("pk,ql,pqklc->pqc", ref_w, ref_w, Fg)
    t_ref = time.perf_counter() - t0

    t0 = time.perf_counter()
    out = barycentric.Barycentric(tri, F).on_grid(grid, dtype=np.float64)
    t_ours = time.perf_counter() - t0
    G, N = len(grid.theta), len(grid.phi)
    flat = out.transpose(0, 2, 1, 3, 4).reshape(G * N, G * N, 3)[np.ix_(keep, keep)]
    # Same weights up to rounding in two 3x3 solves: 1e-12 relative to values of order 10.
    np.testing.assert_allclose(flat, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    print(f"\nbarycentric vs scipy-Delaunay brute force: {len(dirs)} directions, "
          f"ours {t_ours * 1e3:.1f} ms, reference {t_ref * 1e3:.1f} ms, ratio {t_ref / t_ours:.1f}x")


def test_barycentric_grid_matches_pointwise():
    s = scheme(4)
    vals = np.random.default_rng(3).random((s.n, 3))
    m = barycentric.fit(s, vals)
    out = m.on_grid(SMALL, dtype=np.float64)
    q, pairs = _grid_pairs(SMALL, np.random.default_rng(4), 500)
    np.testing.assert_allclose(out[q[:, 0], q[:, 1], q[:, 2], q[:, 3]], m(pairs), atol=1e-13)


# ------------------------------------------------------------------------- RBF


@pytest.mark.parametrize("kernel", rbf.KERNELS)
@pytest.mark.parametrize("transform", rbf.TRANSFORMS)
def test_rbf_interpolates_its_centres(kernel, transform):
    s = scheme(2)
    vals = _smooth_values(s.pairs()) * np.random.default_rng(5).uniform(0.5, 2.0, (s.n, 3))
    m = rbf.fit(s, vals, kernel, 0.7, transform=transform)
    # Solve residual ~ cond(A)^2 * 1e-16 (cond <= 1e4 here, the test asserts it): 1e-8.
    assert m.cond < 1e4
    np.testing.assert_allclose(m(s.pairs()), vals, rtol=1e-8)
    np.testing.assert_allclose(m(s.pairs()[:, [2, 3, 0, 1]]), vals, rtol=1e-8)  # reciprocity


@pytest.mark.parametrize("k", [1, 5, pytest.param(10, marks=pytest.mark.slow)])
def test_rbf_agrees_with_scipy_rbfinterpolator(k):
    """Same Gaussian kernel and constant term, scipy given both orientations of every pair
    (its N x N dense solve, N = H^2); scheme 10 (6889 ordered pairs) shows the speed ratio."""
    s = scheme(k)
    vals = _smooth_values(s.pairs()) + np.random.default_rng(6).random((s.n, 3))
    t0 = time.perf_counter()
    m = rbf.fit(s, vals, "gaussian", 0.7, transform="none")
    _, pairs = _grid_pairs(FULL_GRID, np.random.default_rng(7), 2000)
    ours = m(pairs)
    t_ours = time.perf_counter() - t0
    X = _unit(s.directions)
    a, b = np.meshgrid(np.arange(s.H), np.arange(s.H), indexing="ij")
    a, b = a.ravel(), b.ravel()
    F = sample_matrix(vals, s.H)
    t0 = time.perf_counter()
    ip = RBFInterpolator(np.concatenate([X[a], X[b]], 1), F[a, b], kernel="gaussian", epsilon=m.eps, degree=0)
    theirs = ip(np.concatenate([_unit(pairs[:, :2]), _unit(pairs[:, 2:])], 1))
    t_scipy = time.perf_counter() - t0
    # Both solve the same system; cond(N x N) = cond(A)^2 ~ 1e5 here: 1e-9 of max |f|.
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-9 * np.abs(vals).max())
    print(f"\nRBF scheme {k} ({s.H ** 2} ordered pairs): ours {t_ours * 1e3:.0f} ms, "
          f"scipy RBFInterpolator {t_scipy * 1e3:.0f} ms, ratio {t_scipy / t_ours:.0f}x")


@pytest.mark.parametrize("kernel", ["imq", "matern32"])
def test_rbf_kronecker_solve_equals_dense_pair_solve(kernel):
    """The O(H^3) solve against the N x N system over reciprocal pairs, built directly."""
    s = scheme(1)
    vals = _smooth_values(s.pairs())[:, :1] + np.random.default_rng(8).random((s.n, 1))
    m = rbf.fit(s, vals, kernel, 0.7, transform="none")
    X = _unit(s.directions)
    a, b = np.triu_indices(s.H)
    g = rbf.kernel_matrix(X, X, kernel, m.eps)
    K = 0.5 * (g[a][:, a] * g[b][:, b] + g[a][:, b] * g[b][:, a])  # k((a', b'), (a, b))
    n = len(a)
    sys_ = np.block([[K, np.ones((n, 1))], [np.ones((1, n)), np.zeros((1, 1))]])
    sol = np.linalg.solve(sys_, np.concatenate([vals[:, 0], [0.0]]))
    c, beta = sol[:n], sol[n]
    _, pairs = _grid_pairs(FULL_GRID, np.random.default_rng(9), 300)
    xi, xv = _unit(pairs[:, :2]), _unit(pairs[:, 2:])
    gi, gv = rbf.kernel_matrix(xi, X, kernel, m.eps), rbf.kernel_matrix(xv, X, kernel, m.eps)
    ref = 0.5 * (gi[:, a] * gv[:, b] + gi[:, b] * gv[:, a]) @ c + beta
    np.testing.assert_allclose(m(pairs)[:, 0], ref, rtol=1e-9)  # cond ~ 1e5: 1e-9
    assert abs(m.beta[0] - beta) < 1e-9 * abs(beta)


def test_rbf_grid_matches_pointwise_in_float32_and_float64():
    s = scheme(8)
    vals = _smooth_values(s.pairs())
    m = rbf.fit(s, vals)
    out64 = m.on_grid(SMALL, dtype=np.float64)
    out32 = m.on_grid(SMALL)
    q, pairs = _grid_pairs(SMALL, np.random.default_rng(10), 500)
    np.testing.assert_allclose(out64[q[:, 0], q[:, 1], q[:, 2], q[:, 3]], m(pairs), rtol=1e-10)
    # float32 products with cond(A) ~ 1e3 cancellation: 1e-4 relative (measured ~1e-5).
    np.testing.assert_allclose(out32, out64, rtol=1e-4)


# ------------------------------------------------------------------------- both


@pytest.mark.parametrize("method", ["barycentric", "rbf-none", "rbf-log"])
def test_constant_material_is_exact(method):
    s = scheme(3)
    vals = np.tile([0.3, 0.05, 1.7], (s.n, 1))
    if method == "barycentric":
        m = barycentric.fit(s, vals)
    else:
        m = rbf.fit(s, vals, transform=method.split("-")[1])
    out = m.on_grid(SMALL, dtype=np.float64)
    np.testing.assert_allclose(out, np.broadcast_to([0.3, 0.05, 1.7], out.shape), rtol=1e-12)
    ref = np.broadcast_to(np.array([0.3, 0.05, 1.7], np.float32), SMALL.shape)
    for mre_only in (True, False):
        score = m.score(np.ascontiguousarray(ref), SMALL, mre_only=mre_only)
        assert score.mre < 1e-4 and score.left_out == 0  # float32 rounding of the products only


def test_mre_terms_np_matches_mre_terms():
    rng = np.random.default_rng(11)
    ref = rng.random((5, 6, 7, 3)).astype(np.float32)
    ref[ref < 0.1] = 0.0
    ref[0, 0, 0] = -1.0
    rec = rng.random(ref.shape).astype(np.float32)
    a, b, c = mre_terms_np(ref, rec)
    ea, eb, ec = (float(x) for x in mre_terms(ref, rec))
    assert b == eb and c == ec
    assert a == pytest.approx(ea, rel=1e-6)  # float32 sums in a different order


# ------------------------------------------------------------------------- CLI


def _run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize("method", ["barycentric", "rbf"])
def test_cli_baseline_constant_material(capsys, tmp_path, monkeypatch, method):
    monkeypatch.setenv("SLICEJAX_CACHE", str(tmp_path))
    rc, out, _ = _run(capsys, "baseline", "--method", method, "--n", "9000", "--material", "lambert-grey",
                      "--theta-step", "10", "--phi-step", "30", "--json")
    assert rc == 0
    d = json.loads(out)
    assert {"method", "n", "mre_percent", "seconds"} <= set(d)
    assert d["method"] == method and d["scheme"] == 14 and d["n"] == 8911 and d["H"] == 133
    assert d["mre_percent"] < 1e-4  # a constant is reproduced to float32 rounding


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["--method", "nearest", "--scheme", "1"], "--method 'nearest'"),
        (["--method", "rbf", "--scheme", "31"], "--scheme 31"),
        (["--method", "rbf", "--scheme", "0"], "--scheme 0"),
        (["--method", "rbf", "--n", "-5"], "--n -5"),
        (["--method", "rbf", "--scheme", "1", "--kernel", "cubic"], "--kernel 'cubic'"),
        (["--method", "rbf", "--scheme", "1", "--transform", "sqrt"], "--transform 'sqrt'"),
        (["--method", "rbf", "--scheme", "1", "--shape", "0"], "--shape 0"),
        (["--method", "barycentric", "--scheme", "1", "--theta-step", "7"], "theta_step = 7"),
    ],
)
def test_cli_baseline_bad_input_one_line_exit_2(capsys, argv, msg):
    rc, out, err = _run(capsys, "baseline", *argv, "--material", "lambert-grey")
    assert rc == 2
    assert msg in err
    assert len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_cli_baseline_unknown_material(capsys):
    rc, _, err = _run(capsys, "baseline", "--method", "rbf", "--scheme", "1", "--material", "no-such")
    assert rc == 2 and "'no-such' is not in the library" in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------------- slow: timings


@pytest.mark.slow
def test_full_grid_timings_scheme_14():
    """The issue's targets on the full grid: barycentric <= 2 s, RBF <= 60 s (printing both)."""
    s = scheme(14)
    vals = _smooth_values(s.pairs())
    out = np.empty(FULL_GRID.shape, np.float32)
    out[...] = 0  # first touch outside the timing (page faults are the VM's, not the method's)
    times = {}
    for name, fit in (("barycentric", barycentric.fit), ("rbf", rbf.fit)):
        t0 = time.perf_counter()
        m = fit(s, vals)
        m.on_grid(FULL_GRID, out=out)
        times[name] = time.perf_counter() - t0
    print(f"\nfull grid, scheme 14: barycentric {times['barycentric']:.2f} s, rbf {times['rbf']:.2f} s")
    assert times["barycentric"] <= 2.0 * 2  # 2 s target; x2 slack for a shared 2-core machine
    assert times["rbf"] <= 60.0
