"""A differentiable placement objective (issue 17, first part): the MRE at a set of query
points as a function of a placement's interior elevations, with the sampler's discrete
choices held fixed.

Held fixed (the selection, no gradient): which samples are measured (a sampler state's
``measured`` mask, sample ids being lattice positions that survive a move of the
elevations), every index the reconstruction picks (the elevation bracket of each query
theta, the slice cells, the grid intervals along slices) and the transform's offset.
Differentiable: the positions of the samples (theta of the grid position ``j`` of interval
``k`` is ``E_k + (E_{k+1} - E_k) j / 2**L``), their values from the model at the moved
positions, the horizontal slices' knots and the elevation weights ``z = (theta - E_a) /
(E_{a+1} - E_a)`` of the 4D formula. The objective is then piecewise smooth in the interior
elevations, and its gradient is exact wherever a small move changes no selection (tested
against central finite differences in tests/test_placements.py).

Pure JAX once built: :func:`elevation_objective` (the MRE at query points, by the pointwise
formula: a seeded grid subset as the placement study's subset mode) and :func:`grid_objective`
(the MRE on a whole grid, by the gather kernel) precompute the fixed part on the host and
return ``f(interior) -> MRE %``, to be jitted and differentiated (``jax.grad(f)``).
:class:`PlacementObjective` also frees phi_0 and theta_max and takes each material as an
argument, so that materials batch with ``jax.vmap`` (:func:`stack_materials`) and
:func:`minimise_placement` compiles once per shape (docs/optimise.md).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from slicejax.brdf import BRDF
from slicejax.defaults import DEFAULT_INTERP
from slicejax.grid import Grid
from slicejax.metrics import mre_percent
from slicejax.reconstruct import gather
from slicejax.reconstruct.lattice import brackets
from slicejax.reconstruct.ongrid import recon_geometry
from slicejax.reconstruct.pointwise import PointGeometry, _reconstruct_at, point_geometry
from slicejax.reconstruct.tables import slice_tables
from slicejax.slices import SliceStructure
from slicejax.transform import ValueTransform

__all__ = ["elevation_objective", "grid_objective", "interior_from_logits", "logits_from_interior",
           "MaterialBatch", "PlacementObjective", "FREE_VARIABLES", "stack_materials",
           "minimise_placement", "make_bounds",
           "placement_from_params", "params_from_placement", "weighted_values", "sample_theta_indices",
           "theta_positions"]

# the untransformed method: ValueTransform's "none" returns its input as it is
_IDENTITY = ValueTransform(np.zeros(3, np.float32), "none")


def sample_theta_indices(structure: SliceStructure) -> tuple[np.ndarray, np.ndarray]:
    """(theta_i, theta_v) indices into ``h_t`` of every sample (U,), decoded from its key."""
    n_phi, M_h = structure.az_t.shape[0], structure.h_t.shape[0]
    r = structure.keys // n_phi
    tv = r % M_h
    ti = (r // M_h) // n_phi
    return ti.astype(np.int32), tv.astype(np.int32)


def theta_positions(elev: jnp.ndarray, h_level: int, M_h: int) -> jnp.ndarray:
    """The horizontal grid ``h_t`` (M_h,) of elevations ``elev``, as build_structure forms it:
    each elevation interval split into h_level equal steps, then the last elevation."""
    idx = np.arange(M_h - 1)
    k, j = idx // h_level, idx % h_level
    inner = elev[k] + (elev[k + 1] - elev[k]) * j / h_level
    return jnp.concatenate([inner, elev[-1:]])


class _Moving:
    """What follows the interior elevations: the elevations themselves, the horizontal grid
    and the measured samples' positions and model values (host part fixed at build)."""

    def __init__(self, st: SliceStructure, measured, brdf: BRDF):
        elev0 = np.asarray(st.elev, np.float64)
        if len(elev0) < 3:
            raise ValueError("the placement has no interior elevation to move")
        self.elev0 = elev0
        ti, tv = sample_theta_indices(st)
        self.ids = np.flatnonzero(np.asarray(measured))
        self.phi = st.dirs[self.ids][:, [1, 3]]
        self.ti, self.tv = ti[self.ids], tv[self.ids]
        self.M_h, self.h_level, self.U = st.h_t.shape[0], st.h_level, st.n_samples
        self.brdf = brdf

    def __call__(self, interior):
        lo, hi = (jnp.asarray(e, interior.dtype) for e in (self.elev0[:1], self.elev0[-1:]))
        elev = jnp.concatenate([lo, interior, hi])
        h_t = theta_positions(elev, self.h_level, self.M_h)
        d = jnp.stack([h_t[self.ti], self.phi[:, 0], h_t[self.tv], self.phi[:, 1]], 1)
        vals = jax.vmap(self.brdf)(jnp.deg2rad(d))
        values = jnp.zeros((self.U, 3), vals.dtype).at[self.ids].set(vals)
        return elev, h_t, values


def _weight(theta, elev, a):
    """The elevation weight of each theta in its held bracket a."""
    return (theta - elev[a]) / (elev[a + 1] - elev[a])


def elevation_objective(structure: SliceStructure, measured, brdf: BRDF, query_dirs,
                        interp: str = DEFAULT_INTERP, transform: ValueTransform | None = None,
                        ref=None):
    """The MRE at query direction pairs as a function of the interior elevations.

    Args:
        structure: the placement's slice structure (its elevations are the starting point).
        measured: (U,) the sampler's selection, held fixed.
        brdf: the material (a JAX model: values at moved sample positions are differentiable).
        query_dirs: (Q, 4) direction pairs in degrees where the MRE is taken (e.g. a seeded
            grid subset, :func:`slicejax.grid.subset_points`, or the whole grid).
        interp: "linear" or "pchip".
        transform: interpolate in this value domain (its offset held fixed).
        ref: (Q, 3) reference values (default: the model at the query points).

    Returns:
        ``(f, x0)``: ``f(interior) -> MRE %``, pure JAX; ``x0`` the structure's interior
        elevations, where ``f`` equals the pointwise reconstruction's MRE.
    """
    st = structure
    mv = _Moving(st, measured, brdf)
    q = np.asarray(query_dirs, np.float64).reshape(-1, 4)
    pg = point_geometry(st, q)
    a, _ = brackets(q[:, 0], mv.elev0)  # held: the bracket of each query theta
    b, _ = brackets(q[:, 2], mv.elev0)
    th_i = np.clip(q[:, 0], mv.elev0[0], mv.elev0[-1])
    th_v = np.clip(q[:, 2], mv.elev0[0], mv.elev0[-1])
    if ref is None:
        ref = jax.vmap(brdf)(jnp.deg2rad(jnp.asarray(q)))
    ref = jnp.asarray(ref)
    measured = jnp.asarray(measured)
    tf = transform or _IDENTITY

    def f(interior):
        elev, h_t, values = mv(interior)
        z, w = _weight(th_i, elev, a), _weight(th_v, elev, b)
        w_sub = jnp.stack([(1 - z) * (1 - w), (1 - z) * w, z * (1 - w), z * w])
        g = eqx.tree_at(lambda p: (p.w_sub, p.w_z, p.w_w), pg, (w_sub, jnp.stack([1 - z, z]), jnp.stack([1 - w, w])))
        if g.hv:
            g = eqx.tree_at(lambda p: p.h_t, g, h_t)
        rec = tf.inverse(_reconstruct_at(g, measured, tf.forward(values), interp))
        return mre_percent(ref, rec)

    return f, jnp.asarray(mv.elev0[1:-1])


def grid_objective(structure: SliceStructure, measured, brdf: BRDF, grid: Grid, ref,
                   interp: str = DEFAULT_INTERP, transform: ValueTransform | None = None):
    """The full-grid MRE as a function of the interior elevations, by the gather kernel
    (its grid intervals along the horizontal slices and the elevation brackets of the grid's
    thetas held); arguments as :func:`elevation_objective`, ``ref`` the reference on the
    grid [theta_i, theta_v, phi_i, phi_v, 3]. Returns ``(f, x0)``; at ``x0`` ``f`` is the
    gather kernel's :func:`~slicejax.reconstruct.grid_mre`."""
    st = structure
    mv = _Moving(st, measured, brdf)
    rg = recon_geometry(st, grid)
    sg, gg = rg.slices, rg.gather
    G, N = len(grid.theta), len(grid.phi)
    ref = jnp.asarray(ref).reshape(G, G, N * N, 3)
    ok = ref > 0
    n_ok = ok.sum(axis=(2, 3), dtype=jnp.int32)
    gref = gather.GatherReference(ref, n_ok, N * N * 3 - n_ok)
    th_a = np.asarray(sg.th_a)
    theta = np.clip(grid.theta, mv.elev0[0], mv.elev0[-1])
    measured = jnp.asarray(measured)
    tf = transform or _IDENTITY

    def f(interior):
        elev, h_t, values = mv(interior)
        g = eqx.tree_at(lambda s: s.th_z, sg, _weight(theta, elev, th_a))
        if g.hv:
            g = eqx.tree_at(lambda s: s.h_t, g, h_t)
        tabs = slice_tables(g, measured, tf.forward(values), interp)
        s = gather.relative_errors(g, gg, tabs, gref, tf)
        return 100.0 * s.sum() / jnp.maximum(n_ok.sum(), 1).astype(s.dtype)

    return f, jnp.asarray(mv.elev0[1:-1])


# --------------------------------------------------------------------------- beyond elevations

#: the placement's continuous variables a :class:`PlacementObjective` may free
FREE_VARIABLES = ("elevations", "phi_0", "theta_max")


class _Material(eqx.Module):
    """One training material's share of a :class:`PlacementObjective`: its model, its held
    selection (``ids``: the measured sample ids, padded with U to a common length so that
    materials stack), its transform's offset and its reference at the query points."""

    brdf: BRDF
    measured: jnp.ndarray
    ids: jnp.ndarray
    offset: jnp.ndarray
    ref: jnp.ndarray


class MaterialBatch(eqx.Module):
    """Material records stacked for ``jax.vmap``: one stack per group of alike models (same
    class and parameter shapes, e.g. Kurt models with one or two lobes), ``order`` mapping
    the concatenated groups back to the records' order."""

    groups: tuple
    order: jnp.ndarray


def _shape_key(m: _Material):
    leaves, tree = jax.tree.flatten(m)
    return str(tree), tuple(jnp.shape(x) for x in leaves)


def stack_materials(materials) -> MaterialBatch:
    """Stack :class:`_Material` records (selections padded to one length) for
    :meth:`PlacementObjective.batched`, grouping records whose models are alike."""
    keys: dict = {}
    for i, m in enumerate(materials):
        keys.setdefault(_shape_key(m), []).append(i)
    idx = list(keys.values())
    groups = tuple(jax.tree.map(lambda *xs: jnp.stack(xs), *[materials[i] for i in g]) for g in idx)
    flat = [i for g in idx for i in g]
    return MaterialBatch(groups, jnp.asarray(np.argsort(flat), jnp.int32))


class PlacementObjective(eqx.Module):
    """The MRE at query direction pairs as a function of a placement's continuous variables
    (:data:`FREE_VARIABLES`), each material's selection held fixed, one structure shared by
    all materials.

    Beyond :func:`elevation_objective` (same held choices): ``phi_0`` rotates every sample's
    azimuths (phi = 0 at theta = 0 stays) and moves each query within its held lattice cell
    (the lattice coordinate ``w = phi_i + phi_v`` shifts by ``-2 phi_0``, ``u = phi_v - phi_i``
    does not: the diagonal weight and the axial slices' targets move, the axial weight and the
    diagonal targets stay); ``theta_max`` moves the last elevation, the last interval's
    horizontal positions and the clip of the query thetas (queries above theta_max take the
    value at theta_max).

    A pytree (the held geometry its leaves), so a jitted function taking it as an argument
    is compiled once for every structure of the same shapes. ``value(x, m)`` is the MRE % of
    material record ``m`` at variables ``x`` (a dict over the free names); :meth:`x0` the
    structure's own variables, where it equals the pointwise reconstruction's MRE. Build
    records with :meth:`material`, batch them with :func:`stack_materials`
    (:meth:`batched`).
    """

    pg: PointGeometry
    q: jnp.ndarray
    a: jnp.ndarray
    b: jnp.ndarray
    ti: jnp.ndarray
    tv: jnp.ndarray
    phi: jnp.ndarray
    elev0: jnp.ndarray
    phi00: jnp.ndarray
    free: tuple = eqx.field(static=True)
    interp: str = eqx.field(static=True)
    kind: str = eqx.field(static=True)
    h_level: int = eqx.field(static=True)
    M_h: int = eqx.field(static=True)
    U: int = eqx.field(static=True)
    a_s: float = eqx.field(static=True)

    def __init__(self, structure: SliceStructure, query_dirs, interp: str = DEFAULT_INTERP,
                 free=("elevations",), transform_kind: str = "none"):
        free = tuple(free)
        bad = [v for v in free if v not in FREE_VARIABLES]
        if bad or not free:
            raise ValueError(f"free = {list(free)}: name some of {list(FREE_VARIABLES)}")
        st = structure
        elev0 = np.asarray(st.elev, np.float64)
        if "elevations" in free and len(elev0) < 3:
            raise ValueError("the placement has no interior elevation to move")
        self.free, self.interp, self.kind = free, interp, transform_kind
        ti, tv = sample_theta_indices(st)
        self.ti, self.tv = jnp.asarray(ti), jnp.asarray(tv)
        self.phi = jnp.asarray(st.dirs[:, [1, 3]])
        self.M_h, self.h_level, self.U = int(st.h_t.shape[0]), int(st.h_level), int(st.n_samples)
        q = np.asarray(query_dirs, np.float64).reshape(-1, 4)
        self.q = jnp.asarray(q)
        self.pg = point_geometry(st, q)
        self.a = jnp.asarray(brackets(q[:, 0], elev0)[0])  # held: the bracket of each query theta
        self.b = jnp.asarray(brackets(q[:, 2], elev0)[0])
        self.a_s = float(st.placement.a_s)
        self.elev0, self.phi00 = jnp.asarray(elev0), jnp.asarray(float(st.placement.phi_0))

    def x0(self) -> dict:
        """The structure's own values of the free variables."""
        x = {"elevations": self.elev0[1:-1], "phi_0": self.phi00, "theta_max": self.elev0[-1]}
        return {k: x[k] for k in self.free}

    def material(self, brdf: BRDF, measured, transform: ValueTransform | None = None, ref=None,
                 length: int | None = None) -> _Material:
        """A material's record: its selection padded to ``length`` ids (default its own)."""
        ids = np.flatnonzero(np.asarray(measured))
        n = len(ids) if length is None else length
        if n < len(ids):
            raise ValueError(f"length = {n} is less than the {len(ids)} measured samples")
        ids = np.concatenate([ids, np.full(n - len(ids), self.U)])
        if ref is None:
            ref = jax.vmap(brdf)(jnp.deg2rad(self.q))
        tf = transform or _IDENTITY
        if tf.kind != self.kind:
            raise ValueError(f"transform {tf.kind!r}: this objective was built for {self.kind!r}")
        return _Material(brdf, jnp.asarray(measured), jnp.asarray(ids, jnp.int32), jnp.asarray(tf.offset),
                         jnp.asarray(ref))

    def _elevations(self, x):
        e0 = self.elev0
        interior = x["elevations"] if "elevations" in x else e0[1:-1]
        top = x["theta_max"][None] if "theta_max" in x else e0[-1:]
        dt = jnp.result_type(interior, top)
        return jnp.concatenate([e0[:1].astype(dt), interior.astype(dt), top.astype(dt)])

    def value(self, x, m: _Material):
        elev = self._elevations(x)
        h_t = theta_positions(elev, self.h_level, self.M_h)
        ids = jnp.minimum(m.ids, self.U - 1)
        ti, tv, phi = self.ti[ids], self.tv[ids], self.phi[ids]
        g = self.pg
        if "phi_0" in x:
            d = x["phi_0"] - self.phi00
            phi = phi + jnp.stack([jnp.where(ti == 0, 0.0, d), jnp.where(tv == 0, 0.0, d)], 1)
            g = eqx.tree_at(lambda p: (p.x, p.t_ax), g, (g.x - 2 * d / self.a_s, jnp.mod(g.t_ax - d, 360.0)))
        dirs = jnp.stack([h_t[ti], phi[:, 0], h_t[tv], phi[:, 1]], 1)
        vals = jax.vmap(m.brdf)(jnp.deg2rad(dirs))
        values = jnp.zeros((self.U, 3), vals.dtype).at[m.ids].set(vals, mode="drop")
        top = elev[-1] if "theta_max" in x else self.elev0[-1]
        th_i, th_v = (jnp.clip(self.q[:, c], self.elev0[0], top) for c in (0, 2))
        z, w = _weight(th_i, elev, self.a), _weight(th_v, elev, self.b)
        w_sub = jnp.stack([(1 - z) * (1 - w), (1 - z) * w, z * (1 - w), z * w])
        g = eqx.tree_at(lambda p: (p.w_sub, p.w_z, p.w_w), g, (w_sub, jnp.stack([1 - z, z]), jnp.stack([1 - w, w])))
        if g.hv:
            g = eqx.tree_at(lambda p: p.h_t, g, h_t)
        tf = ValueTransform(m.offset, self.kind)
        rec = tf.inverse(_reconstruct_at(g, m.measured, tf.forward(values), self.interp))
        return mre_percent(m.ref, rec)

    def batched(self, x, batch: MaterialBatch):
        """(M,) MRE % of the records in ``batch`` (:func:`stack_materials`), in their order:
        one ``jax.vmap`` per group of alike models."""
        v = jnp.concatenate([jax.vmap(self.value, (None, 0))(x, g) for g in batch.groups])
        return v[batch.order]


# --------------------------------------------------------------------------- the optimiser


def interior_from_logits(u, theta_max: float, min_gap: float = 0.0):
    """Increasing interior elevations (len(u) - 1,) from unconstrained logits (one per
    elevation interval): intervals ``min_gap + (theta_max - n min_gap) softmax(u)``, so every
    interval is at least ``min_gap`` and they sum to ``theta_max``."""
    n = u.shape[0]
    d = min_gap + (theta_max - n * min_gap) * jax.nn.softmax(u)
    return jnp.cumsum(d)[:-1]


def logits_from_interior(interior, theta_max: float, min_gap: float = 0.0):
    """The inverse of :func:`interior_from_logits` (logits of mean 0); intervals must exceed
    ``min_gap``."""
    e = jnp.concatenate([jnp.zeros(1, interior.dtype), interior, jnp.full(1, theta_max, interior.dtype)])
    d = jnp.diff(e) - min_gap
    lg = jnp.log(d)
    return lg - lg.mean()


class _Bounds(eqx.Module):
    """The constants of :func:`placement_from_params` (leaves, so a compiled minimiser is
    reused across rounds and cells): theta_max when held, its range when free, min_gap."""

    theta_max: jnp.ndarray
    lo: jnp.ndarray
    hi: jnp.ndarray
    min_gap: jnp.ndarray


def placement_from_params(u: dict, bounds: _Bounds) -> dict:
    """The placement variables from unconstrained parameters: ``theta_max`` in (lo, hi) by a
    sigmoid of ``u["theta_max"]``; the interior elevations from logits ``u["elevations"]`` as
    :func:`interior_from_logits` (intervals at least min_gap, summing to theta_max);
    ``phi_0`` as it is (degrees; callers fold it into [0, a_s/2) when they rebuild)."""
    x = {}
    T = bounds.theta_max
    if "theta_max" in u:
        T = bounds.lo + (bounds.hi - bounds.lo) * jax.nn.sigmoid(u["theta_max"])
        x["theta_max"] = T
    if "elevations" in u:
        x["elevations"] = interior_from_logits(u["elevations"], T, bounds.min_gap)
    if "phi_0" in u:
        x["phi_0"] = u["phi_0"]
    return x


def params_from_placement(x: dict, bounds: _Bounds) -> dict:
    """The inverse of :func:`placement_from_params`."""
    u = {}
    T = x.get("theta_max", bounds.theta_max)
    if "theta_max" in x:
        # a theta_max rounded onto a bound would give an infinite logit
        r = jnp.clip((x["theta_max"] - bounds.lo) / (bounds.hi - bounds.lo), 1e-6, 1 - 1e-6)
        u["theta_max"] = jnp.log(r) - jnp.log1p(-r)
    if "elevations" in x:
        u["elevations"] = logits_from_interior(x["elevations"], T, bounds.min_gap)
    if "phi_0" in x:
        u["phi_0"] = x["phi_0"]
    return u


def _weighted_log(u, args):
    """sum_m w_m log MRE_m / sum_m w_m at parameters u (module level: one compiled minimiser
    per shape)."""
    po, batch, w, bounds = args
    x = placement_from_params(u, bounds)
    return jnp.sum(w * jnp.log(po.batched(x, batch))) / jnp.sum(w)


def make_bounds(theta_max: float, min_gap: float = 0.0, theta_range=(70.0, 89.0),
                held_elevations=None) -> _Bounds:
    """The constants of :func:`minimise_placement`: the placement's ``theta_max`` (used when
    held), the open range ``theta_range`` a free theta_max stays in and the smallest elevation
    interval ``min_gap``. ``held_elevations``: the placement's elevations when they are held
    while theta_max is free; the range then starts no lower than the last interior one plus
    ``min_gap``, so theta_max cannot pass it."""
    lo, hi = float(theta_range[0]), float(theta_range[1])
    if held_elevations is not None and len(held_elevations) > 2:
        lo = max(lo, float(held_elevations[-2]) + float(min_gap))
        if lo >= hi:
            raise ValueError(f"theta_max_range = {list(theta_range)}: its upper bound must exceed the last interior "
                             f"elevation {float(held_elevations[-2]):g} + min_gap {float(min_gap):g}")
    f = jnp.asarray
    return _Bounds(f(float(theta_max)), f(lo), f(hi), f(float(min_gap)))


def _solver(name: str, rtol: float, atol: float):
    """The Optimistix minimiser named ``name`` ("bfgs" or "nonlinear-cg")."""
    import optimistix as optx

    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    if name == "nonlinear-cg":
        return optx.NonlinearCG(rtol=rtol, atol=atol)
    raise ValueError(f"solver {name!r}: use 'bfgs' or 'nonlinear-cg'")


def minimise_placement(po: PlacementObjective, batch: MaterialBatch, weights, bounds: _Bounds, *,
                       max_steps: int = 20, rtol: float = 1e-4, atol: float = 1e-6, solver: str = "bfgs"):
    """Minimise the weighted mean log MRE of the materials in ``batch`` (weight 0 leaves one
    out without changing shapes) over ``po``'s free variables from its structure's own, with
    an Optimistix minimiser, the selections held fixed.

    Returns ``(x, steps)``: the placement variables of the solver's last iterate after at most
    ``max_steps`` steps."""
    import optimistix as optx

    sol = _solver(solver, rtol, atol)
    u0 = params_from_placement(po.x0(), bounds)
    args = (po, batch, jnp.asarray(weights, po.elev0.dtype), bounds)
    res = optx.minimise(_weighted_log, sol, u0, args=args, max_steps=max_steps, throw=False)
    return placement_from_params(res.value, bounds), int(res.stats["num_steps"])


@eqx.filter_jit
def weighted_values(po: PlacementObjective, batch: MaterialBatch, x):
    """(M,) MRE % of the batch at variables x, compiled once per shape."""
    return po.batched(x, batch)
