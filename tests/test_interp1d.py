"""Slice interpolation (slicejax.interp1d) against NumPy and SciPy on random rows.

Periodic rows are checked against the same data repeated one period either side, where
SciPy's interior PCHIP slopes are the periodic ones; non-periodic rows against SciPy's
PchipInterpolator with its own end conditions, held constant between the measured span
and the ends of the row.
"""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator

from slicejax.interp1d import PERIOD, _nearest_measured, eval_rows, grid_interval, prepare_rows


def _rows(periodic: bool, R=40, M=97, seed=0):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.choice(np.arange(0.25, 360.0 if periodic else 80.0, 0.25), M - 1, replace=False))
    t = np.concatenate([[0.0], t])  # rows start at 0 (periodic ones: phi = 0)
    u = rng.permutation(R * M).reshape(R, M).astype(np.int32)  # sample ids of the positions
    measured = rng.random(R * M) < 0.3
    for r in range(R):  # rows with 1, 2 and 3 measured samples, and a fully measured one
        if r < 4:
            measured[u[r]] = False
            measured[u[r, rng.choice(M, [1, 2, 3, M][r], replace=False)]] = True
        measured[u[r, rng.integers(M)]] = True  # at least one per row
    values = rng.normal(size=(R * M, 3)).cumsum(0)  # a rough signal, of varied sign
    return t, u, measured, values


def _expected(t, u, measured, values, periodic, interp, tq):
    out = []
    for r in range(u.shape[0]):
        m = measured[u[r]]
        x, y = t[m], values[u[r][m]]
        if periodic:
            x = np.concatenate([x - PERIOD, x, x + PERIOD])
            y = np.concatenate([y, y, y])
            q = np.mod(tq, PERIOD)
        else:
            q = np.clip(tq, x[0], x[-1])
        if len(x) == 1:
            out.append(np.broadcast_to(y[0], (len(q), 3)))
        elif interp == "linear" or len(x) == 2:
            out.append(np.stack([np.interp(q, x, y[:, c]) for c in range(3)], 1))
        else:
            out.append(PchipInterpolator(x, y, axis=0)(q))
    return np.stack(out)


@pytest.mark.parametrize("periodic", [True, False])
@pytest.mark.parametrize("interp", ["linear", "pchip"])
def test_rows_match_numpy_and_scipy(periodic, interp):
    t, u, measured, values = _rows(periodic)
    # periodic rows take any phi; non-periodic ones are queried within their grid
    lo, hi = (-30.0, 400.0) if periodic else (t[0], t[-1])
    tq = np.concatenate([np.linspace(lo, hi, 301), t[::5]])  # and the grid positions themselves
    prep = prepare_rows(jnp.asarray(u), jnp.asarray(t), periodic, jnp.asarray(measured),
                        jnp.asarray(values), interp)
    R = u.shape[0]
    got = np.asarray(eval_rows(prep, jnp.arange(R)[:, None], jnp.asarray(tq)[None, :]))
    want = _expected(t, u, measured, values, periodic, interp, tq)
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5 * np.abs(values).max())
    # the grid intervals given in advance give the same values
    j = grid_interval(t, tq, periodic)
    got_j = np.asarray(eval_rows(prep, jnp.arange(R)[:, None], jnp.asarray(tq)[None, :],
                                 jnp.asarray(j)[None, :]))
    np.testing.assert_array_equal(got_j, got)


def test_unknown_interpolation_is_refused():
    t, u, measured, values = _rows(False, R=2, M=5)
    with pytest.raises(ValueError, match="interp = 'cubic'"):
        prepare_rows(jnp.asarray(u), jnp.asarray(t), False, jnp.asarray(measured),
                     jnp.asarray(values), "cubic")


def test_nearest_measured_positions():
    rng = np.random.default_rng(1)
    m = rng.random((9, 50)) < 0.2
    m[0] = False  # none: -1 and M everywhere
    m[1] = True
    last, first = (np.asarray(a) for a in _nearest_measured(jnp.asarray(m)))
    idx = np.arange(50)
    want_last = np.maximum.accumulate(np.where(m, idx, -1), axis=1)
    want_first = np.minimum.accumulate(np.where(m, idx, 50)[:, ::-1], axis=1)[:, ::-1]
    np.testing.assert_array_equal(last, want_last)
    np.testing.assert_array_equal(first, want_first)
    assert (last[0] == -1).all() and (first[0] == 50).all()
