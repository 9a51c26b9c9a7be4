"""The reconstruction contract (slicejax.methods): every method's grid is its values at the
grid's directions, its score is slicejax.metrics on that grid, and the registry builds each."""

import math

import numpy as np
import pytest

from slicejax import metrics
from slicejax.baselines import barycentric, rbf
from slicejax.grid import Grid
from slicejax.io.reference import tabulate
from slicejax.io.sources import resolve
from slicejax.methods import (
    METHODS,
    BRDFReconstruction,
    Reconstruction,
    Slices,
    build_method,
    register_method,
)
from slicejax.sampling import BudgetError

GRID = Grid(20.0, 60.0, 80.0)
N = 2211  # scheme 8's budget: above the slices placement's n0
OPTIONS = {"slices": {"transform": "log", "rel": 1e-4}, "ref2": {}, "barycentric": {"scheme": 3},
           "rbf": {"scheme": 3}, "brdf": {}}
# the slices are scored by the fused reconstruct-and-score kernel (float32 sums per slab)
TOL = {"slices": 1e-5, "ref2": 1e-5}


@pytest.fixture(scope="module")
def src():
    return resolve(material="kurt-fabric-green-silk")


@pytest.fixture(scope="module")
def ref(src):
    return tabulate(src.brdf, GRID)


@pytest.fixture(scope="module")
def built(src):
    return {name: build_method(name, src.brdf, N, **OPTIONS[name]) for name in OPTIONS}


def _grid_dirs(grid):
    return np.concatenate([grid.dirs_block(gi) for gi in range(len(grid.theta))])


def test_registry_builds_each(built):
    assert set(OPTIONS) <= set(METHODS)
    kinds = {"slices": Slices, "ref2": Slices, "barycentric": barycentric.Barycentric, "rbf": rbf.RBF,
             "brdf": BRDFReconstruction}
    for name, rec in built.items():
        assert isinstance(rec, Reconstruction) and isinstance(rec, kinds[name]), name
    assert built["slices"].placement.hv and not built["ref2"].placement.hv
    with pytest.raises(KeyError, match="not one of"):
        build_method("nope", None, N)


def test_slices_below_n0_is_a_budget_error(src):
    with pytest.raises(BudgetError):
        build_method("slices", src.brdf, 10)


@pytest.mark.parametrize("name", list(OPTIONS))
def test_on_grid_is_call_on_grid_directions(built, name):
    rec = built[name]
    grid = rec.on_grid(GRID)
    assert grid.shape == GRID.shape
    at = np.asarray(rec(_grid_dirs(GRID))).reshape(GRID.shape)
    if name == "brdf":
        np.testing.assert_array_equal(grid, at.astype(np.float32))  # stored as float32, as tabulate does
    elif name in ("barycentric", "rbf"):  # separable products; in float64 they match the pairs'
        np.testing.assert_allclose(rec.on_grid(GRID, dtype=np.float64), at, rtol=1e-9, atol=1e-12)
    else:  # the grid kernel's float32 arithmetic differs from the pointwise one's
        np.testing.assert_allclose(grid, at, rtol=2e-4, atol=1e-6 * np.abs(at).max())


@pytest.mark.parametrize("name", list(OPTIONS))
def test_score_is_metrics_on_grid(built, ref, name):
    rec = built[name]
    want = metrics.grid_score(ref, rec.on_grid(GRID), GRID.theta)
    for mre_only in (False, True):
        got = rec.score(ref, GRID, mre_only=mre_only)
        assert isinstance(got, metrics.Score)
        assert (got.n, got.left_out) == (want.n, want.left_out) and got.n + got.left_out == ref.size
        assert got.mre == pytest.approx(want.mre, rel=TOL.get(name, 0.0))
        assert math.isnan(got.se)
        if mre_only:
            assert math.isnan(got.log_rmse)
        else:
            assert got.log_rmse == want.log_rmse


def test_brdf_on_grid_is_the_reference(built, ref):
    np.testing.assert_array_equal(built["brdf"].on_grid(GRID), ref)
    s = built["brdf"].score(ref, GRID)
    assert s.mre == 0.0 and s.log_rmse == 0.0


def test_register_method(src):
    @register_method("test-constant")
    def _constant(brdf, n=None, *, value=1.0):
        return _Constant(value)

    try:
        rec = build_method("test-constant", src.brdf, value=0.5)
        assert np.all(rec.on_grid(GRID) == 0.5)
        ref = np.ones(GRID.shape, np.float32)
        assert rec.score(ref, GRID).mre == pytest.approx(50.0)
    finally:
        METHODS.pop("test-constant")


class _Constant(Reconstruction):
    value: float

    def __call__(self, dirs):
        return np.full((len(dirs), 3), self.value, np.float32)


def test_subset_and_point_mre_agree_on_the_estimate():
    rng = np.random.default_rng(3)
    ref = rng.uniform(-0.1, 2.0, (400, 3))
    rec = rng.uniform(0.0, 2.0, (400, 3))
    mre, se = (float(x) for x in metrics.subset_mre(ref, rec))
    p = metrics.point_mre_np(ref, rec)
    assert mre == pytest.approx(p.mre, rel=1e-5)
    assert p.mre == pytest.approx(metrics.mre_percent_np(ref, rec), rel=1e-12)
    assert p.n + p.left_out == ref.size and p.left_out == int((ref <= 0).sum())
    assert se > 0 and p.se > 0


@pytest.mark.parametrize("name", ["barycentric", "rbf"])
def test_baseline_streamed_mre_is_the_dense_one_with_left_out_values(built, ref, name):
    dark = ref.copy()
    dark[:, :, 0] = 0.0  # phi_i = 0: left out
    a, b = built[name].score(dark, GRID, mre_only=True), built[name].score(dark, GRID)
    assert a.left_out == dark[:, :, 0].size and (a.mre, a.n, a.left_out) == (b.mre, b.n, b.left_out)
