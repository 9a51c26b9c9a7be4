"""Slice geometry (paper Sec. 3 and 6.2; docs/decisions.md decisions 1 and 2).

A placement (e_s, a_s, theta_max) fixes:

* elevations ``E = {k e_s : k = 0..e_n-2} U {theta_max}``, ``e_n = ceil(theta_max/e_s) + 1``,
  or an explicit strictly increasing list from 0 to theta_max (non-uniform placements);
* in each subspace (theta_i, theta_v) in E x E, axial slices ``phi_i = phi_v - alpha`` and
  diagonal slices ``phi_i = beta - phi_v``, alpha, beta in {k a_s}, each periodic in phi_v;
* their intersections, ``2 a_n^2`` points (phi_i, phi_v) per subspace, ``a_n = 360/a_s``;
* horizontal slices through every intersection at every elevation theta_i, running over
  theta_v in [0, theta_max]; vertical slices are their reciprocal images;
* optionally a rotation ``phi_0`` of the whole azimuthal lattice (the specimen turned by
  phi_0): every physical azimuth is a lattice azimuth plus phi_0. The structure's phi arrays
  (``az_t``, ``points``) are in lattice coordinates; only ``dirs`` and ``sample_ids`` are
  physical.

Every slice is represented by a fixed *dyadic grid* of candidate positions: the adaptive
sampler only ever bisects intervals between neighbouring samples, starting from the
intersections, so all positions it can reach lie on the grid obtained by halving the initial
intervals until they are shorter than ``min_step``. A position is mapped to a *canonical
sample id* ``u``: two direction pairs are the same physical sample when they agree after
(a) setting phi = 0 where theta = 0 and (b) Helmholtz reciprocity (decision 1). One measured
value per ``u`` serves every slice through it.

This module is host-side NumPy precomputation (run once per placement); it returns a
:class:`SliceStructure` of arrays that the pure JAX sampler and reconstruction consume.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from slicejax.errors import InputError, check_memory

__all__ = ["Placement", "SliceStructure", "PlacementError", "elevations", "placement_elevations",
           "pair_directions", "build_structure"]


class PlacementError(InputError):
    """An invalid placement (steps or theta_max)."""


_FIELDS = ("e_s", "a_s", "theta_max", "min_step", "hv", "elevations", "phi_0")


@dataclass(frozen=True, repr=False)
class Placement:
    """Slice placement. All angles in degrees.

    Args:
        e_s: elevation step (> 0); with ``elevations``, None or their largest interval.
        a_s: azimuthal step; 360 / a_s must be an integer.
        theta_max: maximal elevation, in (0, 90).
        min_step: intervals shorter than this are never split (gonio precision).
        hv: whether horizontal/vertical slices are part of the structure (False gives the
            earlier method of the paper's Ref. [2]: axial and diagonal slices only).
        elevations: explicit measured elevations (non-uniform placement): strictly
            increasing, first 0, last theta_max. None: the uniform ``k e_s``.
        phi_0: rotation of the azimuthal lattice, in [0, a_s / 2) (a rotation by a_s / 2
            maps the lattice onto itself).
    """

    e_s: float | None
    a_s: float
    theta_max: float = 80.0
    min_step: float = 0.5
    hv: bool = True
    elevations: tuple | None = None
    phi_0: float = 0.0

    @classmethod
    def from_elevations(cls, elevations, a_s: float, phi_0: float = 0.0, theta_max: float | None = None,
                        min_step: float = 0.5, hv: bool = True) -> "Placement":
        """A non-uniform placement; theta_max defaults to the last elevation."""
        elevations = _as_elevations(elevations)
        if theta_max is None:
            theta_max = elevations[-1] if elevations else 80.0
        return cls(None, a_s, theta_max, min_step, hv, elevations, phi_0)

    def __post_init__(self):
        if self.elevations is not None:
            object.__setattr__(self, "elevations", _as_elevations(self.elevations))
        uniform = self.elevations is None
        for name in (("e_s",) if uniform else ()) + ("a_s", "theta_max", "min_step", "phi_0"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise PlacementError(f"{name} = {v!r} is not a finite number")
        if uniform and self.e_s <= 0:
            raise PlacementError(f"e_s = {self.e_s:g} must be > 0 degrees")
        if not 0 < self.theta_max < 90:
            raise PlacementError(f"theta_max = {self.theta_max:g} must be in (0, 90) degrees")
        if not uniform:
            gap = _check_elevations(self.elevations, self.theta_max)
            if self.e_s is None:
                object.__setattr__(self, "e_s", gap)
            elif isinstance(self.e_s, bool) or not isinstance(self.e_s, (int, float)) or \
                    abs(self.e_s - gap) > 1e-9:
                raise PlacementError(f"e_s = {self.e_s!r} must be None or the largest elevation interval "
                                     f"{gap:g} when elevations are given")
        if self.e_s > self.theta_max:
            raise PlacementError(f"e_s = {self.e_s:g} must be at most theta_max = {self.theta_max:g} degrees")
        if self.a_s <= 0 or self.a_s > 360:
            raise PlacementError(f"a_s = {self.a_s:g} must be in (0, 360] degrees")
        a_n = 360.0 / self.a_s
        if abs(a_n - round(a_n)) > 1e-9:
            raise PlacementError(f"a_s = {self.a_s:g} must divide 360 degrees")
        if self.min_step <= 0:
            raise PlacementError(f"min_step = {self.min_step:g} must be > 0 degrees")
        if not 0 <= self.phi_0 < self.a_s / 2:
            raise PlacementError(f"phi_0 = {self.phi_0:g} must be in [0, a_s/2) = [0, {self.a_s / 2:g}) degrees "
                                 f"(a rotation by a_s/2 maps the lattice onto itself)")

    @property
    def a_n(self) -> int:
        return int(round(360.0 / self.a_s))

    @property
    def uniform(self) -> bool:
        """Whether the elevations are the uniform ``k e_s`` (no explicit list)."""
        return self.elevations is None

    def to_dict(self) -> dict:
        """The placement as plain JSON: ``e_s, a_s, theta_max, min_step, hv``, plus
        ``elevations`` where explicit and ``phi_0`` where not 0 (so a uniform placement is
        recorded as before)."""
        d = {k: getattr(self, k) for k in _FIELDS[:5]}
        if self.elevations is not None:
            d["elevations"] = list(self.elevations)
        if self.phi_0 != 0:
            d["phi_0"] = self.phi_0
        return d

    def __repr__(self) -> str:
        # the fields of to_dict only: a uniform placement keeps its repr (a cache key)
        items = [(k, v) for k, v in self.to_dict().items()]
        items = [(k, tuple(v) if k == "elevations" else v) for k, v in items]
        return "Placement(" + ", ".join(f"{k}={v!r}" for k, v in items) + ")"


def _as_elevations(elevations) -> tuple:
    try:
        vals = tuple(elevations)
    except TypeError:
        raise PlacementError(f"elevations = {elevations!r:.60} must be a list of degrees") from None
    out = []
    for v in vals:
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or \
                not math.isfinite(float(v)):
            raise PlacementError(f"elevation {v!r:.30} is not a finite number of degrees")
        out.append(float(v))
    return tuple(out)


def _check_elevations(elev: tuple, theta_max: float) -> float:
    """Refuse an explicit elevation list (one line); its largest interval."""
    shown = " ".join(f"{e:g}" for e in elev)
    if len(elev) < 2:
        raise PlacementError(f"elevations [{shown}] must hold at least 0 and theta_max")
    if elev[0] != 0:
        raise PlacementError(f"elevations [{shown}] must start at 0, not {elev[0]:g}")
    if abs(elev[-1] - theta_max) > 1e-9:
        raise PlacementError(f"elevations [{shown}] must end at theta_max = {theta_max:g}, not {elev[-1]:g}")
    d = np.diff(elev)
    if np.any(d <= 0):
        i = int(np.flatnonzero(d <= 0)[0])
        raise PlacementError(f"elevations [{shown}] must be strictly increasing "
                             f"({elev[i]:g} then {elev[i + 1]:g})")
    if any(e < 0 or e > theta_max for e in elev):
        raise PlacementError(f"elevations [{shown}] must lie in [0, theta_max = {theta_max:g}]")
    return float(d.max())


def elevations(e_s: float, theta_max: float) -> np.ndarray:
    """Measured elevations in degrees: ``{k e_s, k = 0..e_n-2} U {theta_max}``."""
    e_n = math.ceil(theta_max / e_s - 1e-12) + 1
    return np.array([k * e_s for k in range(e_n - 1)] + [theta_max], dtype=np.float64)


def placement_elevations(placement: Placement) -> np.ndarray:
    """The measured elevations of a placement, degrees: the explicit list or the uniform ones."""
    if placement.elevations is not None:
        return np.array(placement.elevations, dtype=np.float64)
    return elevations(placement.e_s, placement.theta_max)


def pair_directions(h_t, q_phi: float, phi_0: float, ti, pi, tv, pv) -> np.ndarray:
    """Direction pairs (..., 4) in degrees from theta indices into ``h_t`` and phi quanta of
    ``q_phi`` degrees of the lattice rotated by ``phi_0``; phi = 0 where theta = 0 (decision 1).
    Every canonical direction is computed here so that equal samples give bit-equal angles."""
    ti, pi, tv, pv = np.broadcast_arrays(*(np.asarray(x, np.int64) for x in (ti, pi, tv, pv)))
    pi = np.where(ti == 0, 0, pi)
    pv = np.where(tv == 0, 0, pv)
    phi_i, phi_v = pi * q_phi, pv * q_phi
    if phi_0:
        phi_i = np.where(ti == 0, 0.0, np.mod(phi_i + phi_0, 360.0))
        phi_v = np.where(tv == 0, 0.0, np.mod(phi_v + phi_0, 360.0))
    return np.stack([h_t[ti], phi_i, h_t[tv], phi_v], axis=-1)


def _levels(length: float, min_step: float) -> int:
    """Number of bisections an interval of `length` degrees can undergo: an interval is split
    while it is at least `min_step` long."""
    lev = 0
    while length / 2**lev >= min_step - 1e-12:
        lev += 1
    return lev


@dataclass(frozen=True, eq=False)
class SliceStructure:
    """Arrays describing one placement. Angles in degrees. Shapes use
    ``e_n`` elevations, ``a_n`` slices per type and subspace, ``C = 2 a_n^2`` intersection
    points per subspace, ``U`` canonical samples.

    Attributes:
        placement: the :class:`Placement`.
        elev: (e_n,) elevations.
        az_t: (M_az,) phi_v of the positions of an axial/diagonal slice's grid.
        az_u: (e_n, e_n, 2, a_n, M_az) sample id of each position of each axial (type 0,
            ``alpha = k a_s``) and diagonal (type 1, ``beta = k a_s``) slice of each subspace.
        h_t: (M_h,) theta_v of the positions of a horizontal slice's grid.
        h_u: (e_n, C, M_h) sample ids of the horizontal slice at theta_i = elev[a] through
            intersection point c.
        points: (C, 2) intersection points (phi_i, phi_v).
        swap: (C,) index of the point (phi_v, phi_i) (reciprocal image).
        corner_u: (e_n, e_n, C) sample id of each intersection sample.
        dirs: (U, 4) canonical direction pair (theta_i, phi_i, theta_v, phi_v) of each sample.
        initial: (U,) True for the n0 intersection samples.
        rows_az, rows_h: indices (into the flattened az/h slice rows) of the distinct
            physical slices that the sampler works on.
        az_level, h_level: grid positions per initial interval (2**levels).
    """

    placement: Placement
    elev: np.ndarray
    az_t: np.ndarray
    az_u: np.ndarray
    h_t: np.ndarray
    h_u: np.ndarray
    points: np.ndarray
    swap: np.ndarray
    corner_u: np.ndarray
    dirs: np.ndarray
    initial: np.ndarray
    rows_az: np.ndarray
    rows_h: np.ndarray
    az_level: int
    h_level: int
    keys: np.ndarray  # (U,) sorted canonical keys of the samples
    counts: dict = field(default_factory=dict)

    @property
    def n0(self) -> int:
        return int(self.initial.sum())

    @property
    def n_samples(self) -> int:
        """U: the number of distinct samples the grid can reach."""
        return int(self.dirs.shape[0])

    def sample_ids(self, dirs_deg, atol: float = 1e-6) -> np.ndarray:
        """Canonical sample id of each direction pair (N, 4) in degrees, -1 where the pair
        is not a position of this structure."""
        d = np.asarray(dirs_deg, np.float64).reshape(-1, 4)
        n_phi = self.az_t.shape[0]
        q_phi = 360.0 / n_phi
        M_h = self.h_t.shape[0]

        def theta_index(t):
            i = np.clip(np.searchsorted(self.h_t, t - atol), 0, M_h - 1)
            return np.where(np.abs(self.h_t[i] - t) <= atol, i, -1)

        phi_0 = self.placement.phi_0

        def phi_index(ph):
            x = np.mod(ph - phi_0, 360.0) / q_phi if phi_0 else np.mod(ph, 360.0) / q_phi
            i = np.round(x)
            return np.where(np.abs(x - i) * q_phi <= atol, np.mod(i, n_phi), -1).astype(np.int64)

        ti, tv = theta_index(d[:, 0]), theta_index(d[:, 2])
        # at theta = 0 the azimuth is meaningless: any value names the same sample
        pi = np.where(ti == 0, 0, phi_index(d[:, 1]))
        pv = np.where(tv == 0, 0, phi_index(d[:, 3]))
        ok = (ti >= 0) & (tv >= 0) & (pi >= 0) & (pv >= 0)
        k = _canonical_keys(np.where(ok, ti, 0), pi, np.where(ok, tv, 0), pv, n_phi, M_h)
        pos = np.clip(np.searchsorted(self.keys, k), 0, len(self.keys) - 1)
        found = ok & (self.keys[pos] == k)
        return np.where(found, pos, -1)

    @property
    def phi_0(self) -> float:
        """Rotation of the azimuthal lattice: physical phi = lattice phi + phi_0."""
        return self.placement.phi_0

    def summary(self) -> dict:
        p = self.placement
        extra = {"phi_0": p.phi_0} if p.phi_0 else {}
        return {
            "e_s": p.e_s,
            "a_s": p.a_s,
            "theta_max": p.theta_max,
            "n0": self.n0,
            "elevations": [float(e) for e in self.elev],
            "subspaces": int(len(self.elev) ** 2),
            "slices": dict(self.counts),
            "capacity": self.n_samples,
            "min_step": p.min_step,
            "hv": p.hv,
            **extra,
        }


def _canonical_keys(ti, pi, tv, pv, n_phi: int, n_theta: int) -> np.ndarray:
    """Integer key of the physical sample of each direction pair given as theta indices
    (into the horizontal grid) and phi quanta: phi := 0 where theta = 0, then the smaller
    of the pair and its reciprocal image (decision 1)."""
    ti, pi, tv, pv = (np.asarray(a, dtype=np.int64) for a in (ti, pi, tv, pv))
    ti, tv = np.broadcast_arrays(ti, tv)
    pi = np.where(ti == 0, 0, np.mod(pi, n_phi))
    pv = np.where(tv == 0, 0, np.mod(pv, n_phi))
    pi, pv = np.broadcast_arrays(pi, pv)
    k1 = ((ti * n_phi + pi) * n_theta + tv) * n_phi + pv
    k2 = ((tv * n_phi + pv) * n_theta + ti) * n_phi + pi
    return np.minimum(k1, k2)


_MAX_LEVELS = 62  # bisections beyond this are far below any gonioreflectometer's precision


def structure_nbytes(placement: Placement) -> float:
    """Estimated peak memory of :func:`build_structure` (the int64 keys of every slice
    position, their sort and inverse), from the placement alone; inf past ``_MAX_LEVELS``."""
    p = placement
    a_n = 360.0 / p.a_s
    if p.elevations is None:
        e_n = math.ceil(p.theta_max / p.e_s - 1e-12) + 1.0
    else:
        e_n = float(len(p.elevations))

    def levels(length: float) -> float:
        lev = 0
        while length / 2.0**lev >= p.min_step - 1e-12:
            lev += 1
            if lev > _MAX_LEVELS:
                return math.inf
        return float(lev)

    M_az = 2.0 * a_n * 2.0 ** levels(p.a_s / 2.0)
    M_h = (e_n - 1.0) * 2.0 ** levels(min(p.e_s, p.theta_max)) + 1.0 if p.hv else 0.0
    C = 2.0 * a_n * a_n
    keys = e_n * e_n * 2.0 * a_n * M_az + e_n * C * M_h + e_n * e_n * C
    return 11.0 * 8.0 * keys  # keys, concatenation, sort, inverse and decoded directions (measured)


def build_structure(placement: Placement) -> SliceStructure:
    """Build the slice structure of a placement (host-side, NumPy).

    Raises:
        MemoryBoundError: the structure would not fit in this machine's memory.
    """
    p = placement
    check_memory(structure_nbytes(p), f"placement e_s={p.e_s:g}, a_s={p.a_s:g}, "
                 f"min_step={p.min_step:g}", "choose larger steps (e_s, a_s) or a larger min_step")
    a_n = p.a_n
    elev = placement_elevations(p)
    e_n = len(elev)

    # --- azimuthal grid: phi_v positions j * q, q = (a_s/2) / 2**L -------------------
    L_az = _levels(p.a_s / 2.0, p.min_step)
    az_level = 2**L_az
    n_phi = 2 * a_n * az_level  # phi quanta per 360 degrees
    q_phi = 360.0 / n_phi
    M_az = n_phi
    az_t = np.arange(M_az) * q_phi
    half = az_level  # a_s/2 in phi quanta
    slice_q = 2 * half  # a_s in phi quanta

    # --- horizontal grid over theta_v: each elevation interval bisected ----------------
    if p.hv:
        L_h = max(_levels(elev[k + 1] - elev[k], p.min_step) for k in range(e_n - 1))
    else:
        L_h = 0
    h_level = 2**L_h
    h_t = np.concatenate(
        [elev[k] + (elev[k + 1] - elev[k]) * np.arange(h_level) / h_level for k in range(e_n - 1)]
        + [elev[-1:]]
    )
    M_h = len(h_t)
    elev_idx = np.arange(e_n) * h_level  # index of each elevation in h_t

    # --- intersection points in phi quanta --------------------------------------------
    # phi_i, phi_v multiples of a_s/2 with phi_i + phi_v a multiple of a_s.
    pts = [
        (i * half, v * half)
        for v in range(2 * a_n)
        for i in range(2 * a_n)
        if (i + v) % 2 == 0
    ]
    points_q = np.array(pts, dtype=np.int64)  # (C, 2)
    C = len(points_q)
    lookup = {tuple(x): c for c, x in enumerate(map(tuple, points_q))}
    swap = np.array([lookup[(v, i)] for i, v in points_q], dtype=np.int64)

    def keys(ti, pi, tv, pv):
        return _canonical_keys(ti, pi, tv, pv, n_phi, M_h)

    # axial/diagonal rows: (a, b, type, k, j)
    a_i = elev_idx[:, None, None, None, None]
    b_i = elev_idx[None, :, None, None, None]
    j = np.arange(M_az)[None, None, None, None, :]
    k = np.arange(a_n)[None, None, None, :, None]
    typ = np.arange(2)[None, None, :, None, None]
    pv_q = j
    pi_q = np.where(typ == 0, pv_q - k * slice_q, k * slice_q - pv_q)
    az_keys = keys(a_i, pi_q, b_i, pv_q)
    az_keys = np.broadcast_to(az_keys, (e_n, e_n, 2, a_n, M_az))

    corner_keys = keys(
        elev_idx[:, None, None], points_q[None, None, :, 0], elev_idx[None, :, None],
        points_q[None, None, :, 1],
    )
    corner_keys = np.broadcast_to(corner_keys, (e_n, e_n, C))

    if p.hv:
        h_keys = keys(
            elev_idx[:, None, None], points_q[None, :, None, 0], np.arange(M_h)[None, None, :],
            points_q[None, :, None, 1],
        )
        h_keys = np.broadcast_to(h_keys, (e_n, C, M_h))
    else:
        h_keys = np.zeros((e_n, C, 0), dtype=np.int64)

    all_keys = np.concatenate([az_keys.ravel(), h_keys.ravel(), corner_keys.ravel()])
    uniq, inv = np.unique(all_keys, return_inverse=True)
    inv = inv.astype(np.int32)
    n_az, n_h = az_keys.size, h_keys.size
    az_u = inv[:n_az].reshape(az_keys.shape)
    h_u = inv[n_az : n_az + n_h].reshape(h_keys.shape)
    corner_u = inv[n_az + n_h :].reshape(corner_keys.shape)

    # decode canonical directions
    pv = uniq % n_phi
    r = uniq // n_phi
    tv = r % M_h
    r = r // M_h
    pi = r % n_phi
    ti = r // n_phi
    dirs = pair_directions(h_t, q_phi, p.phi_0, ti, pi, tv, pv)

    initial = np.zeros(len(uniq), dtype=bool)
    initial[corner_u.ravel()] = True

    # --- distinct physical slices (dedupe reciprocal images and theta = 0 collapses) ---
    def distinct_rows(u_rows):
        if u_rows.shape[-1] == 0:
            return np.zeros(0, dtype=np.int64)
        srt = np.sort(u_rows, axis=1)
        nontrivial = srt[:, 0] != srt[:, -1]  # a slice through one sample only is no slice
        _, first = np.unique(srt, axis=0, return_index=True)
        first = np.sort(first)
        return first[nontrivial[first]]

    az_flat = az_u.reshape(-1, M_az)
    rows_az = distinct_rows(az_flat)
    h_flat = h_u.reshape(-1, M_h)
    rows_h = distinct_rows(h_flat)
    # a flattened az row index is ((a * e_n + b) * 2 + type) * a_n + k
    row_type = (rows_az // a_n) % 2
    counts = {
        "axial": int(np.sum(row_type == 0)),
        "diagonal": int(np.sum(row_type == 1)),
        "horizontal": int(len(rows_h)),
    }

    return SliceStructure(
        placement=p,
        elev=elev,
        az_t=az_t,
        az_u=np.ascontiguousarray(az_u),
        h_t=h_t,
        h_u=np.ascontiguousarray(h_u),
        points=points_q * q_phi,
        swap=swap,
        corner_u=np.ascontiguousarray(corner_u),
        dirs=dirs,
        initial=initial,
        rows_az=rows_az,
        rows_h=rows_h,
        az_level=az_level,
        h_level=h_level,
        keys=uniq,
        counts=counts,
    )
