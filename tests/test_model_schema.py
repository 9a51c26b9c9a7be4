"""Model schemas (slicejax.models.schema): a model declared in one place registers itself and
works with everything that reads the schema: make_model, the fit's layout and starts, and
the placement study's lobe padding. The toy model below lives only in this file.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import Array, Float

from slicejax import defaults
from slicejax.brdf import BRDF, evaluate, local_vectors
from slicejax.fit import _fit as F
from slicejax.fit import fit, layout_for
from slicejax.models import MODELS, Kurt, Ward, fit_models, half_vector_geometry, make_model, param_bounds
from slicejax.models.kurt import _as_float
from slicejax.models.schema import (
    ALBEDO,
    UNIT,
    WIDTH,
    Interval,
    Param,
    Schema,
    lobe_count,
    pad_lobes,
    register,
)


class Toy(BRDF):
    """f = kd/π + Σ_l w_l exp(−((H_x/sx)² + (H_y/sy)²)/H_z²): a Gaussian-lobe toy."""

    SCHEMA: ClassVar[Schema] = Schema(
        {
            "kd": Param(UNIT),
            "w": Param(Interval(0.0, 5.0), ("log", 0.1, 2.0), 0.5, lobe=True, weight=True),
            "sx": Param(WIDTH, ("log", 0.05, 0.5), 0.2, lobe=True, shape=True),
            "sy": Param(WIDTH, ("log", 0.05, 0.5), 0.2, lobe=True, shape=True),
        },
        axes=("sx", "sy"),
    )

    kd: Float[Array, "3"] = eqx.field(converter=_as_float)
    w: Float[Array, "L 3"] = eqx.field(converter=_as_float)
    sx: Float[Array, "L 3"] = eqx.field(converter=_as_float)
    sy: Float[Array, "L 3"] = eqx.field(converter=_as_float)
    gamma: Float[Array, ""] = eqx.field(converter=_as_float, default=0.0)

    def __call__(self, dirs):
        wi, wv = local_vectors(dirs, self.gamma)
        g = half_vector_geometry(wi, wv)
        e = ((g.H[0] / self.sx) ** 2 + (g.H[1] / self.sy) ** 2) / (g.hz * g.hz)
        f = self.kd / jnp.pi + jnp.sum(self.w * jnp.exp(-e), axis=-2)
        return jnp.where(g.above, f, 0.0)


TOY_1 = {"kd": [0.2, 0.3, 0.4], "lobes": [{"w": 1.0, "sx": 0.1, "sy": 0.3}]}
TOY_2 = {"kd": 0.1, "lobes": [{"w": 0.5, "sx": 0.2, "sy": 0.2}, {"w": [1, 2, 3], "sx": 0.05, "sy": 0.4}]}


@pytest.fixture
def toy():
    """The toy, registered for one test at a time (other tests see the library's models)."""
    register("toy", Toy)
    yield "toy"
    MODELS.pop("toy")


def _dirs(n=64, seed=0):
    return np.random.default_rng(seed).uniform([0, 0, 0, 0], [85, 360, 85, 360], (n, 4))


def test_toy_registers_and_evaluates(toy):
    assert toy in MODELS and toy in fit_models()
    assert list(param_bounds(toy)) == ["kd", "w", "sx", "sy", "gamma_deg"]
    m = make_model(toy, TOY_2, 30.0)
    assert isinstance(m, Toy) and m.w.shape == (2, 3) and m.kd.shape == (3,)
    d = _dirs()
    got = evaluate(m, d)
    # independent NumPy evaluation of the toy's formula
    r = np.deg2rad(d)
    g = np.deg2rad(30.0)

    def vec(t, p):
        return np.stack([np.sin(t) * np.cos(p - g), np.sin(t) * np.sin(p - g), np.cos(t)], -1)

    H = vec(r[:, 0], r[:, 1]) + vec(r[:, 2], r[:, 3])
    want = np.full((len(d), 3), 0.1 / np.pi)
    for w, sx, sy in [(0.5, 0.2, 0.2), (np.array([1.0, 2.0, 3.0]), 0.05, 0.4)]:
        e = ((H[:, 0] / sx) ** 2 + (H[:, 1] / sy) ** 2) / H[:, 2] ** 2
        want = want + np.asarray(w) * np.exp(-e)[:, None]
    np.testing.assert_allclose(got, want, rtol=1e-12)  # float64 (conftest): rounding only
    with pytest.raises(ValueError, match=r"missing key params.lobes\[0\].sy"):
        from slicejax.models import normalize_params

        normalize_params(toy, {"kd": 0.1, "lobes": [{"w": 1, "sx": 0.1}]}, prefix="params.")


def test_toy_layout_and_one_fit_step(toy):
    lay = layout_for(toy, lobes=2, shared_shape=True, free_gamma=True)
    assert lay.names[:3] == ("kd.r", "kd.g", "kd.b")
    assert lay.names[3:8] == ("lobes[0].w.r", "lobes[0].w.g", "lobes[0].w.b", "lobes[0].sx", "lobes[0].sy")
    assert lay.names[-1] == "gamma_deg" and lay.size == 3 + 2 * 5 + 1
    d = _dirs(200, 1)
    v = evaluate(make_model(toy, TOY_1, 0.0), d)
    res = fit(d, v, toy, starts=2, seed=0, max_steps=1, explore_steps=1)
    assert res.iterations == 1 and len(res.start_losses) == 2 and np.isfinite(res.loss)
    assert set(res.params) == {"kd", "lobes"} and set(res.params["lobes"][0]) == {"w", "sx", "sy"}
    assert isinstance(res.brdf, Toy)
    # the first start is the schema's typical value (inside the bounds)
    x0 = np.asarray(F.to_physical(res.layout, jnp.asarray(F.initial_points(res.layout, F.prepare_data(d, v), 2, 0))))
    assert x0[0, res.layout.names.index("lobes[0].w.r")] == pytest.approx(0.5)


def test_toy_pads_exactly(toy):
    from slicejax.study import placement as pl

    one, two = make_model(toy, TOY_1), make_model(toy, TOY_2)
    assert (lobe_count(one), lobe_count(two)) == (1, 2)
    padded = pad_lobes(one, 3)
    assert lobe_count(padded) == 3 and np.all(np.asarray(padded.w[1:]) == 0)
    d = jnp.asarray(np.deg2rad(_dirs()))
    f = jax.jit(lambda b, d: jax.vmap(b)(d))
    np.testing.assert_array_equal(np.asarray(f(one, d)), np.asarray(f(padded, d)))  # + 0.0: exact
    specs = [dict(name=n, model=toy, params=p, gamma_deg=0.0, source="test", description="")
             for n, p in (("a", TOY_1), ("b", TOY_2))]
    (pos, stacked), = pl._brdf_groups(specs, [0, 1])
    assert pos == [0, 1] and stacked.w.shape == (2, 2, 3)


def test_library_schemas_match_their_classes():
    # the CLI's JAX-free copy of the fittable names agrees with what the models declare
    assert defaults.FIT_MODELS == fit_models() == ("kurt", "ward", "ward-duer", "ward-gmd")
    for name, spec in MODELS.items():
        fields = {f.name for f in dataclasses.fields(spec.cls)}
        assert fields == {*spec.schema.params, "gamma", *spec.static}, name
        for key, p in spec.schema.params.items():
            if p.start != ALBEDO:
                kind, lo, hi = p.start
                assert p.bounds.contains(lo) and p.bounds.contains(hi) and lo <= p.typical <= hi, (name, key)
    assert Kurt.SCHEMA.axes == ("mx", "my") and Ward.SCHEMA.axes == ("ax", "ay")
    assert [k for k, p in Kurt.SCHEMA.params.items() if p.shape] == ["mx", "my", "alpha"]


def test_register_rejects_a_mismatch():
    class Bad(Toy):
        extra: Float[Array, "3"] = eqx.field(converter=_as_float, default=0.0)

    with pytest.raises(TypeError, match="are not its schema's"):
        register("bad", Bad)
    with pytest.raises(ValueError, match="taken by Kurt"):
        register("kurt", Toy)
    with pytest.raises(ValueError, match="exactly one per-lobe weight"):
        Schema({"kd": Param(UNIT), "s": Param(WIDTH, ("log", 0.1, 0.5), 0.2, lobe=True)})
    assert "bad" not in MODELS
