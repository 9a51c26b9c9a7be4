"""Adaptive sampling along the slices (paper Sec. 4, Algorithms 1 and 2; docs/decisions.md decision 3).

One acquisition's sampler is one object, :class:`Sampler`: the placement's geometry (with
its top-k bound and value transform), the cumulative batch targets of Algorithm 1 and the
budget. Shaped like an Optax transformation: :meth:`Sampler.init` builds a state whose
``pending`` mask holds the first requests (all slice intersections); :meth:`Sampler.step`
absorbs the values measured for the pending samples and returns a state whose ``pending``
mask holds the next batch (one ASI iteration); :meth:`Sampler.done` says when to stop.
Everything is pure and works on fixed-capacity arrays over the ``U`` canonical samples a
placement can reach, so a simulated acquisition (:func:`run`, with a table of values or a
traceable model as the measurement) runs wholly inside ``jit`` and ``vmap``s across
materials, while the hardware runner calls the same ``step`` from a host loop.

Decisions (documented in docs/reconstruction.md and docs/decisions.md):

* leave-one-out (LOO) error of a sample on a slice: linear interpolation from its two
  neighbouring samples on that slice (periodic slices wrap); distance = max over channels
  of the absolute difference;
* an end sample of a non-periodic (horizontal) slice has a single neighbour: its error is
  the max-channel absolute difference to that neighbour (zeroth-order prediction);
* candidates are midpoints of neighbouring pairs, weighted by the larger LOO error of the
  pair; a candidate reached from several slices keeps its largest weight;
* intervals shorter than ``min_step`` are not split;
* the first ``n_i`` distinct candidates by descending weight are measured; ties are broken
  by the canonical sample id (deterministic);
* batch sizes follow Algorithm 1 (``p1`` batches sharing ``k (n - n0)``, then ``p2`` sharing
  ``(1 - k)(n - n0)``) as cumulative targets, so rounding never changes the total; a batch
  that cannot be filled is topped up by later ones, and the run stops with exactly ``n``
  samples or with ``exhausted`` set when no candidate is left.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from slicejax._jit import backend_jit, device_array
from slicejax.errors import BudgetError
from slicejax.interp1d import _take
from slicejax.slices import SliceStructure
from slicejax.transform import TransformSpec, ValueTransform, offset_from

__all__ = [
    "Sampler",
    "ModelMeasure",
    "SamplerGeometry",
    "SamplerState",
    "BudgetError",
    "geometry",
    "schedule",
    "init",
    "step",
    "is_done",
    "run",
    "batch_cap_for",
]

MAX_EXTRA_ITERATIONS = 64  # top-up batches allowed after the schedule before giving up


class SamplerGeometry(eqx.Module):
    """Device arrays of the distinct slices the sampler works on.

    Attributes:
        u_az: (R_az, M_az) sample id at each grid position of each distinct axial/diagonal
            slice (periodic, parameter phi_v in degrees).
        t_az: (M_az,) phi_v of the positions, degrees.
        u_h: (R_h, M_h) sample ids along each distinct horizontal slice (non-periodic).
        t_h: (M_h,) theta_v of the positions, degrees.
        initial: (U,) intersections (the first requests).
        min_step: intervals shorter than this (degrees) are not split.
        level_az, level_h: grid positions per initial interval of a row (a power of 2);
            the initial positions (multiples of it) are always measured, which bounds every
            neighbour search to one initial interval.
        batch_cap: static size of the top-k selection (0: use the exact bisection); larger
            batches take several top-k chunks, so results never depend on it.
        transform: the value domain of the leave-one-out weights (:mod:`slicejax.transform`);
            its offset is fixed from the intersections when the first batch is absorbed.
    """

    u_az: Int[Array, "Raz Maz"]
    t_az: Float[Array, " Maz"]
    u_h: Int[Array, "Rh Mh"]
    t_h: Float[Array, " Mh"]
    initial: Bool[Array, " U"]
    min_step: float = eqx.field(static=True)
    level_az: int = eqx.field(static=True, default=1)
    level_h: int = eqx.field(static=True, default=1)
    batch_cap: int = eqx.field(static=True, default=0)
    transform: TransformSpec = eqx.field(static=True, default=TransformSpec())


def geometry(structure: SliceStructure, batch_cap: int = 0,
             transform: TransformSpec = TransformSpec()) -> SamplerGeometry:
    """Device arrays for the sampler from a host-side :class:`SliceStructure`."""
    M_az = structure.az_u.shape[-1]
    M_h = structure.h_u.shape[-1]
    u_az = structure.az_u.reshape(-1, M_az)[structure.rows_az]
    u_h = structure.h_u.reshape(-1, M_h)[structure.rows_h] if M_h else np.zeros((0, 1), np.int32)
    t_h = structure.h_t if M_h else np.zeros(1)
    return SamplerGeometry(
        u_az=device_array(u_az, jnp.int32),
        t_az=device_array(structure.az_t),
        u_h=device_array(u_h, jnp.int32),
        t_h=device_array(t_h),
        initial=device_array(structure.initial),
        min_step=float(structure.placement.min_step),
        level_az=int(structure.az_level),
        level_h=int(structure.h_level) if M_h else 1,
        batch_cap=int(batch_cap),
        transform=transform,
    )


def batch_cap_for(targets, n0: int) -> int:
    """A static top-k bound covering every scheduled batch, the first (from the n0
    intersections) included, rounded up to a power of two so nearby budgets share one
    compilation."""
    d = int(np.max(np.diff(np.concatenate([[n0], np.asarray(targets)])), initial=1))
    return 1 << max(d - 1, 1).bit_length()


def schedule(n: int, n0: int, k: float = 0.9, p1: int = 5, p2: int = 5) -> np.ndarray:
    """Cumulative sample-count targets after each ASI batch (Algorithm 1).

    Returns an int array of length ``p1 + p2`` ending in ``n``.
    """
    if n < n0:
        raise BudgetError(f"n = {n} is smaller than n0 = {n0}, the number of slice intersections")
    if not 0.0 <= k <= 1.0:
        raise BudgetError(f"k = {k} must be in [0, 1]")
    if p1 < 0 or p2 < 0 or p1 + p2 == 0:
        raise BudgetError(f"p1 = {p1}, p2 = {p2} must be >= 0 with p1 + p2 > 0")
    extra = n - n0
    fr = [k * (i + 1) / p1 for i in range(p1)] if p1 else []
    fr += [k + (1.0 - k) * (i + 1) / p2 for i in range(p2)] if p2 else []
    if not p2:
        fr[-1] = 1.0
    t = n0 + np.floor(np.asarray(fr) * extra + 0.5).astype(np.int64)
    t[-1] = n
    return np.maximum.accumulate(t)


class SamplerState(NamedTuple):
    """State of an acquisition.

    Attributes:
        measured: (U,) samples already measured.
        values: (U, 3) their values (1/sr); meaningless where not measured.
        step_of: (U,) batch index that chose each sample (0 = intersections), -1 if never.
        pending: (U,) the requested batch, to be measured next.
        it: index of the pending batch.
        exhausted: no candidate was left before the budget was reached.
        offset: (3,) the value transform's offset (zeros without a transform).
        decide: (U, 3) the measured values in the transform's domain, each transformed once
            when absorbed (other entries are never read); (0, 3) without a transform.
    """

    measured: Bool[Array, " U"]
    values: Float[Array, "U 3"]
    step_of: Int[Array, " U"]
    pending: Bool[Array, " U"]
    it: Int[Array, ""]
    exhausted: Bool[Array, ""]
    offset: Float[Array, "3"]
    decide: Float[Array, "U 3"]


def init(geom: SamplerGeometry, dtype=None) -> SamplerState:
    """A fresh state whose pending batch is the set of slice intersections."""
    U = geom.initial.shape[0]
    dtype = dtype or jnp.zeros(()).dtype
    return SamplerState(
        measured=jnp.zeros(U, bool),
        values=jnp.zeros((U, 3), dtype),
        step_of=jnp.full(U, -1, jnp.int32),
        pending=geom.initial,
        it=jnp.zeros((), jnp.int32),
        exhausted=jnp.zeros((), bool),
        offset=jnp.zeros(3, dtype),
        decide=jnp.zeros((U if geom.transform.kind != "none" else 0, 3), dtype),
    )


def _pending_ids(csum, start, size: int):
    """Ids of the pending samples of ranks start .. start + size - 1 in id order (U past the
    last), from ``csum``, the cumulative count of the pending mask: a binary search per rank
    instead of a pass over all U samples per chunk."""
    r = start + jnp.arange(1, size + 1, dtype=csum.dtype)
    return jnp.searchsorted(csum, r, side="left")


def _chunked(csum, chunk: int, body, carry):
    """``carry = body(ids, carry)`` for the pending ids, ``chunk`` at a time."""
    total = csum[-1]

    def one(c):
        j, x = c
        return j + 1, body(_pending_ids(csum, j * chunk, chunk), x)

    return lax.while_loop(lambda c: c[0] * chunk < total, one, (jnp.zeros((), csum.dtype), carry))[1]


def _neighbours(m, block: int, periodic: bool):
    """Previous/next measured index strictly before/after every position of every row.

    Rows are made of initial intervals of ``block`` positions whose first position is always
    measured (non-periodic rows have one more, final, always-measured position), so the
    searches run within one interval: scans of length ``block`` instead of the whole row.
    Returns (prev, nxt) with -1 / M where there is none (non-periodic rows) and, on periodic
    rows, indices wrapped around the row (the caller adds the period to their parameter).
    """
    R, M = m.shape
    nb = M // block if periodic else (M - 1) // block
    body = m[:, : nb * block].reshape(R, nb, block)
    j = jnp.arange(block)
    base = (jnp.arange(nb) * block)[None, :, None]
    last_in = lax.cummax(jnp.where(body, j, -1), axis=2) + base  # >= base: block start measured
    first_in = lax.cummin(jnp.where(body, j, block), axis=2, reverse=True) + base
    block_last = last_in[:, :, -1]  # (R, nb)
    if periodic:
        before = jnp.roll(block_last, 1, axis=1)  # wraps the first block to the row's last
    else:
        before = jnp.concatenate([jnp.full((R, 1), -1), block_last[:, :-1]], axis=1)
    prev = jnp.concatenate([before[:, :, None], last_in[:, :, :-1]], axis=2).reshape(R, nb * block)
    after = jnp.broadcast_to((jnp.arange(nb) * block + block)[None, :, None], (R, nb, 1))
    nxt = jnp.concatenate([first_in[:, :, 1:], after], axis=2).reshape(R, nb * block)
    if periodic:
        nxt = jnp.where(nxt >= M, nxt - M, nxt)
    else:  # the final position: always measured, no successor
        prev = jnp.concatenate([prev, block_last[:, -1:]], axis=1)
        nxt = jnp.concatenate([nxt, jnp.full((R, 1), M)], axis=1)
    return prev, nxt


def _group_weights(u_rows, t, periodic: bool, block: int, min_step: float, measured, values):
    """Candidate ids and weights of one group of slices (Algorithm 2, steps 1-2).

    Returns (cand_u, weight) of shape (R, M): the candidate at the midpoint of the interval
    that starts at each measured position, with weight -1 where there is none.
    """
    R, M = u_rows.shape
    period = 360.0
    m = measured[u_rows]
    v = values[u_rows]
    idx = jnp.broadcast_to(jnp.arange(M), (R, M))
    prev, nxt = _neighbours(m, block, periodic)
    tj = jnp.broadcast_to(t, (R, M))
    if periodic:
        # neighbours always exist on a periodic row (possibly the sample itself, one period away)
        has_prev = jnp.ones((R, M), bool)
        has_next = has_prev
        prev_i, next_i = prev, nxt
        t_prev = t[prev_i] - jnp.where(prev_i >= idx, period, 0.0)
        t_next = t[next_i] + jnp.where(next_i <= idx, period, 0.0)
    else:
        has_prev = prev >= 0
        has_next = nxt < M
        prev_i = jnp.clip(prev, 0, M - 1)
        next_i = jnp.clip(nxt, 0, M - 1)
        t_prev = t[prev_i]
        t_next = t[next_i]
    v_prev = _take(v, prev_i)
    v_next = _take(v, next_i)
    span = t_next - t_prev
    s = jnp.where(span > 0, (tj - t_prev) / jnp.where(span > 0, span, 1.0), 0.5)
    lerp = v_prev + (v_next - v_prev) * s[..., None]
    err_both = jnp.max(jnp.abs(v - lerp), axis=-1)
    err_prev = jnp.max(jnp.abs(v - v_prev), axis=-1)
    err_next = jnp.max(jnp.abs(v - v_next), axis=-1)
    err = jnp.where(
        has_prev & has_next,
        err_both,
        jnp.where(has_prev, err_prev, jnp.where(has_next, err_next, 0.0)),
    )
    err = jnp.where(m, err, 0.0)

    # interval [j, next_i) starting at each measured j
    gap = jnp.where(next_i > idx, next_i - idx, next_i - idx + M) if periodic else next_i - idx
    length = t_next - tj
    weight = jnp.maximum(err, _take(err, next_i))
    ok = m & has_next & (gap >= 2) & (length >= min_step - 1e-9)
    mid = (idx + gap // 2) % M
    cand_u = _take(u_rows, mid)
    return jnp.where(ok, cand_u, -1), jnp.where(ok, weight, -1.0)


def candidate_weights(geom: SamplerGeometry, measured, values) -> Float[Array, " U"]:
    """Weight of every canonical sample as a candidate (-1 where it is none)."""
    U = measured.shape[0]
    w = jnp.full(U, -1.0, values.dtype)
    groups = [(geom.u_az, geom.t_az, True, geom.level_az)]
    if geom.u_h.shape[0] > 0:
        groups.append((geom.u_h, geom.t_h, False, geom.level_h))
    for u_rows, t, periodic, block in groups:
        cu, cw = _group_weights(u_rows, t, periodic, block, geom.min_step, measured, values)
        cu = jnp.where(cu >= 0, cu, U)  # out of range: dropped by the scatter
        w = w.at[cu.ravel()].max(cw.ravel().astype(w.dtype), mode="drop")
    return jnp.where(measured, -1.0, w)


def _select_bisect(w, k):
    valid = w >= 0
    k = jnp.minimum(k, valid.sum())
    itype = jnp.int64 if w.dtype == jnp.float64 else jnp.int32
    nbits = 64 if itype == jnp.int64 else 32
    bits = lax.bitcast_convert_type(jnp.where(valid, w, 0.0), itype)
    hi0 = jnp.max(jnp.where(valid, bits, 0)) + 1

    def body(_, lohi):
        lo, hi = lohi
        mid = lo + (hi - lo) // 2
        c = jnp.sum(valid & (bits >= mid))
        return jnp.where(c >= k, mid, lo), jnp.where(c >= k, hi, mid)

    lo, _ = lax.fori_loop(0, nbits, body, (jnp.zeros((), itype), hi0.astype(itype)))
    gt = valid & (bits > lo)
    eq = valid & (bits == lo)
    # ties at the threshold: the first `need` of them in index order, those below the
    # smallest cut c with `need` of them before it (a second bisection: it compiles faster
    # than a cumulative sum over all U entries)
    need = k - gt.sum()
    idx = jnp.arange(w.shape[0])

    def cut_body(_, lohi):
        lo_c, hi_c = lohi
        mid = (lo_c + hi_c) // 2
        enough = jnp.sum(eq & (idx < mid)) >= need
        return jnp.where(enough, lo_c, mid + 1), jnp.where(enough, mid, hi_c)

    steps = int(w.shape[0]).bit_length() + 1
    cut, _ = lax.fori_loop(0, steps, cut_body, (jnp.zeros((), idx.dtype), jnp.asarray(w.shape[0], idx.dtype)))
    return (gt | (eq & (idx < cut))) & (k > 0)


def _select_topk(w, k, cap: int):
    """Chunks of ``cap`` by ``lax.top_k`` (descending, equal values in index order), each
    taken out of w before the next: one chunk when k <= cap, the same order in all."""

    def chunk(c):
        w, sel, left, _ = c
        vals, idx = lax.top_k(w, cap)
        keep = (jnp.arange(cap) < left) & (vals >= 0)
        taken = keep.sum(dtype=jnp.int32)
        # only the top values may be used: XLA then runs a top-k, else a sort of all of w
        w = w.at[idx].set(jnp.where(keep, -1.0, w[idx]).astype(w.dtype))
        return w, sel.at[idx].set(sel[idx] | keep), left - taken, taken == cap

    init = (w, jnp.zeros(w.shape[0], bool), jnp.asarray(k).astype(jnp.int32), jnp.ones((), bool))
    return lax.while_loop(lambda c: (c[2] > 0) & c[3], chunk, init)[1]


def select_top(w: Float[Array, " U"], k: Int[Array, ""], cap: int = 0) -> Bool[Array, " U"]:
    """Mask of the k largest non-negative entries of w (ties: lowest index first).

    With a static ``cap`` this takes ``lax.top_k`` of ``cap`` entries (a few ms for a million
    entries on a CPU), as many times as k needs (once when k <= cap). With ``cap = 0``, an
    exact bisection on the IEEE bit patterns of the non-negative weights (monotone in the
    value) finds the k-th largest and ties are filled in index order. Both give the same
    mask.
    """
    # the candidates as both rank them: NaN (which top_k would put first) and negatives are
    # none, -0 is 0 (its bit pattern would sort below every other)
    w = jnp.where(w > 0, w, jnp.where(w == 0, 0.0, -1.0)).astype(w.dtype)
    if cap <= 0 or cap >= w.shape[0]:
        return _select_bisect(w, k)
    return _select_topk(w, k, cap)


def step(
    geom: SamplerGeometry,
    targets: Int[Array, " P"],
    n: Int[Array, ""],
    state: SamplerState,
    values_in: Float[Array, "U 3"],
) -> SamplerState:
    """Absorb the values measured for the pending batch and request the next one.

    Args:
        geom: the placement's sampler geometry.
        targets: cumulative count targets (:func:`schedule`).
        n: the budget.
        state: current state; its ``pending`` samples have been measured.
        values_in: (U, 3) array holding the measured values at the pending samples (other
            entries are ignored; a simulation passes the whole truth table).

    Returns:
        The new state; ``pending`` is the next batch (empty when done).
    """
    pend = state.pending
    dtype = state.values.dtype
    values = jnp.where(pend[:, None], values_in.astype(dtype), state.values)
    measured = state.measured | pend
    step_of = jnp.where(pend, state.it, state.step_of)
    count = measured.sum()
    P = targets.shape[0]
    it = state.it + 1  # index of the batch being chosen now (1..P are scheduled)
    target = jnp.where(it <= P, targets[jnp.clip(it - 1, 0, P - 1)], n)
    k = jnp.clip(jnp.minimum(target, n) - count, 0)
    offset, decide = state.offset, state.decide
    if geom.transform.kind != "none":
        # the offset is fixed by the first batch (the intersections) and each value is
        # transformed once, when absorbed
        offset = lax.cond(state.it == 0,
                          lambda: offset_from(values_in.astype(dtype), pend, geom.transform.rel),
                          lambda: offset)
        fresh = ValueTransform(offset, geom.transform.kind).forward(values_in.astype(dtype))
        decide = jnp.where(pend[:, None], fresh, decide)
    w = candidate_weights(geom, measured, values if geom.transform.kind == "none" else decide)
    sel = select_top(w, k, geom.batch_cap)
    exhausted = (count < n) & ~jnp.any(w >= 0)
    exhausted = exhausted | (it > P + MAX_EXTRA_ITERATIONS)
    sel = sel & ~exhausted
    return SamplerState(measured, values, step_of, sel, it, exhausted, offset, decide)


def is_done(state: SamplerState, n) -> Bool[Array, ""]:
    """True when nothing is pending and the budget is reached or no candidate is left."""
    return ~jnp.any(state.pending) & ((state.measured.sum() >= n) | state.exhausted)


class Sampler(eqx.Module):
    """The sampler of one acquisition: what :func:`step` needs besides the state.

    A pytree of device arrays (its static parts in the geometry), so it passes into ``jit``
    and ``vmap`` like any argument: budgets of one geometry share one compilation.

    Attributes:
        geom: the placement's geometry, with its top-k bound and value transform.
        targets: (P,) cumulative count targets (:func:`schedule`).
        n: the budget.
    """

    geom: SamplerGeometry
    targets: Int[Array, " P"]
    n: Int[Array, ""]

    @property
    def transform(self) -> TransformSpec:
        return self.geom.transform

    @property
    def max_batches(self) -> int:
        """Batches a host loop may need: ``step`` gives up after P + MAX_EXTRA_ITERATIONS,
        and one more absorbs the last."""
        return int(self.targets.shape[-1]) + MAX_EXTRA_ITERATIONS + 2

    def init(self, dtype=None) -> SamplerState:
        """A fresh state whose pending batch is the set of slice intersections."""
        return init(self.geom, dtype)

    def step(self, state: SamplerState, values: Float[Array, "U 3"]) -> SamplerState:
        """Absorb the values (U, 3) measured at ``state.pending`` (other entries are
        ignored) and request the next batch (:func:`step`)."""
        return step(self.geom, self.targets, self.n, state, values)

    def done(self, state: SamplerState) -> Bool[Array, ""]:
        """True when nothing is pending and the budget is reached or no candidate is left."""
        return is_done(state, self.n)


class ModelMeasure(eqx.Module):
    """A traceable measurement for :func:`run`: ``model`` (a pytree mapping a (4,)
    direction pair to (3,) values, e.g. a BRDF) at the directions of the requested ids.

    Attributes:
        model: the simulated material.
        dirs: (U, 4) canonical direction pairs, in the units ``model`` takes.
    """

    model: Any
    dirs: Float[Array, "U 4"]

    def __call__(self, ids: Int[Array, " C"]) -> Float[Array, "C 3"]:
        return jax.vmap(self.model)(self.dirs[ids])


def _measure_pending(measure, chunk: int, state: SamplerState) -> Float[Array, "U 3"]:
    """``state.values`` with the pending samples measured by ``measure`` (ids -> values),
    ``chunk`` pending ids at a time (ranked in id order; a last partial chunk is padded
    with the id U - 1 and its values dropped): one pass over U per batch."""
    U = state.pending.shape[0]

    def one_chunk(idx, vals):
        got = measure(jnp.minimum(idx, U - 1)).astype(vals.dtype)
        return vals.at[idx].set(got, mode="drop")

    return _chunked(jnp.cumsum(state.pending), chunk, one_chunk, state.values)


def run(sampler: Sampler, measure, chunk: int = 0, dtype=None) -> SamplerState:
    """A whole simulated acquisition; pure (jit it, vmap it over tables or models).

    Args:
        sampler: the acquisition's sampler.
        measure: the simulated device: either a (U, 3) table of the values at every
            canonical sample, or a traceable function from (chunk,) sample ids to their
            (chunk, 3) values, called only for pending samples, so a model is evaluated
            where the sampler asks instead of at all U samples first (U is 0.03-11 M; a
            budget is far fewer).
        chunk: ids per call of a function ``measure`` (static; bounds its memory).
        dtype: dtype of the state's values (default: the table's, else the default float).

    Returns:
        The final state.
    """
    if callable(measure):
        if chunk <= 0:
            raise ValueError("a measurement function needs chunk > 0 (ids per call)")
        dtype = dtype or jnp.zeros(()).dtype

        def body(s):
            return sampler.step(s, _measure_pending(measure, chunk, s))
    else:
        dtype = dtype or measure.dtype

        def body(s):
            return sampler.step(s, measure)

    # the loop body is the only place step (and a model) is traced: its first pass absorbs
    # init's pending batch, the intersections (tracing that step apart would compile it twice)
    return lax.while_loop(lambda s: ~sampler.done(s), body, sampler.init(dtype))


# default compiler options (CPU_KERNEL_OPTIONS make these loops slower); the traces kept on disk
run_jit = backend_jit(run, cpu_options={}, static_argnames=("chunk", "dtype"), persist=True)
