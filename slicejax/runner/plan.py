"""Acquisition plans: what to measure, in which order, and how long it will take.

A plan fixes the placement (from the placement table for the budget ``n``), the algorithm's
parameters (Algorithm 1: ``k``, ``p1``, ``p2``), the initial directions (the slice
intersections) in measurement order, the device profile, and an estimate of the
acquisition time on that device.

**Order within a batch** (:func:`order_batch`). The sampler says *which* samples a batch
holds; the order is free, and on a mechanical device it decides the travel. Each pending
sample is assigned to a slice through it (greedy set cover: the slice holding the most
unassigned pending samples first), the samples of a slice are visited as one continuous
sweep along it (axial/diagonal slices: phi_i and phi_v turn together; a periodic slice is
opened at its largest gap so the sweep never crosses it; horizontal slices: theta_v runs
monotonically), and the sweeps are chained greedily (from where the axes are, the sweep
whose nearer end is reached fastest, swept from that end), then improved by 2-opt (reverse a
stretch of the chain, and each sweep in it, while that shortens the move time), and last by
2-opt on the samples themselves (batches up to 1500 samples), which may cut a sweep across a
wide gap of its slice where visiting other samples in between is faster. Directions are given in the slice's own
coordinates (the orientation in which the device drives that sweep; reciprocal images are
the same sample, docs/decisions.md decision 1) with phi = 0 where theta = 0.

**Naive order**: the canonical sample-id order, as ``slicejax simulate`` records a run.

**Estimate**: the later batches depend on the material, so the plan runs the adaptive
acquisition once on a noise-free simulated device of a reference material
(``estimate_material``) and prices every batch with the travel model of the profile
(:func:`slicejax.runner.profile.travel`), in the optimised and in the naive order.

The plan itself, its file format and its fingerprint are :mod:`slicejax.io.plan_file`.
"""

from __future__ import annotations

import datetime as _dt
import heapq
import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from slicejax.io.device_profile import DeviceProfile, load_profile
from slicejax.io.plan_file import Plan, check_algorithm, check_budget
from slicejax.pipeline import AlgorithmParams, structure_for
from slicejax.runner._host import HostSampler
from slicejax.runner.profile import Travel, _axis_distance, axis_positions, move_seconds, travel
from slicejax.slices import Placement, SliceStructure, pair_directions
from slicejax.transform import TransformSpec

__all__ = [
    "BatchOrder",
    "order_batch",
    "naive_order",
    "initial_order",
    "make_plan",
    "describe",
    "travel_of",
]

DEFAULT_ESTIMATE_MATERIAL = "kurt-brushed-aluminium"


# --------------------------------------------------------------------------- ordering


@dataclass(frozen=True, eq=False)
class _SliceIndex:
    """Distinct slices of a structure with the integer coordinates of their positions.

    Attributes:
        az_ids: (R_az, M_az) sample ids along each axial/diagonal slice.
        az_ti, az_tv: (R_az,) theta_i / theta_v indices into ``h_t``.
        az_pi: (R_az, M_az) phi_i quanta of each position (phi_v quanta = position index).
        h_ids: (R_h, M_h) sample ids along each horizontal slice.
        h_ti, h_pi, h_pv: (R_h,) theta_i index, phi_i and phi_v quanta.
        h_t: (M_h,) theta grid, degrees; q_phi: degrees per phi quantum.
    """

    az_ids: np.ndarray
    az_ti: np.ndarray
    az_tv: np.ndarray
    az_pi: np.ndarray
    h_ids: np.ndarray
    h_ti: np.ndarray
    h_pi: np.ndarray
    h_pv: np.ndarray
    h_t: np.ndarray
    q_phi: float
    dirs: np.ndarray = field(repr=False)
    U: int = 0
    phi_0: float = 0.0  # rotation of the azimuthal lattice (placement.phi_0)


@lru_cache(maxsize=4)
def _slice_index(placement: Placement) -> _SliceIndex:
    st: SliceStructure = structure_for(placement)
    e_n, a_n = len(st.elev), placement.a_n
    M_az = st.az_t.shape[0]
    n_phi = M_az
    slice_q = 2 * st.az_level  # a_s in phi quanta
    f = st.rows_az
    k = f % a_n
    typ = (f // a_n) % 2
    b = (f // (2 * a_n)) % e_n
    a = f // (2 * a_n * e_n)
    j = np.arange(M_az)[None, :]
    pi = np.where(typ[:, None] == 0, j - k[:, None] * slice_q, k[:, None] * slice_q - j)
    C = st.points.shape[0]
    fh = st.rows_h
    ah, c = fh // C, fh % C
    pts_q = np.rint(st.points / (360.0 / n_phi)).astype(np.int64)
    M_h = st.h_t.shape[0]
    return _SliceIndex(
        az_ids=st.az_u.reshape(-1, M_az)[f],
        az_ti=a * st.h_level, az_tv=b * st.h_level, az_pi=np.mod(pi, n_phi),
        h_ids=st.h_u.reshape(-1, M_h)[fh] if M_h and len(fh) else np.zeros((0, max(M_h, 1)), np.int32),
        h_ti=ah * st.h_level, h_pi=pts_q[c, 0], h_pv=pts_q[c, 1],
        h_t=st.h_t, q_phi=360.0 / n_phi, dirs=st.dirs, U=st.n_samples, phi_0=placement.phi_0,
    )


def _pairs(ix: _SliceIndex, ti, pi, tv, pv) -> np.ndarray:
    """Direction pairs (N, 4) in degrees from grid indices, computed with the same
    arithmetic as the structure's canonical directions (index * quantum) so that equal
    samples give bit-equal angles; phi = 0 where theta = 0 (docs/decisions.md decision 1)."""
    return pair_directions(ix.h_t, ix.q_phi, ix.phi_0, ti, pi, tv, pv)


@dataclass(frozen=True)
class BatchOrder:
    """A batch in measurement order.

    Attributes:
        ids: (B,) canonical sample ids.
        directions: (B, 4) direction pairs to drive, degrees.
        end: (4,) axis positions after the last sample, degrees.
        slices: number of sweeps the batch was split into.
    """

    ids: np.ndarray
    directions: np.ndarray
    end: np.ndarray
    slices: int


def _sweep(ix: _SliceIndex, kind: str, r: int, free: np.ndarray):
    """(ids, directions) of the free samples of slice row ``r`` in sweep order, each sample
    once. ``free`` is the (U,) mask of pending, not yet assigned samples."""
    if kind == "az":
        row = ix.az_ids[r]
        pos = np.flatnonzero(free[row])
        _, first = np.unique(row[pos], return_index=True)
        pos = pos[np.sort(first)]
        if len(pos) > 1:
            # a periodic slice: open the cycle at its largest gap (wrap gap included) so the
            # sweep covers 360 degrees minus that gap
            gaps = np.diff(np.concatenate([pos, [pos[0] + ix.az_ids.shape[1]]]))
            g = int(np.argmax(gaps))
            pos = np.roll(pos, -(g + 1))
        d = _pairs(ix, ix.az_ti[r], ix.az_pi[r, pos], ix.az_tv[r], pos)
    else:
        row = ix.h_ids[r]
        pos = np.flatnonzero(free[row])
        _, first = np.unique(row[pos], return_index=True)
        pos = pos[np.sort(first)]
        d = _pairs(ix, ix.h_ti[r], ix.h_pi[r], pos, ix.h_pv[r])
    return row[pos], d


def _cover(ix: _SliceIndex, pend: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Greedy set cover of the pending samples by slices (lazy max-heap of counts; ties go
    to the lower row, axial/diagonal before horizontal, so the result is deterministic)."""
    free = pend.copy()
    heap = []
    for g, ids in ((0, ix.az_ids), (1, ix.h_ids)):
        if ids.shape[0] == 0:
            continue
        cnt = free[ids].sum(axis=1)
        for r in np.flatnonzero(cnt >= 1):
            heap.append((-int(cnt[r]), g, int(r)))
    heapq.heapify(heap)
    sweeps = []
    remaining = int(free.sum())
    # every pop either assigns >= 1 sample or lowers a count, so this ends; the cap is a
    # guard, not a limit that is reached
    for _ in range(len(heap) * 4 + 16):
        if remaining == 0 or not heap:
            break
        negc, g, r = heapq.heappop(heap)
        ids = ix.az_ids[r] if g == 0 else ix.h_ids[r]
        c = int(free[ids].sum())
        if c == 0:
            continue
        if heap and c < -heap[0][0]:
            heapq.heappush(heap, (-c, g, r))
            continue
        u, d = _sweep(ix, "az" if g == 0 else "h", r, free)
        free[u] = False
        remaining -= len(u)
        sweeps.append((u, d))
    for u in np.flatnonzero(free):  # samples on no slice (possible without h/v slices)
        sweeps.append((np.array([u]), ix.dirs[u][None].copy()))
    return sweeps


def _cost_to(profile: DeviceProfile, pos: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Move time (seconds) from axis positions ``pos`` (4,) to each direction pair of
    ``targets`` (S, 4); an azimuth at theta = 0 costs nothing (the axis stays put)."""
    t = targets.copy()
    t[:, 1] = np.where(t[:, 0] == 0, pos[1], t[:, 1])
    t[:, 3] = np.where(t[:, 2] == 0, pos[3], t[:, 3])
    return move_seconds(profile, _axis_distance(profile, pos[None], t))


def _pair_costs(profile: DeviceProfile, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Symmetric move time (seconds) between every direction pair of ``a`` (S, 4) and of
    ``b`` (T, 4): an azimuth counts for nothing where either end has theta = 0 (the hold
    rule of :func:`axis_positions`, made symmetric so that reversing a stretch of the chain
    does not change its cost)."""
    d = _axis_distance(profile, a[:, None, :], b[None, :, :])
    for th, ph in ((0, 1), (2, 3)):
        free = (a[:, None, th] == 0) | (b[None, :, th] == 0)
        d[..., ph] = np.where(free, 0.0, d[..., ph])
    return move_seconds(profile, d)


MAX_2OPT_NODES = 1500  # sweeps or samples; a (2K)^2 cost matrix is 72 MB at this size
MAX_2OPT_PASSES = 50


def _two_opt(profile: DeviceProfile, start: np.ndarray, S: np.ndarray, E: np.ndarray | None = None):
    """Improve a chain of sweeps (first directions ``S``, last directions ``E``, (K, 4),
    in chain order) by 2-opt moves: reversing a stretch of the chain reverses each sweep in
    it. ``E=None`` means single samples (a sweep's first is its last). Returns (order,
    flipped) with order a permutation of range(K). The start position is fixed and the
    chain is open (no return)."""
    K = len(S)
    order = np.arange(K)
    flip = np.zeros(K, bool)
    if K < 2 or K > MAX_2OPT_NODES:
        return order, flip
    single = E is None
    pts = S if single else np.concatenate([S, E])  # endpoint ids: k (first), K + k (last)
    C = _pair_costs(profile, pts, pts)
    c0 = _pair_costs(profile, start[None], pts)[0]

    def ends():
        if single:
            return order, order
        return np.where(flip, order + K, order), np.where(flip, order, order + K)

    first, last = ends()  # endpoint entered first / left last at each chain position
    for _ in range(MAX_2OPT_PASSES):
        improved = False
        for i in range(K):
            js = np.arange(i, K)
            nxt = first[np.minimum(js + 1, K - 1)]
            has_next = js + 1 < K
            # reversing positions i..j: enter at last[j], leave through first[i]
            if i == 0:
                old_in, new_in = c0[first[0]], c0[last[js]]
            else:
                old_in, new_in = C[last[i - 1], first[i]], C[last[i - 1], last[js]]
            old_out = np.where(has_next, C[last[js], nxt], 0.0)
            new_out = np.where(has_next, C[first[i], nxt], 0.0)
            delta = new_in + new_out - old_in - old_out
            j = int(np.argmin(delta))
            if delta[j] < -1e-9:
                jj = i + j
                order[i:jj + 1] = order[i:jj + 1][::-1].copy()
                flip[i:jj + 1] = ~flip[i:jj + 1][::-1]
                first, last = ends()
                improved = True
        if not improved:
            break
    return order, flip


def order_batch(placement: Placement, ids, start, profile: DeviceProfile) -> BatchOrder:
    """The travel-optimised measurement order of a batch (module docstring).

    Args:
        placement: the plan's placement.
        ids: canonical sample ids of the batch (any order).
        start: (4,) axis positions before the batch, degrees.
        profile: device mechanics used as the distance between sweeps.

    Returns:
        The :class:`BatchOrder`; deterministic in (ids as a set, start, profile).
    """
    ix = _slice_index(placement)
    start = np.asarray(start, np.float64).reshape(4)
    ids = np.unique(np.asarray(ids, np.int64))
    if len(ids) == 0:
        return BatchOrder(ids, np.zeros((0, 4)), start, 0)
    pend = np.zeros(ix.U, bool)
    pend[ids] = True
    sweeps = _cover(ix, pend)
    firsts = np.stack([d[0] for _, d in sweeps])
    lasts = np.stack([d[-1] for _, d in sweeps])
    # greedy chain: from where the axes are, the sweep whose nearer end is reached fastest
    left = np.ones(len(sweeps), bool)
    pos = start
    chain, flipped = [], []
    for _ in range(len(sweeps)):
        cf = np.where(left, _cost_to(profile, pos, firsts), np.inf)
        cl = np.where(left, _cost_to(profile, pos, lasts), np.inf)
        i_f, i_l = int(np.argmin(cf)), int(np.argmin(cl))
        rev = bool(cl[i_l] < cf[i_f])
        s = i_l if rev else i_f
        left[s] = False
        chain.append(s)
        flipped.append(rev)
        d = sweeps[s][1][::-1] if rev else sweeps[s][1]
        pos = axis_positions(pos, d)[-1]
    chain, flipped = np.array(chain), np.array(flipped)
    # then 2-opt on the chain (reversing a stretch reverses its sweeps)
    S = np.where(flipped[:, None], lasts[chain], firsts[chain])
    E = np.where(flipped[:, None], firsts[chain], lasts[chain])
    perm, flip2 = _two_opt(profile, start, S, E)
    out_u, out_d = [], []
    for k, f in zip(perm, flip2):
        u, d = sweeps[chain[k]]
        if flipped[k] != f:
            u, d = u[::-1], d[::-1]
        out_u.append(u)
        out_d.append(d)
    u = np.concatenate(out_u)
    d = np.concatenate(out_d)
    # finally 2-opt on the samples themselves: a sweep across a wide gap of its slice may be
    # cut where visiting a neighbouring slice's samples in between is faster
    perm, _ = _two_opt(profile, start, d)
    u, d = u[perm], d[perm]
    assert len(u) == len(ids) and len(np.unique(u)) == len(u)
    return BatchOrder(u, d, axis_positions(start, d)[-1], len(sweeps))


def naive_order(placement: Placement, ids) -> BatchOrder:
    """The batch in canonical sample-id order at the canonical directions (what
    ``slicejax simulate`` records): the baseline the optimised order is compared with."""
    st = structure_for(placement)
    ids = np.unique(np.asarray(ids, np.int64))
    return BatchOrder(ids, st.dirs[ids].copy(), np.zeros(4), len(ids))


# --------------------------------------------------------------------------- plans


def initial_order(placement: Placement, profile: DeviceProfile) -> BatchOrder:
    """Measurement order of the initial batch (the intersections) from the home position."""
    st = structure_for(placement)
    return order_batch(placement, np.flatnonzero(st.initial), profile.home, profile)


def _estimate(placement, algo, n, profile, material: str, progress=None,
              transform: TransformSpec = TransformSpec()) -> dict:
    """Run the acquisition on a noise-free simulated device of ``material`` and price each
    batch in the optimised and the naive order (seconds, degrees)."""
    from slicejax.runner.devices import SimulatedDevice

    dev = SimulatedDevice(material)
    dev.open()
    sampler = HostSampler(placement, algo, n, transform)
    pos = np.asarray(profile.home, np.float64)
    pos_naive = pos.copy()
    tot = naive = None
    batches = []
    for _ in range(sampler.max_batches):
        if sampler.done:
            break
        ids = sampler.pending_ids()
        o = order_batch(placement, ids, pos, profile)
        t = travel(profile, pos, o.directions)
        nv = naive_order(placement, ids)
        tn = travel(profile, pos_naive, nv.directions)
        tot = t if tot is None else tot + t
        naive = tn if naive is None else naive + tn
        batches.append({"batch": sampler.batch, "samples": int(len(ids)), "sweeps": o.slices,
                        "seconds": t.seconds, "seconds_naive": tn.seconds,
                        "travel_deg": t.travel_deg, "travel_deg_naive": tn.travel_deg})
        # one request per sample, exactly as the runner measures, so the values (and with
        # them the later batches) are bit-equal to a real run on this simulated device
        vals = np.concatenate([dev.measure(d[None]).values for d in o.directions])
        sampler.absorb(o.ids, vals)
        pos, pos_naive = t.end, tn.end
        if progress:
            progress(sampler)
    dev.close()
    return {
        "material": material, "method": "noise-free simulated acquisition, travel model of the profile",
        "samples": int(tot.samples), "exhausted": bool(sampler.exhausted),
        "hours": tot.seconds / 3600.0, "hours_naive": naive.seconds / 3600.0,
        "seconds": tot.seconds, "seconds_naive": naive.seconds,
        "travel_deg": tot.travel_deg, "travel_deg_naive": naive.travel_deg,
        "optimised": tot.to_dict(), "naive": naive.to_dict(), "batches": batches,
    }


def make_plan(n: int, placement: Placement, table: str = "",
              algo: AlgorithmParams = AlgorithmParams(), profile: DeviceProfile | None = None,
              estimate_material: str | None = DEFAULT_ESTIMATE_MATERIAL, progress=None,
              transform: TransformSpec = TransformSpec()) -> Plan:
    """Build a plan (and its time estimate unless ``estimate_material`` is None).

    Raises:
        PlanError: n beyond the placement's capacity or bad algorithm parameters.
        slicejax.sampling.BudgetError: n < n0.
    """
    from slicejax import sampling

    profile = profile or load_profile()
    st = structure_for(placement)
    n = check_budget(n, placement)
    algo = check_algorithm(algo.k, algo.p1, algo.p2)
    sampling.schedule(n, st.n0, algo.k, algo.p1, algo.p2)  # validates n >= n0
    init = initial_order(placement, profile)
    est = _estimate(placement, algo, n, profile, estimate_material, progress, transform) if estimate_material else {}
    return Plan(
        n=n, placement=placement, algorithm=algo, n0=st.n0, transform=transform,
        initial_directions=init.directions, profile=profile, table=table, estimate=est,
        created=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    )


def describe(plan: Plan) -> str:
    """Human-readable summary for ``slicejax plan --show``."""
    p, e = plan.placement, plan.estimate
    lines = [
        f"plan: n = {plan.n} samples, placement e_s={p.e_s:g} a_s={p.a_s:g} "
        f"theta_max={p.theta_max:g} (min step {p.min_step:g} deg)"
        + (f" from {plan.table}" if plan.table else ""),
        f"algorithm: k={plan.algorithm.k:g} p1={plan.algorithm.p1} p2={plan.algorithm.p2}; "
        f"n0 = {plan.n0} initial samples",
        f"device profile: {plan.profile.name} (settle {plan.profile.settle_s:g} s, "
        f"{plan.profile.sample_s:g} s per sample)",
        f"ordering: {plan.ordering}",
        f"value transform: {plan.transform.kind}"
        + (f" (offset {plan.transform.rel:g} x the intersections' channel maximum)"
           if plan.transform.kind != "none" else ""),
    ]
    if e:
        gain = (1 - e["hours"] / e["hours_naive"]) * 100 if e.get("hours_naive") else math.nan
        lines += [
            f"estimate ({e.get('material')}): {e['hours']:.2f} h optimised, "
            f"{e['hours_naive']:.2f} h naive order ({gain:.1f} % less)",
            f"travel: {e['travel_deg']:.0f} deg optimised, {e['travel_deg_naive']:.0f} deg naive",
        ]
        for b in e.get("batches", []):
            lines.append(f"  batch {b['batch']:2d}: {b['samples']:6d} samples in {b['sweeps']:5d} "
                         f"sweeps, {b['seconds'] / 3600:.2f} h (naive {b['seconds_naive'] / 3600:.2f} h)")
    lines.append(f"fingerprint: {plan.fingerprint()}")
    return "\n".join(lines)


def travel_of(plan: Plan) -> Travel:
    """Travel of the initial batch from home (used by tests and --show)."""
    return travel(plan.profile, plan.profile.home, plan.initial_directions)
