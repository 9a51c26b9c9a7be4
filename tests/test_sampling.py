"""Adaptive sampling (Algorithms 1 and 2) against hand-computed and brute-force facts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from slicejax import sampling as S
from slicejax.slices import Placement, build_structure


def smooth_table(dirs_deg, scale=1.0, width=0.25):
    """A smooth, reciprocal, coloured test BRDF: Lambertian + a Gaussian highlight in the
    half vector (independent of slicejax's models)."""
    d = np.deg2rad(dirs_deg)
    ti, pi, tv, pv = d.T
    wi = np.stack([np.sin(ti) * np.cos(pi), np.sin(ti) * np.sin(pi), np.cos(ti)], 1)
    wv = np.stack([np.sin(tv) * np.cos(pv), np.sin(tv) * np.sin(pv), np.cos(tv)], 1)
    h = wi + wv
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    spec = scale * np.exp(-((h[:, 0] / width) ** 2 + (h[:, 1] / (2 * width)) ** 2) / h[:, 2] ** 2)
    return np.stack([0.1 + spec, 0.05 + 0.7 * spec, 0.2 + 0.4 * spec], 1)


_RUNS = {}


def run(placement, n, table=None, **kw):
    """(structure, geometry, final state, truth table) of a simulated acquisition; memoised
    so that tests sharing a configuration share its compilation and run."""
    key = (placement, n, table, tuple(sorted(kw.items())))
    if key not in _RUNS:
        _RUNS[key] = _run(placement, n, table, **kw)
    return _RUNS[key]


def _run(placement, n, table=None, **kw):
    st = build_structure(placement)
    tab = jnp.asarray(smooth_table(st.dirs) if table is None else table(st.dirs))
    targets = jnp.asarray(S.schedule(n, st.n0, **kw))
    g = S.geometry(st, batch_cap=S.batch_cap_for(targets, st.n0))
    return st, g, S.run_jit(S.Sampler(g, targets, jnp.asarray(n)), tab), tab


@pytest.mark.parametrize("placement, n", [(Placement(28, 180), 55), (Placement(28, 180), 700),
                                          (Placement(20, 60), 2272), (Placement(14, 36), 8911)])
def test_budget_exact_and_distinct(placement, n):
    st, g, s, _ = run(placement, n)
    m = np.asarray(s.measured)
    assert m.sum() == n  # exactly n distinct canonical samples (ids are distinct by construction)
    assert not bool(s.exhausted)
    assert m[st.initial].all()  # every intersection is measured, in batch 0
    assert (np.asarray(s.step_of)[st.initial] == 0).all()
    # no direction measured twice: canonical directions of measured samples are distinct,
    # and no two of them are reciprocal images of each other
    d = st.dirs[m]
    keys = {tuple(np.round(x, 9)) for x in d}
    assert len(keys) == n
    rec_ids = st.sample_ids(d[:, [2, 3, 0, 1]])
    assert len(np.unique(rec_ids)) == n
    # every sample lies on at least one slice the sampler works on
    on = np.zeros(st.n_samples, bool)
    on[np.asarray(g.u_az).ravel()] = True
    on[np.asarray(g.u_h).ravel()] = True
    assert on[m].all()


def test_schedule_follows_algorithm_1():
    t = S.schedule(1055, 55, k=0.9, p1=5, p2=5)
    assert t[-1] == 1055 and len(t) == 10
    # p1 batches share 0.9 * 1000 = 900, then p2 share 100
    assert np.diff(np.concatenate([[55], t])).tolist() == [180] * 5 + [20] * 5
    with pytest.raises(S.BudgetError, match="n = 40 is smaller than n0 = 55"):
        S.schedule(40, 55)


def _row_geometry(periodic_values=None):
    M = 16
    return S.SamplerGeometry(
        u_az=jnp.arange(M, dtype=jnp.int32)[None],
        t_az=jnp.arange(M) * 22.5,
        u_h=jnp.zeros((0, 1), jnp.int32),
        t_h=jnp.zeros(1),
        initial=jnp.zeros(M, bool).at[jnp.array([0, 4, 8, 12])].set(True),
        min_step=0.5,
        level_az=4,
    )


def test_asi_on_a_periodic_1d_signal_picks_hand_computed_midpoints():
    """Samples at positions 0, 4, 8, 12 (of 16, period 360 deg) with values 0, 0, 1, 0.
    LOO errors: 0 -> 0, 4 -> 0.5, 8 -> 1, 12 -> 0.5. Candidate weights: 2 -> 0.5, 6 -> 1,
    10 -> 1, 14 -> 0.5. Two picks: {6, 10}; three: {2, 6, 10} (tie 2/14 -> lower id)."""
    g = _row_geometry()
    vals = jnp.zeros((16, 3)).at[8].set(1.0)
    w = S.candidate_weights(g, g.initial, vals)
    expect = -np.ones(16)
    expect[[2, 14]] = 0.5
    expect[[6, 10]] = 1.0
    np.testing.assert_allclose(np.asarray(w), expect)
    assert np.flatnonzero(S.select_top(w, jnp.asarray(2))).tolist() == [6, 10]
    assert np.flatnonzero(S.select_top(w, jnp.asarray(3))).tolist() == [2, 6, 10]
    # through step(): batch 1 of a schedule 4 -> 6 -> 7
    sampler = S.Sampler(g, jnp.array([6, 7]), jnp.asarray(7))
    st = sampler.step(sampler.init(), vals)
    assert np.flatnonzero(st.pending).tolist() == [6, 10]


def test_topk_selection_equals_exact_bisection():
    rng = np.random.default_rng(0)
    w = rng.random(5000)
    w[rng.random(5000) < 0.5] = -1.0  # not candidates
    w[::7] = 0.25  # many ties
    w[5:3000:11] = np.nan  # none (a NaN measurement)
    w[6:3000:13] = -0.0  # weight 0
    valid = w >= 0
    for k in (0, 1, 100, 700, 1000, 1024, 2048, 2400, 4000):
        for dt in (jnp.int32, jnp.int64):
            exact = S.select_top(jnp.asarray(w), jnp.asarray(k, dt))
            fast = S.select_top(jnp.asarray(w), jnp.asarray(k, dt), cap=1000)  # k > cap: chunks
            assert (np.asarray(exact) == np.asarray(fast)).all()
            assert int(exact.sum()) == min(k, int(valid.sum()))
            assert valid[np.asarray(exact)].all()
            # the k largest: nothing left out is larger than anything chosen
            assert k == 0 or np.nanmax(np.where(np.asarray(exact) | ~valid, -1, w)) <= w[np.asarray(exact)].min()


def test_asi_non_periodic_end_samples_use_their_single_neighbour():
    """Horizontal-slice rule: an end sample's error is the max-channel difference to its
    only neighbour. Samples at 0, 4, 8 of 9 positions (0..80 deg), values 0, 0, 3."""
    g = S.SamplerGeometry(
        u_az=jnp.zeros((0, 2), jnp.int32), t_az=jnp.array([0.0, 180.0]),
        u_h=jnp.arange(9, dtype=jnp.int32)[None], t_h=jnp.arange(9) * 10.0,
        initial=jnp.zeros(9, bool).at[jnp.array([0, 4, 8])].set(True), min_step=0.5,
        level_h=4,
    )
    vals = jnp.zeros((9, 3)).at[8].set(3.0)
    w = S.candidate_weights(g, g.initial, vals)
    # errors: 0 -> |0-0| = 0, 4 -> |0 - 1.5| = 1.5, 8 -> |3 - 0| = 3
    np.testing.assert_allclose(np.asarray(w)[[2, 6]], [1.5, 3.0])
    assert (np.asarray(w)[[0, 1, 3, 4, 5, 7, 8]] == -1).all()


def test_min_step_stops_splitting():
    # a_s = 180: intervals 90, 45, ... 0.703 (split), 0.35 (not): every reachable position
    # of a row is at most 2**8 per initial interval
    st = build_structure(Placement(28, 180, min_step=0.5))
    assert st.az_level == 256
    assert build_structure(Placement(28, 180, min_step=1.0)).az_level == 128


def test_exhausted_when_no_candidate_left():
    st, g, s, _ = run(Placement(28, 180, min_step=40.0), 10_000)
    assert bool(s.exhausted)
    assert int(s.measured.sum()) < 10_000
    assert int(s.measured.sum()) == st.n_samples  # everything reachable was measured


def test_jit_and_nojit_agree_and_vmap_matches_loop():
    placement, n = Placement(28, 180), 300
    st = build_structure(placement)
    sampler = S.Sampler(S.geometry(st), jnp.asarray(S.schedule(n, st.n0)), jnp.asarray(n))
    tabs = jnp.stack([jnp.asarray(smooth_table(st.dirs, scale=s, width=w))
                      for s, w in ((1.0, 0.2), (3.0, 0.1))])
    batched = jax.jit(jax.vmap(S.run, in_axes=(None, 0)))(sampler, tabs)
    for i in range(2):
        single = S.run_jit(sampler, tabs[i])
        assert (np.asarray(batched.measured[i]) == np.asarray(single.measured)).all()
        assert (np.asarray(batched.step_of[i]) == np.asarray(single.step_of)).all()
    with jax.disable_jit():
        eager = S.run(sampler, tabs[1])
    assert (np.asarray(eager.measured) == np.asarray(batched.measured[1])).all()
    assert (np.asarray(eager.step_of) == np.asarray(batched.step_of[1])).all()


@pytest.mark.parametrize("chunk", [7, 64])
def test_measurement_function_in_chunks_equals_table(chunk):
    """run() with a function measured only at pending ids, a few at a time (the placement
    study's lazy model evaluation), decides exactly as with the whole table: step reads
    values at pending samples only."""
    placement, n = Placement(20, 60), 1500
    st, g, s_tab, tab = run(placement, n)
    sampler = S.Sampler(g, jnp.asarray(S.schedule(n, st.n0)), jnp.asarray(n))
    calls = []

    def measure(ids):
        calls.append(ids.shape)
        return tab[ids]

    s = jax.jit(lambda smp: S.run(smp, measure, chunk))(sampler)
    assert calls and all(c == (chunk,) for c in calls)
    for k in ("measured", "step_of", "values", "offset"):
        np.testing.assert_array_equal(np.asarray(getattr(s, k)), np.asarray(getattr(s_tab, k)), err_msg=k)
    with pytest.raises(ValueError, match="chunk"):
        S.run(sampler, measure)


def test_model_measure_evaluates_at_the_requested_ids():
    dirs = jnp.asarray(np.random.default_rng(1).random((10, 4)))
    m = S.ModelMeasure(lambda d: jnp.stack([d.sum(), d[0], d[3]]), dirs)
    got = m(jnp.array([3, 0, 3]))
    np.testing.assert_array_equal(np.asarray(got[0]), np.asarray(got[2]))
    np.testing.assert_allclose(np.asarray(got[1]), [float(dirs[0].sum()), float(dirs[0, 0]), float(dirs[0, 3])])


def test_host_loop_replays_simulation():
    """The hardware runner's shape: step() from a host loop, values only at pending ids."""
    placement, n = Placement(20, 60), 1500
    st, g, s_sim, tab = run(placement, n)
    sampler = S.Sampler(g, jnp.asarray(S.schedule(n, st.n0)), jnp.asarray(n))
    step = jax.jit(S.Sampler.step)
    state = sampler.init()
    full = np.asarray(tab)
    for _ in range(sampler.max_batches):
        ids = np.flatnonzero(np.asarray(state.pending))
        meas = np.zeros_like(full)
        meas[ids] = full[ids]  # the "device" only answers the requests
        state = step(sampler, state, jnp.asarray(meas))
        if bool(sampler.done(state)):
            break
    assert (np.asarray(state.measured) == np.asarray(s_sim.measured)).all()
    np.testing.assert_array_equal(np.asarray(state.step_of), np.asarray(s_sim.step_of))


def test_pending_ids_are_the_ranked_pending_samples():
    """The measurement loop's ids: those of ranks start.. in id order, then U (as a
    size-bounded nonzero gives them)."""
    pend = jnp.asarray(np.random.default_rng(2).random(1000) < 0.05)
    csum = jnp.cumsum(pend)
    ids = np.flatnonzero(np.asarray(pend))
    for start in (0, 7, len(ids) - 3, len(ids)):
        got = np.asarray(S._pending_ids(csum, start, 8))
        want = np.full(8, 1000)
        part = ids[start:start + 8]
        want[:len(part)] = part
        np.testing.assert_array_equal(got, want)


def test_transformed_values_are_absorbed_once_as_recomputing_them_gives():
    """decide (each value transformed when absorbed, the offset fixed by the first batch)
    equals the transform of the final values at every measured sample, bit for bit; a
    model measured in chunks decides exactly as the table."""
    from slicejax.transform import TransformSpec, ValueTransform, offset_from

    placement, n = Placement(28, 180), 700
    st = build_structure(placement)
    tab = jnp.asarray(smooth_table(st.dirs), jnp.float32)
    targets = jnp.asarray(S.schedule(n, st.n0))
    g = S.geometry(st, S.batch_cap_for(targets, st.n0), TransformSpec("log", 1e-4))
    sampler = S.Sampler(g, targets, jnp.asarray(n))
    s = S.run_jit(sampler, tab)
    m = np.asarray(s.measured)
    np.testing.assert_array_equal(np.asarray(s.offset), np.asarray(offset_from(tab, jnp.asarray(st.initial), 1e-4)))
    again = np.asarray(ValueTransform(s.offset, "log").forward(s.values))
    np.testing.assert_array_equal(np.asarray(s.decide)[m], again[m])
    lazy = jax.jit(lambda smp: S.run(smp, lambda ids: tab[ids], 16, tab.dtype))(sampler)
    for k in ("measured", "step_of", "values", "offset", "decide"):
        np.testing.assert_array_equal(np.asarray(getattr(lazy, k)), np.asarray(getattr(s, k)), err_msg=k)
