"""What the figures show, computed from the core: subspace images, slice curves, sample
positions and where the adaptive samples went. No matplotlib here, so notebooks and studies
can use the numbers on their own.

Arrays come back as NumPy. Angles are in degrees, BRDF values in 1/sr. A *sample set* is
the ``measured`` (U,) mask and ``values`` (U, 3) table over a structure's canonical samples
(a :class:`slicejax.sampling.SamplerState` carries both, plus ``step_of``; a measurement
table gives them through :func:`slicejax.pipeline.state_from_samples`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from slicejax.brdf import evaluate
from slicejax.defaults import DEFAULT_INTERP
from slicejax.grid import Grid
from slicejax.interp1d import eval_rows, prepare_rows
from slicejax.reconstruct.pointwise import point_geometry, reconstruct_at_jit
from slicejax.slices import SliceStructure

__all__ = [
    "SLICE_KINDS",
    "SubspaceImages",
    "SubspaceSamples",
    "SliceCurve",
    "Allocation",
    "elevation_index",
    "evaluate_dirs",
    "reconstruct_dirs",
    "subspace_images",
    "grid_subspaces",
    "subspace_samples",
    "slice_curve",
    "allocation",
]

SLICE_KINDS = ("axial", "diagonal", "horizontal", "vertical")


def elevation_index(structure: SliceStructure, theta: float, name: str = "theta") -> int:
    """Index of ``theta`` (degrees) among the structure's elevations; ValueError listing
    them if it is not one."""
    i = int(np.argmin(np.abs(structure.elev - theta)))
    if abs(structure.elev[i] - theta) > 1e-6:
        raise ValueError(f"{name} = {theta:g} deg is not an elevation of the placement "
                         f"(elevations: {', '.join(f'{e:g}' for e in structure.elev)})")
    return i


def _bucket(n: int, chunk: int) -> int:
    """Padded batch size: a power of two from 4096 up to ``chunk``, so figures of many
    sizes share a handful of compilations."""
    return min(chunk, max(4096, 1 << max(n - 1, 1).bit_length()))


def evaluate_dirs(brdf, dirs_deg, chunk: int = 1 << 18) -> np.ndarray:
    """BRDF values (N, 3) at direction pairs (N, 4) in degrees, padded to a bucket size."""
    d = np.asarray(dirs_deg, np.float64).reshape(-1, 4)
    size = _bucket(len(d), chunk)
    pad = -len(d) % size
    return evaluate(brdf, np.concatenate([d, np.zeros((pad, 4))]), chunk=size)[: len(d)]


def reconstruct_dirs(structure: SliceStructure, measured, values, dirs_deg, interp: str = DEFAULT_INTERP,
                     chunk: int = 1 << 18, transform=None) -> np.ndarray:
    """Reconstruction (N, 3) at direction pairs (N, 4) in degrees, in chunks of a bucket
    size (padded, so every chunk reuses one compilation); ``transform`` as the sampler's
    (:func:`slicejax.pipeline.value_transform`)."""
    d = np.asarray(dirs_deg, np.float64).reshape(-1, 4)
    out = np.empty((len(d), 3), np.float32)
    m, v = jnp.asarray(measured), jnp.asarray(values)
    size = _bucket(len(d), chunk)
    for s in range(0, len(d), size):
        block = d[s : s + size]
        n = len(block)
        if n < size:
            block = np.concatenate([block, np.zeros((size - n, 4))])
        pg = point_geometry(structure, block)
        out[s : s + n] = np.asarray(reconstruct_at_jit(pg, m, v, interp, transform))[:n]
    return out


@dataclass(frozen=True)
class SubspaceImages:
    """A 2D subspace (fixed theta_i, theta_v) over (phi_i, phi_v).

    Attributes:
        theta_i, theta_v: the subspace, degrees.
        phi: (P,) azimuths of both axes, degrees.
        reference: (P, P, 3) [phi_i, phi_v, channel] or None.
        reconstruction: (P, P, 3) or None.
    """

    theta_i: float
    theta_v: float
    phi: np.ndarray
    reference: np.ndarray | None
    reconstruction: np.ndarray | None


def _subspace_dirs(theta_i, theta_v, phi):
    pi, pv = np.meshgrid(phi, phi, indexing="ij")
    return np.stack([np.full(pi.size, theta_i), pi.ravel(), np.full(pi.size, theta_v), pv.ravel()], 1)


def subspace_images(theta_i: float, theta_v: float, *, brdf=None, structure=None, measured=None,
                    values=None, phi_step: float = 2.0, interp: str = DEFAULT_INTERP,
                    transform=None) -> SubspaceImages:
    """Reference (from ``brdf``) and reconstruction (from a sample set on ``structure``) of
    one subspace, on a phi grid of ``phi_step`` degrees. Either may be left out."""
    phi = Grid(phi_step=phi_step).phi
    d = _subspace_dirs(theta_i, theta_v, phi)
    P = len(phi)
    ref = None if brdf is None else evaluate_dirs(brdf, d).reshape(P, P, 3)
    rec = None
    if structure is not None and measured is not None:
        rec = reconstruct_dirs(structure, measured, values, d, interp, transform=transform).reshape(P, P, 3)
    return SubspaceImages(float(theta_i), float(theta_v), phi, ref, rec)


def grid_subspaces(table: np.ndarray, grid: Grid, thetas_i, thetas_v) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Subspaces of a dense table on ``grid`` at the grid elevations nearest to the given
    ones: returns (thetas_i, thetas_v actually used, (ni, nv, P, P, 3) values)."""
    th = grid.theta
    ii = np.array([int(np.argmin(np.abs(th - t))) for t in np.atleast_1d(thetas_i)])
    iv = np.array([int(np.argmin(np.abs(th - t))) for t in np.atleast_1d(thetas_v)])
    return th[ii], th[iv], np.asarray(table)[ii][:, iv]


@dataclass(frozen=True)
class SubspaceSamples:
    """Measured positions (phi_i, phi_v) in one measured subspace, degrees.

    Every position on the subspace's axial and diagonal slices whose sample is measured,
    whichever subspace it was measured in (reciprocity, theta = 0 collapse).

    Attributes:
        phi_i, phi_v: (S,) positions.
        step: (S,) batch that chose the sample (0 = slice intersections), -1 if unknown.
        initial: (S,) True at slice intersections.
        axial, diagonal: (a_n,) alpha and beta of the subspace's slices, degrees.
    """

    phi_i: np.ndarray
    phi_v: np.ndarray
    step: np.ndarray
    initial: np.ndarray
    axial: np.ndarray
    diagonal: np.ndarray


def subspace_samples(structure: SliceStructure, measured, theta_i: float, theta_v: float,
                     step_of=None) -> SubspaceSamples:
    """Sample positions of a measured subspace (``theta_i``, ``theta_v`` must be elevations
    of the placement)."""
    a = elevation_index(structure, theta_i, "theta_i")
    b = elevation_index(structure, theta_v, "theta_v")
    m = np.asarray(measured)
    so = np.full(m.shape, -1) if step_of is None else np.asarray(step_of)
    a_s = structure.placement.a_s
    a_n = structure.placement.a_n
    t = structure.az_t
    k = np.arange(a_n)[:, None] * a_s
    pv = np.broadcast_to(t[None, :], (a_n, len(t)))
    pi_ax = np.mod(pv - k, 360.0)
    pi_dg = np.mod(k - pv, 360.0)
    u = structure.az_u[a, b]  # (2, a_n, M)
    pi = np.concatenate([pi_ax.ravel(), pi_dg.ravel()])
    pvv = np.concatenate([pv.ravel(), pv.ravel()])
    uu = u.reshape(-1)
    keep = m[uu]
    pi, pvv, uu = pi[keep], pvv[keep], uu[keep]
    if structure.elev[a] == 0 or structure.elev[b] == 0:
        # at theta = 0 one sample sits at every phi of that direction: show it once, on the
        # first axial slice, where the reconstruction puts such queries (phi_i = phi_v)
        _, first = np.unique(uu, return_index=True)
    else:
        # a position lies on an axial and a diagonal slice only at an intersection: drop
        # the second copy
        key = np.round(pi * 1e3).astype(np.int64) * 1_000_000 + np.round(pvv * 1e3).astype(np.int64)
        _, first = np.unique(key, return_index=True)
    pi, pvv, uu = pi[first], pvv[first], uu[first]
    return SubspaceSamples(pi, pvv, so[uu], structure.initial[uu], k.ravel().astype(float),
                           k.ravel().astype(float))


@dataclass(frozen=True)
class SliceCurve:
    """Values along one slice.

    Attributes:
        kind: "axial", "diagonal", "horizontal" or "vertical".
        label: a human-readable name of the slice.
        parameter: name of the angle the slice runs along ("phi_v", "theta_v", "theta_i").
        t: (T,) dense parameter values, degrees.
        dirs: (T, 4) their direction pairs, degrees.
        reference: (T, 3) the BRDF along the slice, or None.
        interpolant: (T, 3) the slice's 1D interpolation of its measured samples.
        sample_t: (S,) parameters of the measured samples on the slice.
        sample_dirs: (S, 4) their direction pairs (before the theta = 0 collapse).
        sample_values: (S, 3) their values.
        sample_step: (S,) batch that chose each (0 = intersections), -1 if unknown.
    """

    kind: str
    label: str
    parameter: str
    t: np.ndarray
    dirs: np.ndarray
    reference: np.ndarray | None
    interpolant: np.ndarray
    sample_t: np.ndarray
    sample_dirs: np.ndarray
    sample_values: np.ndarray
    sample_step: np.ndarray


def _point_index(structure: SliceStructure, point) -> int:
    pts = structure.points
    d = np.abs(np.mod(pts - np.asarray(point, float)[None] + 180.0, 360.0) - 180.0).max(1)
    c = int(np.argmin(d))
    if d[c] > 1e-6:
        raise ValueError(f"point = {tuple(point)} deg is not a slice intersection (phi_i, phi_v "
                         f"multiples of {structure.placement.a_s / 2:g} deg with phi_i + phi_v "
                         f"a multiple of {structure.placement.a_s:g} deg)")
    return c


@functools.partial(jax.jit, static_argnames=("periodic", "interp"))
def _interp_row(u_row, t_row, measured, values, tq, periodic: bool, interp: str):
    """One slice's interpolant at parameters ``tq`` (degrees)."""
    prep = prepare_rows(u_row[None], t_row, periodic, measured, values, interp)
    return eval_rows(prep, jnp.zeros(tq.shape, jnp.int32), tq)


def slice_curve(structure: SliceStructure, measured, values, kind: str, *, theta_i: float | None = None,
                theta_v: float | None = None, k: int = 0, point=(0.0, 0.0), step_of=None, brdf=None,
                interp: str = DEFAULT_INTERP, n_dense: int = 721) -> SliceCurve:
    """Reference, measured samples and interpolant along one slice.

    Args:
        structure: the placement's slices.
        measured, values: the sample set.
        kind: "axial" / "diagonal" (in subspace ``theta_i``, ``theta_v``; slice number
            ``k``: phi_i = phi_v - k a_s, resp. phi_i = k a_s - phi_v), "horizontal" (at
            elevation ``theta_i`` through the intersection ``point`` = (phi_i, phi_v), over
            theta_v) or "vertical" (at ``theta_v`` through ``point``, over theta_i).
        step_of: (U,) batch of each sample, to colour the samples by.
        brdf: the reference BRDF (radians -> 1/sr), optional.
        interp: "linear" or "pchip", the interpolation along slices.
        n_dense: number of dense parameter values.
    """
    if kind not in SLICE_KINDS:
        raise ValueError(f"kind = {kind!r}; expected one of {', '.join(SLICE_KINDS)}")
    p = structure.placement
    m = jnp.asarray(measured)
    v = jnp.asarray(values)
    if kind in ("axial", "diagonal"):
        if theta_i is None or theta_v is None:
            raise ValueError(f"a {kind} slice needs theta_i and theta_v")
        a = elevation_index(structure, theta_i, "theta_i")
        b = elevation_index(structure, theta_v, "theta_v")
        if not 0 <= k < p.a_n:
            raise ValueError(f"k = {k}: slice numbers run 0..{p.a_n - 1}")
        typ = 0 if kind == "axial" else 1
        u_row = structure.az_u[a, b, typ, k]
        t_row = structure.az_t
        periodic = True
        t = np.linspace(0.0, 360.0, n_dense)
        off = k * p.a_s
        ea, eb = structure.elev[a], structure.elev[b]

        def make_dirs(t):
            pi = t - off if typ == 0 else off - t
            return np.stack([np.full_like(t, ea), np.mod(pi, 360.0), np.full_like(t, eb), np.mod(t, 360.0)], 1)

        form = f"φv − {off:g}°" if typ == 0 else f"{off:g}° − φv"
        label = f"{kind} slice φi = {form} at θi = {structure.elev[a]:g}°, θv = {structure.elev[b]:g}°"
        parameter = "phi_v"
    else:
        if not p.hv or structure.h_u.shape[-1] == 0:
            raise ValueError("this placement has no horizontal/vertical slices (hv = False)")
        c = _point_index(structure, point)
        ph_i, ph_v = structure.points[c]
        t_row = structure.h_t
        periodic = False
        t = np.linspace(0.0, structure.h_t[-1], n_dense)
        if kind == "horizontal":
            if theta_i is None:
                raise ValueError("a horizontal slice needs theta_i")
            a = elevation_index(structure, theta_i, "theta_i")
            u_row = structure.h_u[a, c]
            ea = structure.elev[a]

            def make_dirs(t):
                return np.stack([np.full_like(t, ea), np.full_like(t, ph_i), t, np.full_like(t, ph_v)], 1)

            label = f"horizontal slice at θi = {structure.elev[a]:g}° through (φi, φv) = ({ph_i:g}°, {ph_v:g}°)"
            parameter = "theta_v"
        else:
            if theta_v is None:
                raise ValueError("a vertical slice needs theta_v")
            b = elevation_index(structure, theta_v, "theta_v")
            # the vertical slice is the reciprocal image of the horizontal one at theta_v
            # through the swapped point
            u_row = structure.h_u[b, structure.swap[c]]
            eb = structure.elev[b]

            def make_dirs(t):
                return np.stack([t, np.full_like(t, ph_i), np.full_like(t, eb), np.full_like(t, ph_v)], 1)

            label = f"vertical slice at θv = {structure.elev[b]:g}° through (φi, φv) = ({ph_i:g}°, {ph_v:g}°)"
            parameter = "theta_i"
    u_row = np.asarray(u_row)
    interp_vals = np.asarray(_interp_row(jnp.asarray(u_row, jnp.int32), jnp.asarray(t_row), m, v,
                                         jnp.asarray(t), periodic=periodic, interp=interp))
    mm = np.asarray(measured)[u_row]
    s_t = np.asarray(t_row)[mm]
    s_u = u_row[mm]
    if periodic:  # show the wrap-around sample at 360 too
        s_t = np.concatenate([s_t, s_t[:1] + 360.0]) if len(s_t) else s_t
        s_u = np.concatenate([s_u, s_u[:1]]) if len(s_u) else s_u
    s_v = np.asarray(values)[s_u]
    s_step = np.full(len(s_u), -1) if step_of is None else np.asarray(step_of)[s_u]
    dirs = make_dirs(t)
    ref = None if brdf is None else evaluate_dirs(brdf, dirs)
    return SliceCurve(kind, label, parameter, t, dirs, ref, interp_vals, s_t, make_dirs(s_t), s_v, s_step)


@dataclass(frozen=True)
class Allocation:
    """Where the adaptive samples (those not at slice intersections) went.

    Attributes:
        steps: (B,) batch indices 1..B.
        by_type: {"axial", "diagonal", "horizontal": (B,) counts per batch}; a sample on
            slices of several types (at theta = 0 the axial and diagonal slices meet) counts
            for each.
        elev: (E,) elevations, degrees.
        per_subspace: (E, E) adaptive samples on the axial/diagonal slices of subspace
            (theta_i, theta_v); a sample serves, and counts in, both (a, b) and (b, a).
        h_edges: (K + 1,) edges of the theta_v bins along the horizontal slices, degrees.
        per_horizontal: (E, K) adaptive samples on the horizontal slices at elevation
            theta_i, per theta_v bin (their reciprocal images are the vertical slices).
        n_initial, n_adaptive: counts.
    """

    steps: np.ndarray
    by_type: dict
    elev: np.ndarray
    per_subspace: np.ndarray
    h_edges: np.ndarray
    per_horizontal: np.ndarray
    n_initial: int
    n_adaptive: int


def allocation(structure: SliceStructure, measured, step_of=None, bin_deg: float = 2.0) -> Allocation:
    """Count the adaptive samples per slice type, batch, subspace and theta_v bin (of
    ``bin_deg`` degrees) along the horizontal slices."""
    m = np.asarray(measured)
    U = len(m)
    adaptive = m & ~structure.initial
    so = np.where(adaptive, 1, -1) if step_of is None else np.asarray(step_of)
    B = max(int(so[adaptive].max()) if adaptive.any() else 0, 1)
    steps = np.arange(1, B + 1)

    def on(rows):
        f = np.zeros(U, bool)
        f[np.asarray(rows).ravel()] = True
        return f

    az = structure.az_u
    types = {"axial": on(az[:, :, 0]), "diagonal": on(az[:, :, 1])}
    types["horizontal"] = on(structure.h_u) if structure.h_u.size else np.zeros(U, bool)
    by_type = {name: np.bincount(so[adaptive & f], minlength=B + 1)[1:B + 1] for name, f in types.items()}
    E = len(structure.elev)
    per_sub = np.zeros((E, E), np.int64)
    for a in range(E):
        for b in range(E):
            ids = np.unique(az[a, b])
            per_sub[a, b] = int(adaptive[ids].sum())
    edges = np.linspace(0.0, structure.placement.theta_max, int(np.ceil(structure.placement.theta_max / bin_deg)) + 1)
    per_h = np.zeros((E, len(edges) - 1), np.int64)
    if structure.h_u.size:
        counts = adaptive[structure.h_u].sum(axis=1)  # (E, M_h) per theta_v position
        for a in range(E):
            per_h[a] = np.histogram(structure.h_t, bins=edges, weights=counts[a])[0]
    return Allocation(steps, by_type, structure.elev.copy(), per_sub, edges, per_h,
                      int((m & structure.initial).sum()), int(adaptive.sum()))
