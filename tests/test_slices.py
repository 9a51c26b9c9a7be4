"""Slice geometry against a brute-force pure-Python reference with exact fractions."""

import math
from fractions import Fraction as F

import numpy as np
import pytest

from slicejax.slices import Placement, PlacementError, build_structure, elevations

PAPER_AS = (12, 20, 36, 60, 180)
PAPER_ES = (6, 8, 10, 12, 14, 16, 20, 28)


def brute_force_n0(e_s: int, a_s: int, theta_max: int = 80) -> int:
    """Distinct physical samples at all slice intersections, in exact arithmetic.

    Shares no code with slicejax: elevations from the paper's formula, intersections of
    axial phi_i = phi_v - alpha and diagonal phi_i = beta - phi_v, phi := 0 at theta = 0,
    and Helmholtz reciprocity. Elevations are exact Fractions; azimuths are exact integers
    in half degrees (alpha, beta are multiples of a_s, so (alpha + beta) / 2 is a multiple
    of a_s / 2).
    """
    e_s, tm = F(e_s), F(theta_max)
    e_n = math.ceil(tm / e_s) + 1
    elev = [k * e_s for k in range(e_n - 1)] + [tm]
    a_n = 360 // a_s
    assert a_n * a_s == 360
    # intersections in one subspace, half-degree units
    pts = set()
    for ka in range(a_n):
        for kb in range(a_n):
            alpha, beta = 2 * ka * a_s, 2 * kb * a_s
            for extra in (0, 360):
                pv = ((alpha + beta) // 2 + extra) % 720
                pi = (beta - pv) % 720
                assert (pv - pi - alpha) % 720 == 0  # on the axial slice too
                pts.add((pi, pv))
    assert len(pts) == 2 * a_n * a_n
    seen = set()
    for ti in elev:
        for tv in elev:
            for pi, pv in pts:
                a = (ti, pi if ti else 0, tv, pv if tv else 0)
                b = (a[2], a[3], a[0], a[1])
                seen.add(min(a, b))
    return len(seen)


@pytest.mark.parametrize("a_s", PAPER_AS)
@pytest.mark.parametrize("e_s", PAPER_ES)
def test_n0_matches_brute_force(e_s, a_s):
    st = build_structure(Placement(e_s, a_s))
    assert st.n0 == brute_force_n0(e_s, a_s)
    assert len(st.elev) ** 2 == st.summary()["subspaces"]


def test_sparsest_placement_has_55_initial_samples():
    # paper Sec. 8.4: e_s = 28, a_s = 180 gives 55 intersections
    assert build_structure(Placement(28, 180)).n0 == 55


def test_elevations_formula():
    assert elevations(28, 80).tolist() == [0, 28, 56, 80]
    assert elevations(20, 80).tolist() == [0, 20, 40, 60, 80]
    assert elevations(6, 80).tolist() == [6 * k for k in range(14)] + [80]


@pytest.mark.parametrize(
    "kw, msg",
    [
        ({"e_s": 10, "a_s": 7}, "a_s = 7 must divide 360"),
        ({"e_s": 0, "a_s": 36}, "e_s = 0 must be > 0"),
        ({"e_s": -5, "a_s": 36}, "e_s = -5 must be > 0"),
        ({"e_s": 10, "a_s": 36, "theta_max": 90}, "theta_max = 90 must be in (0, 90)"),
        ({"e_s": 10, "a_s": 36, "theta_max": 0}, "theta_max = 0 must be in (0, 90)"),
    ],
)
def test_invalid_placements_rejected(kw, msg):
    with pytest.raises(PlacementError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        Placement(**kw)


def _reciprocal(d):
    return d[:, [2, 3, 0, 1]]


def test_sample_ids_canonical():
    st = build_structure(Placement(20, 60))
    ids = np.arange(st.n_samples)
    assert (st.sample_ids(st.dirs) == ids).all()
    assert (st.sample_ids(_reciprocal(st.dirs)) == ids).all()
    # at theta = 0 any azimuth names the same sample
    d = st.dirs.copy()
    d[:, 1] = np.where(d[:, 0] == 0, 123.0, d[:, 1])
    assert (st.sample_ids(d) == ids).all()
    assert st.sample_ids([[1.234, 0, 20, 0]])[0] == -1


def test_rows_start_at_intersections():
    st = build_structure(Placement(16, 60))
    # initial positions of every axial/diagonal row are intersection samples
    lev = st.az_level
    assert st.initial[st.az_u[..., ::lev]].all()
    # horizontal rows meet the elevations at intersection samples
    assert st.initial[st.h_u[..., :: st.h_level]].all()
    # and the intersection samples are exactly the corner samples
    assert st.initial.sum() == len(np.unique(st.corner_u))


def test_axial_and_diagonal_rows_lie_on_their_lines():
    st = build_structure(Placement(20, 36))
    a_n = st.placement.a_n
    d = st.dirs[st.az_u]  # (E, E, 2, a_n, M, 4), canonical (maybe reciprocal) directions
    E = len(st.elev)
    for a in range(1, E):
        for b in range(1, E):
            for k in range(a_n):
                for typ in (0, 1):
                    rows = d[a, b, typ, k]
                    # undo reciprocity where the canonical form swapped the roles
                    sw = ~np.isclose(rows[:, 0], st.elev[a]) | ~np.isclose(rows[:, 2], st.elev[b])
                    rows = np.where(sw[:, None], rows[:, [2, 3, 0, 1]], rows)
                    pi, pv = rows[:, 1], rows[:, 3]
                    line = (pv - pi) if typ == 0 else (pi + pv)
                    off = np.mod(line - k * st.placement.a_s + 1e-9, 360)
                    if a == b and typ == 0:  # reciprocity maps axial alpha onto -alpha here
                        off = np.minimum(off, np.mod(-line - k * st.placement.a_s + 1e-9, 360))
                    assert np.allclose(off, 1e-9)
