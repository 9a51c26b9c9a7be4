"""The placement objective beyond elevations (slicejax.optimise.PlacementObjective): phi_0 and
theta_max as free variables, checked against a rebuilt structure and central differences, and
jit/vmap over materials against a Python loop."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from slicejax import reconstruct as R
from slicejax import sampling as S
from slicejax.metrics import mre_percent
from slicejax.optimise import (
    PlacementObjective,
    elevation_objective,
    make_bounds,
    minimise_placement,
    params_from_placement,
    placement_from_params,
    stack_materials,
)
from slicejax.slices import Placement, build_structure

jax.config.update("jax_enable_x64", True)


class _Lobe(eqx.Module):
    """An anisotropic lobe with parameters (radians in), so materials differ and stack."""

    sharp: jnp.ndarray
    tint: jnp.ndarray

    def __call__(self, d):
        ti, pi, tv, pv = d[0], d[1], d[2], d[3]
        wi = jnp.stack([jnp.sin(ti) * jnp.cos(pi), jnp.sin(ti) * jnp.sin(pi), jnp.cos(ti)])
        wv = jnp.stack([jnp.sin(tv) * jnp.cos(pv), jnp.sin(tv) * jnp.sin(pv), jnp.cos(tv)])
        c = jnp.sum(wi * jnp.array([-1.0, -1.0, 1.0]) * wv)
        lobe = 3.0 * jnp.exp(-(1.0 - c) * self.sharp * (1.0 + 0.5 * jnp.cos(2.0 * pi)))
        return (0.1 + lobe) * self.tint


LOBES = [_Lobe(jnp.asarray(s), jnp.asarray(t)) for s, t in
         ((20.0, [1.0, 0.6, 0.3]), (8.0, [0.5, 0.7, 0.9]), (35.0, [0.9, 0.9, 0.8]))]


def _queries(n=200, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(0, 80, n), rng.uniform(0, 360, n), rng.uniform(0, 80, n),
                     rng.uniform(0, 360, n)], 1)


def _acquire(st, brdf, extra=300):
    n = st.n0 + extra
    vals = jax.vmap(brdf)(jnp.deg2rad(jnp.asarray(st.dirs)))
    s = S.run_jit(S.Sampler(S.geometry(st), jnp.asarray(S.schedule(n, st.n0)), jnp.asarray(n, jnp.int32)), vals)
    return s.measured


def _fd(f, x, name, eps=1e-5):
    v = x[name]
    out = []
    for i in range(v.size):
        e = jnp.zeros(v.size).at[i].set(eps).reshape(v.shape)
        out.append((float(f({**x, name: v + e})) - float(f({**x, name: v - e}))) / (2 * eps))
    return np.asarray(out)


def test_elevations_only_equals_elevation_objective():
    st = build_structure(Placement.from_elevations([0, 14, 36, 60, 80], 180))
    q = _queries()
    m = _acquire(st, LOBES[0], 100)
    f, x0 = elevation_objective(st, m, LOBES[0], q, "pchip")
    po = PlacementObjective(st, q, "pchip")
    rec = po.material(LOBES[0], m)
    x = {"elevations": x0 + jnp.asarray([0.3, -0.2, 0.1])}
    np.testing.assert_allclose(float(po.value(x, rec)), float(f(x["elevations"])), rtol=1e-12)
    g = jax.grad(po.value)(x, rec)["elevations"]
    np.testing.assert_allclose(np.asarray(g), np.asarray(jax.grad(f)(x["elevations"])), rtol=1e-10)


def test_phi0_and_theta_max_follow_a_rebuilt_structure(interp="pchip"):
    """A small move of phi_0 and theta_max gives the MRE of the structure rebuilt there (same
    lattice sample ids, so the same selection), and the gradient matches central differences."""
    pl = Placement.from_elevations([0, 14, 36, 60, 80], 90, phi_0=4.0)
    st = build_structure(pl)
    q = _queries()
    brdf = LOBES[0]
    m = _acquire(st, brdf)
    po = PlacementObjective(st, q, interp, free=("elevations", "phi_0", "theta_max"))
    rec = po.material(brdf, m)
    x0 = po.x0()
    ref = np.asarray(jax.vmap(brdf)(jnp.deg2rad(jnp.asarray(q))))

    def rebuilt(elev, phi_0):
        s2 = build_structure(Placement.from_elevations(elev, 90, phi_0=phi_0))
        assert s2.n_samples == st.n_samples and np.array_equal(s2.keys, st.keys)
        vals = jax.vmap(brdf)(jnp.deg2rad(jnp.asarray(s2.dirs)))
        return float(mre_percent(ref, R.reconstruct_points(s2, m, vals, q, interp)))

    np.testing.assert_allclose(float(po.value(x0, rec)), rebuilt([0, 14, 36, 60, 80], 4.0), rtol=1e-10)
    x1 = {"elevations": x0["elevations"], "phi_0": x0["phi_0"] + 0.002, "theta_max": x0["theta_max"] + 0.003}
    np.testing.assert_allclose(float(po.value(x1, rec)), rebuilt([0, 14, 36, 60, 80.003], 4.002), rtol=1e-9)
    f = jax.jit(lambda x: po.value(x, rec))
    g = jax.jit(jax.grad(f))(x0)
    for name in ("elevations", "phi_0", "theta_max"):
        fd = _fd(f, x0, name)
        assert np.all(np.abs(fd) > 1e-4), name  # the variable matters
        np.testing.assert_allclose(np.ravel(g[name]), fd, rtol=1e-5, atol=1e-8, err_msg=name)


def test_vmap_over_materials_equals_a_loop():
    """The objective batched over stacked materials (each with its own selection, padded to one
    length) gives the per-material values and the gradient of a Python loop, under jit."""
    st = build_structure(Placement.from_elevations([0, 14, 36, 60, 80], 90, phi_0=4.0))
    q = _queries(150, 1)
    po = PlacementObjective(st, q, "pchip", free=("elevations", "phi_0", "theta_max"), transform_kind="log")
    from slicejax.transform import ValueTransform

    sel = [_acquire(st, b, 200 + 50 * i) for i, b in enumerate(LOBES)]
    length = max(int(np.sum(m)) for m in sel)
    tfs = [ValueTransform(jnp.full(3, 1e-3 * (i + 1)), "log") for i in range(len(LOBES))]
    recs = [po.material(b, m, tf, length=length) for b, m, tf in zip(LOBES, sel, tfs)]
    own = [po.material(b, m, tf) for b, m, tf in zip(LOBES, sel, tfs)]  # unpadded
    stacked = stack_materials(recs)
    x = {"elevations": po.x0()["elevations"] + 0.2, "phi_0": po.x0()["phi_0"] + 0.1, "theta_max": po.x0()["theta_max"]}

    def loop(x):
        return jnp.mean(jnp.log(jnp.stack([po.value(x, r) for r in own])))

    def batched(x):
        return jnp.mean(jnp.log(po.batched(x, stacked)))

    np.testing.assert_allclose(np.asarray(jax.jit(lambda x, b: po.batched(x, b))(x, stacked)),
                               [float(po.value(x, r)) for r in own], rtol=1e-12)
    gl, gb = jax.jit(jax.grad(loop))(x), jax.jit(jax.grad(batched))(x)
    for k in x:
        np.testing.assert_allclose(np.asarray(gb[k]), np.asarray(gl[k]), rtol=1e-8, atol=1e-12, err_msg=k)


def test_free_names_are_checked():
    st = build_structure(Placement.from_elevations([0, 40, 80], 90))
    with pytest.raises(ValueError, match="free"):
        PlacementObjective(st, _queries(10), free=("e_s",))


class _Bowl(eqx.Module):
    """Stands in for a PlacementObjective: 'materials' (their scales the batch) whose MREs are
    smallest at ``target`` (the last one at ``other``)."""

    elev0: jnp.ndarray
    target: jnp.ndarray
    other: jnp.ndarray

    def x0(self):
        return {"elevations": self.elev0[1:-1]}

    def batched(self, x, scales):
        e = x["elevations"]
        return 5.0 + scales * jnp.stack([jnp.sum((e - self.target) ** 2)] * 2 + [jnp.sum((e - self.other) ** 2)])


@pytest.mark.parametrize("solver", ["bfgs", "nonlinear-cg"])
def test_minimiser_finds_the_optimum_of_a_smooth_objective(solver):
    """Two weighted 'materials' smallest at the same increasing elevations; a third, weighted
    0, elsewhere is left out."""
    target = jnp.array([10.0, 35.0, 62.0])
    po = _Bowl(jnp.array([0.0, 20.0, 40.0, 60.0, 80.0]), target, jnp.array([30.0, 50.0, 70.0]))
    scales, w = jnp.array([0.1, 0.3, 1.0]), jnp.array([1.0, 1.0, 0.0])
    x, steps = minimise_placement(po, scales, w, make_bounds(80.0, 2.0), max_steps=200, solver=solver)
    np.testing.assert_allclose(np.asarray(x["elevations"]), np.asarray(target), atol=0.05)
    assert 0 < steps <= 200
    with pytest.raises(ValueError, match="solver"):
        minimise_placement(po, scales, w, make_bounds(80.0, 2.0), solver="adam")


@pytest.mark.parametrize("top", [70.0, 89.0])
def test_theta_max_on_a_bound_has_finite_parameters(top):
    """A theta_max rounded onto its range's bound maps to a finite parameter, back near it."""
    b = make_bounds(80.0, 2.0, (70.0, 89.0))
    u = params_from_placement({"theta_max": jnp.asarray(top), "elevations": jnp.array([20.0, 40.0, 60.0])}, b)
    assert np.isfinite(float(u["theta_max"]))
    np.testing.assert_allclose(float(placement_from_params(u, b)["theta_max"]), top, atol=1e-4)


def test_held_elevations_bound_a_free_theta_max():
    """theta_max free with the elevations held stays above the last interior one + min_gap."""
    b = make_bounds(80.0, 2.0, (70.0, 89.0), held_elevations=[0.0, 40.0, 75.0, 80.0])
    assert float(b.lo) == 77.0 and float(b.hi) == 89.0
    assert float(placement_from_params({"theta_max": jnp.asarray(-50.0)}, b)["theta_max"]) >= 77.0
    assert float(make_bounds(80.0, 2.0, (70.0, 89.0), held_elevations=[0.0, 40.0, 64.0, 80.0]).lo) == 70.0
    with pytest.raises(ValueError, match="theta_max_range"):
        make_bounds(80.0, 2.0, (70.0, 79.0), held_elevations=[0.0, 40.0, 78.0, 80.0])
