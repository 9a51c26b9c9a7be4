"""The cell kernel: the 4D formula on the evaluation grid when every cell of the slice lattice
holds the same pattern of grid points (a_s / phi_step an even integer, true for every
placement of the paper's Table 1 on the 2-degree grid; :func:`cell_geometry`).

In the cell layout the phi plane of a slab is an array [p, jy, jx, cell, channel]: the point
``(p, jy, jx)`` of a cell has local position ``ly = 2 jy + p`` between the axial slices and
``lx = 2 jx + p`` between the diagonal ones, so axial values depend on ``(p, jx, cell)`` only,
diagonal values on ``(p, jy, cell)`` only and corner values on the cell only. At a point,
with F, H, MA functions of (p, jx, cell) and G, J, MD of (p, jy, cell),

    r = max(F + G + y H + x J, min(MA, MD))

hv=True: F = A0 + k00, H = A1 - A0 + (k01 - k00) + x kxy, G = D0, J = D1 - D0 + (k10 - k00),
with A0/A1 (D0/D1) the elevation-weighted axial (diagonal) values, k.. the corner values
of kc = h + v - 3 c and kxy = k11 - k10 - k01 + k00 (the bilinear corner term expanded);
MA/MD are the minima over all four subspaces of the axial/diagonal values, MA also over
the h/v values of the four corners. hv=False (Ref. [2]) sums four such terms, one per
subspace, each times its elevation weight (wt max(r, m) = max(wt r, wt m), wt >= 0).

A grid point thus costs a dozen vector operations on broadcast operands and no gather:
XLA's CPU gathers are scalar loads with index arithmetic, an order of magnitude slower.
The cell and channel axes are innermost, contiguous in every operand (600 floats for
a_s = 36): the vector loops run over them.

Work is split into blocks of B consecutive theta_v slabs of one theta_i that share the
elevation bracket b of theta_v (B = the longest such run): then every table a block reads
is a dynamic slice, and the block's tables (~1 MB) stay in cache between the fusion that
forms them and the one that consumes them. Runs shorter than B take the window
[s, s + B) with s = min(g0, G - B); the slots outside the run are computed and dropped.
The slabs theta_i = 0 and theta_v = 0, where the phi plane collapses to a line, come from
the row y = 0 of a few extra blocks (:func:`_special_values`).
"""

from __future__ import annotations

import hashlib
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Float, Int

from slicejax._jit import device_array
from slicejax.reconstruct.tables import PhiPlane, SliceGeometry, SliceTables
from slicejax.transform import ValueTransform

__all__ = ["CellGeometry", "cell_geometry", "CellReference", "cell_reference", "layout_key",
           "PREPARED_LAYOUT_VERSION", "BlockFactors", "reconstruct", "relative_errors"]


class CellGeometry(eqx.Module):
    """The cell layout of the phi plane (device arrays; build with :func:`cell_geometry`):
    every consistency the kernel relies on was checked against the per-point
    :class:`.tables.PhiPlane` there."""

    idx: Int[Array, "4 2 J Cn"]  # table index of the axial (A0, A1) and diagonal (D0, D1) values
    corner: Int[Array, "4 Cn"]  # corner point of each cell, order 00, 01, 10, 11
    y: Float[Array, "2 J"]  # y of (p, jy)
    x: Float[Array, "2 J"]  # x of (p, jx)
    pos: Int[Array, " P"]  # flat cell-layout index (p, jy, jx, cell) of each phi point
    nat: Int[Array, " P"]  # phi point of each flat cell-layout index (inverse)
    diag: Int[Array, " N"]  # (jx, cell) index of the diagonal point (phi, phi)
    # runs (b, g0, g1) of the theta_v indices g0 <= g < g1 (all > 0) sharing bracket b
    groups: tuple = eqx.field(static=True)


def _cell_layout(L: float, P: int, ax_idx, dg_idx, y, x, corners):
    """Cell layout of the phi plane from the per-point arrays of variant 0, or None when the
    cells do not all hold the same point pattern (``a_s / phi_step`` not an even integer).

    Every consistency the kernel relies on is checked here against the per-point arrays
    (which follow the reference formula), so a layout that is returned is exact."""
    Li = int(round(L))
    if abs(L - Li) > 1e-9 or Li < 2 or Li % 2:
        return None
    J = Li // 2
    ly = np.rint(y * Li).astype(np.int64)
    lx = np.rint(x * Li).astype(np.int64)
    if (
        np.abs(y * Li - ly).max() > 1e-6 or np.abs(x * Li - lx).max() > 1e-6
        or ly.min() < 0 or lx.min() < 0 or ly.max() >= Li or lx.max() >= Li
        or np.any(ly % 2 != lx % 2)
    ):
        return None
    p, jy, jx = ly % 2, ly // 2, lx // 2
    cells, cell = np.unique(corners[0], return_inverse=True)
    Cn = len(cells)
    if Cn * 2 * J * J != P:
        return None
    pos = ((p * J + jy) * J + jx) * Cn + cell
    if len(np.unique(pos)) != P:
        return None

    def table(vals, keys, shape):
        t = np.zeros(shape, vals.dtype)
        t[(slice(None),) * (vals.ndim - 1) + keys] = vals
        got = t[(slice(None),) * (vals.ndim - 1) + keys]
        # y, x differ between cells by rounding only (u / a_s - floor(u / a_s))
        ok = np.array_equal(got, vals) if vals.dtype.kind == "i" else np.allclose(got, vals, 0, 1e-12)
        return t if ok else None

    ax = table(ax_idx, (p, jx, cell), (2, 2, J, Cn))
    dg = table(dg_idx, (p, jy, cell), (2, 2, J, Cn))
    cy = table(y[None], (p, jy), (1, 2, J))
    cx = table(x[None], (p, jx), (1, 2, J))
    cc = table(corners, (cell,), (4, Cn))
    if any(t is None for t in (ax, dg, cy, cx, cc)):
        return None
    nat = np.empty(P, np.int64)
    nat[pos] = np.arange(P)
    N = int(round(np.sqrt(P)))
    diag = pos[np.arange(N) * (N + 1)]  # the points (phi, phi): u = 0, so p = jy = 0
    if N * N != P or diag.max() >= J * Cn:
        return None
    return dict(idx=np.concatenate([ax, dg]), corner=cc, y=cy[0], x=cx[0], pos=pos, nat=nat, diag=diag)


def cell_geometry(plane: PhiPlane, L: float, theta: np.ndarray, th_a: np.ndarray) -> CellGeometry | None:
    """The cell layout of a phi plane whose cells are ``L = a_s / phi_step`` grid steps wide,
    on a grid with these thetas and their elevation brackets ``th_a`` (host arrays), or None
    where it does not apply."""
    P = plane.y.shape[1]
    cl = _cell_layout(L, P, plane.ax_idx[:, 0], plane.dg_idx[:, 0], plane.y[0], plane.x[0],
                      plane.corners[:, 0])
    # the kernel handles the theta = 0 slabs (collapsed phi plane) apart: they must be
    # exactly the first row and column
    if cl is None or not (theta[0] == 0 and np.all(theta[1:] > 0) and len(theta) > 1):
        return None
    g = np.arange(1, len(theta))
    cuts = np.flatnonzero(np.diff(th_a[g])) + 1
    groups = tuple((int(th_a[r[0]]), int(r[0]), int(r[-1]) + 1) for r in np.split(g, cuts))
    as_int = lambda k: device_array(cl[k], jnp.int32)  # noqa: E731
    return CellGeometry(
        idx=as_int("idx"),
        corner=as_int("corner"),
        y=device_array(cl["y"]),
        x=device_array(cl["x"]),
        pos=as_int("pos"),
        nat=as_int("nat"),
        diag=as_int("diag"),
        groups=groups,
    )


class CellReference(eqx.Module):
    """A reference prepared for :func:`relative_errors` (:func:`cell_reference`).

    ``inv`` holds 1 / ref (0 where ref <= 0 or NaN: left out) of the slabs with theta_i,
    theta_v > 0 as [g_i - 1, g_v - 1, p, jy, jx, (cell, channel)]; ``inv_row`` the same of
    the slabs (0, g) as [g, phi_i, (phi_v, channel)] followed by the slabs (g > 0, 0) as
    [g, phi_v, (phi_i, channel)]. ``n_ok``/``n_out`` (G, G) count the points used / left out
    of every slab. The four fields are the datasets of the on-disk cache
    (:func:`slicejax.io.reference.prepared_reference`), keyed by :func:`layout_key`.
    """

    inv: Float[Array, "Gm Gm 2 J J K"]
    inv_row: Float[Array, "S N NK"]
    n_ok: Int[Array, "G G"]
    n_out: Int[Array, "G G"]


def cell_reference(cg: CellGeometry, ref, ok, n_ok, n_out) -> CellReference:
    """The :class:`CellReference` of a reference [G, G, N, N, 3] (``ok``: ref > 0)."""
    G, N = ref.shape[0], ref.shape[2]
    inv = jnp.where(ok, 1.0 / jnp.where(ok, ref, 1.0), 0.0).astype(ref.dtype)
    J, Cn = cg.y.shape[1], cg.corner.shape[1]
    reg = inv[1:, 1:].reshape(G - 1, G - 1, N * N, 3)[:, :, cg.nat]
    reg = reg.reshape(G - 1, G - 1, 2, J, J, Cn * 3)
    # theta_i = 0 slabs as [g, phi_i, (phi_v, channel)], theta_v = 0 ones transposed to
    # [g, phi_v, (phi_i, channel)]: the collapsed value then broadcasts along axis 1
    sp = jnp.concatenate([inv[0], jnp.swapaxes(inv[1:, 0], 1, 2)]).reshape(2 * G - 1, N, N * 3)
    return CellReference(reg, sp, n_ok, n_out)


# Bump when cell_reference's output changes for the same geometry: prepared references
# cached on disk (slicejax.io.reference.prepared_reference) are keyed by it.
PREPARED_LAYOUT_VERSION = 1


def layout_key(sg: SliceGeometry, cg: CellGeometry) -> str:
    """A short key of the layout :func:`cell_reference` gives on this geometry (it changes
    with the cell layout and with PREPARED_LAYOUT_VERSION)."""
    h = hashlib.sha1(f"v{PREPARED_LAYOUT_VERSION}-{sg.theta.shape[0]}-{sg.n_phi}-{cg.y.shape}".encode())
    h.update(np.asarray(cg.nat, np.int32).tobytes())
    return h.hexdigest()[:12]


class _CellPrep(NamedTuple):
    """Per-call cell-layout tables shared by all blocks."""

    az: Float[Array, "E E T 2 J K"]  # hv: A0, A1-A0, D0, D1-D0; else the 8 per-subspace tables
    mab: Float[Array, "E E 4 2 J K"] | None  # hv: per subspace min(A0, A1), A0, min(D0, D1), D0
    hc: Float[Array, "E G 4 K"] | None  # hv: horizontal slices at theta_i = E[e] through the
    # corners j of each cell, at theta_v = theta[g]
    vc: Float[Array, "E G 4 K"] | None  # hv: vertical ones at theta_v = E[e], at theta_i = theta[g]
    cc: Float[Array, "E E 4 K"] | None  # hv: corner samples of every subspace


def _runs(sg: SliceGeometry, cg: CellGeometry):
    """Static block structure: B, per run (b, g0, g1, s) and the block of each (gi, gv)."""
    G = sg.theta.shape[0]
    B = max(g1 - g0 for _, g0, g1 in cg.groups)
    runs = [(b, g0, g1, min(g0, G - B)) for b, g0, g1 in cg.groups]
    return B, runs


def _merge(a):
    """Merge the (cell, channel) axes: every cell-path array ends in one contiguous axis of
    K = 3 Cn floats. XLA's CPU loops vectorise the innermost axis only; a channel axis of 3
    there runs them on 3 of 4 lanes with masked loads."""
    return a.reshape(a.shape[:-2] + (a.shape[-2] * a.shape[-1],))


def _cell_prep(sg: SliceGeometry, cg: CellGeometry, tabs: SliceTables) -> _CellPrep:
    E = sg.e_n
    # Gathers inside a loop: XLA would otherwise fuse the slice interpolation into them and
    # evaluate every table entry twice over with scalar code.
    per_sub = lambda tab, idx: lax.map(lambda t: t[idx], tab)  # noqa: E731
    azc = per_sub(tabs.az.reshape((E * E,) + tabs.az.shape[2:]), cg.idx)
    azc = azc.reshape((E, E) + azc.shape[1:])  # (E, E, 4, 2, J, Cn, 3): A0, A1, D0, D1
    A0, A1, D0, D1 = (azc[:, :, i] for i in range(4))
    if not sg.hv:
        c = tabs.corner[:, :, cg.corner][:, :, :, None, None]  # (E, E, 4, 1, 1, Cn, 3)
        c00, c01, c10, c11 = (c[:, :, i] for i in range(4))
        x = cg.x.astype(azc.dtype)[:, :, None, None]  # (2, J, 1, 1)
        az = jnp.stack([
            A0 - c00,
            (A1 - A0) - (c01 - c00) - x * (c11 - c10 - c01 + c00),
            jnp.minimum(A0, A1),
            D0,
            (D1 - D0) - (c10 - c00),
            jnp.minimum(D0, D1),
            A0,  # the bound on the y = 0 row (A1 has weight 0 there)
            D0,  # ... on the x = 0 column
        ], 2)
        return _CellPrep(_merge(az), None, None, None, None)
    az = jnp.stack([A0, A1 - A0, D0, D1 - D0], 2)
    # per-subspace minima: all, and without the weight-0 slice on the y = 0 row / x = 0 column
    mn = jnp.stack([jnp.minimum(A0, A1), A0, jnp.minimum(D0, D1), D0], 2)  # (E, E, 4, 2, J, Cn, 3)
    h = jnp.swapaxes(tabs.h, 1, 2)  # (E, G, C, 3)
    hc = lax.map(lambda t: t[:, cg.corner], h)  # (E, G, 4, Cn, 3)
    vc = lax.map(lambda t: t[:, sg.swap[cg.corner]], h)  # reciprocal images: vertical slices
    return _CellPrep(*map(_merge, (az, mn, hc, vc, tabs.corner[:, :, cg.corner])))


def _at(arr, *idx):
    """``arr[idx]`` for scalar (traced) indices in range, as one dynamic slice: the same
    value, and tracing it costs a tenth of NumPy-style indexing."""
    return _window(arr, idx, (1,) * len(idx)).reshape(arr.shape[len(idx):])


def _window(arr, start, size):
    """``arr[start : start + size]`` for a traced start in range, or with tuples, the same
    along the first axes; one dynamic slice without JAX's handling of negative starts."""
    start, size = (start, size) if isinstance(size, tuple) else ((start,), (size,))
    starts = [lax.convert_element_type(i, np.int32) for i in start] + [np.int32(0)] * (arr.ndim - len(start))
    return lax.dynamic_slice(arr, starts, size + arr.shape[len(size):], allow_negative_indices=False)


def _block_corners(sg: SliceGeometry, cp: _CellPrep, gi, b, s, B: int):
    """hv: the corner factors of a block: kc = h + v - 3 c at the four corners (00, 01, 10,
    11) of every cell (B, 4, K), and the minimum of the h/v values of weight > 0 at each."""
    dt = cp.az.dtype
    a = _at(sg.th_a, gi)
    z = _at(sg.th_z, gi).astype(dt)
    wc = _window(sg.th_z, s, B).astype(dt).reshape(B, 1, 1)
    h0 = _window(_at(cp.hc, a), s, B)  # (B, 4, K)
    h1 = _window(_at(cp.hc, a + 1), s, B)
    v0, v1 = _at(cp.vc, b, gi), _at(cp.vc, b + 1, gi)  # (4, K)
    c0 = (1 - z) * _at(cp.cc, a, b) + z * _at(cp.cc, a + 1, b)
    c1 = (1 - z) * _at(cp.cc, a, b + 1) + z * _at(cp.cc, a + 1, b + 1)
    kc = (1 - z) * h0 + z * h1 + (1 - wc) * v0 + wc * v1 - 3.0 * (c0 + wc * (c1 - c0))
    inf = jnp.asarray(jnp.inf, dt)
    km = jnp.minimum(
        jnp.minimum(jnp.where(z < 1, h0, inf), jnp.where(z > 0, h1, inf)),
        jnp.minimum(jnp.where(wc < 1, v0, inf), jnp.where(wc > 0, v1, inf)),
    )
    return kc, km


class BlockFactors(NamedTuple):
    """Per-point factors of a block (:func:`_block_factors`): at a point,
    ``r = sum_t wt[t] max(F + G + y H + x J, min(MA, MD))[t]`` (module docstring).

    Axis t: nt = 1 term (hv; no weights) or 4, one per subspace (hv=False, weights from
    :func:`_block_weights`). Axis n: the block's B slots, or 1 where a factor is the same for
    all of them. MAy replaces MA on the row y = 0 (p = 0, jy = 0) and MDx replaces MD on the
    column x = 0 (p = 0, jx = 0), where the slices and corners of weight 0 drop out of the
    bound.
    """

    F: Float[Array, "nt n 2 J K"]  # over (p, jx)
    H: Float[Array, "nt n 2 J K"]  # over (p, jx)
    MA: Float[Array, "nt n 2 J K"]  # over (p, jx)
    G: Float[Array, "nt n 2 J K"]  # over (p, jy)
    J: Float[Array, "nt n 2 J K"]  # over (p, jy)
    MD: Float[Array, "nt n 2 J K"]  # over (p, jy)
    MAy: Float[Array, "nt n J K"]  # over jx
    MDx: Float[Array, "nt n J K"]  # over jy


def _block_factors(sg: SliceGeometry, cg: CellGeometry, cp: _CellPrep, gi, b, s, B: int,
                   kcell=None) -> BlockFactors:
    """Per-point factors of the block of slabs (gi, s..s+B-1) whose theta_v bracket is b;
    hv needs the block's corner factors ``kcell`` (:func:`_block_corners`)."""
    dt = cp.az.dtype
    a = _at(sg.th_a, gi)
    z = _at(sg.th_z, gi).astype(dt)
    if not sg.hv:
        terms = [_at(cp.az, a + da, b + db) for da in (0, 1) for db in (0, 1)]  # (8, 2, J, K)
        tb = [jnp.stack([t[k] for t in terms])[:, None] for k in range(8)]
        return BlockFactors(*tb[:6], tb[6][:, :, 0], tb[7][:, :, 0])
    w = _window(sg.th_z, s, B).astype(dt)
    wb = w.reshape(B, 1, 1, 1, 1)
    Z0 = (1 - z) * _at(cp.az, a, b) + z * _at(cp.az, a + 1, b)  # (4, 2, J, K) at E[b]
    Z1 = (1 - z) * _at(cp.az, a, b + 1) + z * _at(cp.az, a + 1, b + 1)
    T = Z0 + wb * (Z1 - Z0)  # (B, 4, 2, J, K)
    # minima over the subspaces of weight > 0 only
    inf = jnp.asarray(jnp.inf, dt)
    M = None
    for da, ta in ((0, z < 1), (1, z > 0)):
        for db, tw in ((0, w < 1), (1, w > 0)):
            m = jnp.where((ta & tw).reshape(B, 1, 1, 1, 1), _at(cp.mab, a + da, b + db), inf)
            M = m if M is None else jnp.minimum(M, m)  # (B, 4, 2, J, K)
    kc, km = kcell
    k00, k01, k10, k11 = (kc[:, i, None, None] for i in range(4))  # (B, 1, 1, K)
    m00, m01, m10, m11 = (km[:, i] for i in range(4))  # (B, K)
    x = cg.x.astype(dt)[None, :, :, None]  # (1, 2, J, 1)
    F = T[:, 0] + k00
    H = T[:, 1] + (k01 - k00) + x * (k11 - k10 - k01 + k00)
    Jt = T[:, 3] + (k10 - k00)
    # corner bound: all four corners; without c10, c11 on x = 0, without c01, c11 on y = 0
    k_all = jnp.minimum(jnp.minimum(m00, m01), jnp.minimum(m10, m11))[:, None, None]
    x0 = jnp.zeros((1, 2, M.shape[3], 1), bool).at[0, 0, 0].set(True)  # (p, jx) = (0, 0)
    MA = jnp.minimum(M[:, 0], jnp.where(x0, jnp.minimum(m00, m01)[:, None, None], k_all))
    k_y0 = jnp.minimum(m00, m10)[:, None]  # (B, 1, K)
    MAy = jnp.minimum(M[:, 1, 0], jnp.where(x0[:, 0], m00[:, None], k_y0))  # (B, J, K)
    return BlockFactors(F[None], H[None], MA[None], T[:, 2][None], Jt[None], M[:, 2][None],
                        MAy[None], M[:, 3, 0][None])


def _block_weights(sg: SliceGeometry, gi, s, B: int, dt):
    """hv=False: the elevation weight (4, B) of each subspace term of each slot; else None."""
    if sg.hv:
        return None
    z = _at(sg.th_z, gi).astype(dt)
    w = _window(sg.th_z, s, B).astype(dt)
    return jnp.stack([(1 - z) * (1 - w), (1 - z) * w, z * (1 - w), z * w])


def _cell_values(tb, wt, y, x, k):
    """Reconstruction at the points with jx = k of a block: (B, 2, J(jy), K)."""
    F, H, MA, G, Jt, MD, MAy, MDx = tb
    yy = y[None, :, :, None]
    xx = x[:, k][None, :, None, None]
    J = y.shape[1]
    row0 = jnp.zeros((1, 2, J, 1), bool).at[0, 0, 0].set(True)  # y = 0: (p, jy) = (0, 0)
    p0 = jnp.zeros((1, 2, 1, 1), bool).at[0, 0].set(True)
    out = None
    for t in range(F.shape[0]):
        r = F[t][:, :, k, None] + G[t] + yy * H[t][:, :, k, None] + xx * Jt[t]
        ma = jnp.where(row0, MAy[t][:, k, None, None], MA[t][:, :, k, None])
        md = jnp.where(p0, MDx[t][:, None], MD[t]) if k == 0 else MD[t]  # x = 0: (p, jx) = (0, 0)
        v = jnp.maximum(r, jnp.minimum(ma, md))
        if wt is not None:
            v = wt[t].reshape(-1, 1, 1, 1) * v
        out = v if out is None else out + v
    return out


def _block_values(cg: CellGeometry, tb: BlockFactors, wt):
    """Dense reconstruction of a block from its factors, cell layout (B, 2, J, J, K)."""
    dt = tb[0].dtype
    y, x = cg.y.astype(dt), cg.x.astype(dt)
    return jnp.stack([_cell_values(tb, wt, y, x, k) for k in range(y.shape[1])], 3)


def _block_err(cg: CellGeometry, tb: BlockFactors, wt, inv, tf: ValueTransform):
    """Per slot of a block, the sum of |rec * inv - 1| (B,); inv (B, 2, J, J, K); rec is
    the block's values mapped back by ``tf``."""
    dt = tb[0].dtype
    y, x = cg.y.astype(dt), cg.x.astype(dt)
    acc = None
    # The jx axis is summed here, term by term, so that the whole per-point computation is
    # one XLA loop fusion (vectorised over the contiguous cell and channel axes) writing a
    # J-times smaller array; a reduction fused with it would run XLA's scalar reduction
    # loop instead, several times slower.
    for k in range(y.shape[1]):
        rec = tf.inverse(_cell_values(tb, wt, y, x, k))
        e = jnp.abs(rec * inv[:, :, :, k].astype(dt) - 1)
        acc = e if acc is None else acc + e
    # An identity (a select) that YNNPACK cannot take keeps the fusion above with XLA;
    # YNNPACK then does only the final reduction, at memory speed.
    acc = jnp.where(jnp.isnan(acc), jnp.nan, acc)
    return acc.sum(axis=(1, 2, 3))


def _scan_blocks(sg: SliceGeometry, cg: CellGeometry, cp: _CellPrep, body, init):
    """Run ``body(tb, wt, block, acc) -> (acc, y)`` over all blocks (see :func:`_blocks`);
    returns (acc, ys, rows), rows (ns, B, J, K) the row y = 0 of the first ns blocks
    (:func:`_row0_values`, for :func:`_special_values`).

    A software pipeline: block i is consumed, then the factors of block i + 1 are formed and
    the corner factors of block i + 2 computed, each travelling to the next step in the scan
    carry. That keeps them materialised: XLA would otherwise fuse each stage into the
    next and redo it for every element there (18 to 160 times over). The scan starts at
    i = -2 from zeros, so the stages are traced (and compiled) once, in the loop; the two
    extra steps' outputs are dropped.

    ``body`` also runs on the theta_i = 0 blocks and, in the two extra steps, on zero tables
    with the first of them: blocks without a valid slot (g0 = g1 = 0). Their ``y`` is
    dropped, but ``acc`` is kept, so a body that accumulates must leave out the slots outside
    [g0, g1), as :func:`reconstruct`'s does.
    """
    B, _, blocks, _, _, ns = _blocks(sg, cg)
    nb = blocks[0].shape[0]
    dt = cp.az.dtype
    blk = lambda i: tuple(_at(v, jnp.clip(i, 0, nb - 1)) for v in blocks)  # noqa: E731

    def corners(i):
        return _block_corners(sg, cp, *blk(i)[:3], B) if sg.hv else None

    def tables(i, kcell):
        return _block_factors(sg, cg, cp, *blk(i)[:3], B, kcell)

    def step(carry, i):
        tb, kcell, rows, acc = carry
        bl = blk(i)
        wt = _block_weights(sg, bl[0], bl[2], B, dt)
        acc, y = body(tb, wt, bl, acc)
        r0 = _row0_values(cg, tb, wt)
        k = jnp.where((i >= 0) & (i < ns), i, ns)
        rows = lax.dynamic_update_index_in_dim(rows, r0, k, 0, allow_negative_indices=False)
        # A zero that XLA cannot see through, computed from block i's result: forming the
        # next factors then waits for block i to be consumed, so they overwrite the carry in
        # place. Without it XLA copies every carried table twice per step (1.4 GB per call,
        # 40 % of the loop's time, measured with jax.profiler).
        done = jax.tree.leaves((y, acc))[:1] + [_at(rows, k)]  # block i's result and its row
        d = sum(v.ravel()[0] for v in done) * 0
        d = jnp.where(d == d, d, 0).astype(jnp.int32)
        nxt = tables(i + 1 + d, kcell), corners(i + 2 + d)
        return (*nxt, rows, acc), y

    shapes = jax.eval_shape(lambda: (tables(0, corners(0)), corners(1)))
    tb0, kc0 = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    rows = jnp.zeros((ns + 1, B, cg.x.shape[1], cp.az.shape[-1]), dt)  # the last: the others'
    (_, _, rows, acc), ys = lax.scan(step, (tb0, kc0, rows, init), jnp.arange(-2, nb))
    return acc, jax.tree.map(lambda y: y[2:], ys), rows[:ns]


def _blocks(sg: SliceGeometry, cg: CellGeometry):
    """Blocks (gi, b, s, g0, g1) as int32 arrays (slots s + i, valid where g0 <= s + i < g1):
    first the ns blocks of theta_i = 0 whose row y = 0 gives the collapsed slabs (one per run
    of theta_v brackets and one for theta_v = 0, see :func:`_special_values`; no valid slot),
    then those of the slabs with theta_i, theta_v > 0; for each such slab (gi, gv) its
    (block, slot); and ns."""
    G = sg.theta.shape[0]
    B, runs = _runs(sg, cg)
    sp = np.array([(0, b, s, 0, 0) for b, _, _, s in runs] + [(0, 0, 0, 0, 0)]).T
    ns = sp.shape[1]
    gi = np.repeat(np.arange(1, G), len(runs))
    b, g0, g1, s = (np.tile([r[i] for r in runs], G - 1) for i in range(4))
    blk = np.zeros((G - 1, G - 1), np.int64)
    slot = np.zeros((G - 1, G - 1), np.int64)
    for r, (_, r0, r1, s0) in enumerate(runs):
        blk[:, r0 - 1 : r1 - 1] = (ns + np.arange(G - 1) * len(runs) + r)[:, None]
        slot[:, r0 - 1 : r1 - 1] = np.arange(r0, r1) - s0
    as32 = lambda v: device_array(v, jnp.int32)  # noqa: E731
    blocks = tuple(as32(np.concatenate([c, v])) for c, v in zip(sp, (gi, b, s, g0, g1)))
    return B, runs, blocks, blk, slot, ns


def _row0_values(cg: CellGeometry, tb: BlockFactors, wt):
    """Reconstruction on the row y = 0 (p = 0, jy = 0) of a block: (B, J(jx), K); the same
    as :func:`_cell_values` there (y = 0, so H drops out and the bound is MAy)."""
    F, H, MA, G, Jt, MD, MAy, MDx = tb
    x = cg.x[0].astype(F.dtype)[None, :, None]  # x of (p = 0, jx)
    jx0 = (jnp.arange(x.shape[1]) == 0)[None, :, None]
    out = 0.0
    for t in range(F.shape[0]):
        r = F[t][:, 0] + G[t][:, 0, 0][:, None] + x * Jt[t][:, 0, 0][:, None]
        md = jnp.where(jx0, MDx[t][:, 0][:, None], MD[t][:, 0, 0][:, None])  # x = 0 at jx = 0
        v = jnp.maximum(r, jnp.minimum(MAy[t], md))
        out = out + (v if wt is None else wt[t][:, None, None] * v)
    return out


def _special_values(sg: SliceGeometry, cg: CellGeometry, rows):
    """Values of the slabs with theta_i = 0 or theta_v = 0, where the phi plane collapses
    (:func:`.lattice.collapse`) to one line: theta_i = 0 gives r(phi_i, phi_v) = R(phi_v), theta_v
    = 0 gives R(phi_i). Returns (row (G, N, 3): slabs (0, g) over phi_v; col (G-1, N, 3):
    slabs (g, 0), g > 0, over phi_i). The column is the row by reciprocity (exact).

    R(phi) is the reconstruction at (0, phi, theta_v, phi): on the diagonal phi_i = phi_v,
    the row y = 0 of the cell layout (``diag``), so it comes from the blocks of
    theta_i = 0, one per run of theta_v brackets, and for theta_v = 0 (the point (0, 0))
    one more block starting at slot 0 in bracket 0: the first blocks of :func:`_blocks`,
    whose rows (ns, B, J, K) :func:`_scan_blocks` returns.
    """
    B, runs = _runs(sg, cg)
    G, N = sg.theta.shape[0], sg.n_phi
    vals = rows.reshape(rows.shape[0], B, -1, 3)[:, :, cg.diag]  # (blocks, B, N, 3) over phi
    blk, slot = np.zeros(G, np.int64), np.zeros(G, np.int64)
    for r, (_, g0, g1, s) in enumerate(runs):
        blk[g0:g1], slot[g0:g1] = r, np.arange(g0, g1) - s
    row = vals[blk, slot]  # (G, N, 3); slab (0, 0) is the point (0, 0) for every phi:
    row = row.at[0].set(jnp.broadcast_to(vals[-1, 0, :1], (N, 3)))
    return row, row[1:]


def reconstruct(sg: SliceGeometry, cg: CellGeometry, tabs: SliceTables, tf: ValueTransform):
    """The dense grid [G, G, N, N, 3], every value mapped back by ``tf``."""
    G, N = sg.theta.shape[0], sg.n_phi
    cp = _cell_prep(sg, cg, tabs)
    B = _runs(sg, cg)[0]
    Q = N * N

    def body(tb, wt, blk, out):
        gi, _, s, g0, g1 = blk
        v = tf.inverse(_block_values(cg, tb, wt)).reshape(B, Q, 3)[:, cg.pos]  # natural order
        g = s + jnp.arange(B)[:, None, None]
        at = (gi, s, jnp.zeros_like(s), jnp.zeros_like(s))
        old = lax.dynamic_slice(out, at, (1, B, Q, 3))[0]
        v = jnp.where((g >= g0) & (g < g1), v, old)
        return lax.dynamic_update_slice(out, v[None], at), None

    out, _, rows = _scan_blocks(sg, cg, cp, body, jnp.zeros((G, G, Q, 3), cp.az.dtype))
    row, col = (tf.inverse(v) for v in _special_values(sg, cg, rows))
    # theta_i = 0: R(phi_v) along phi_i; theta_v = 0: R(phi_i) along phi_v
    out = out.at[0].set(jnp.broadcast_to(row[:, None], (G, N, N, 3)).reshape(G, Q, 3))
    out = out.at[1:, 0].set(jnp.broadcast_to(col[:, :, None], (G - 1, N, N, 3)).reshape(G - 1, Q, 3))
    return out.reshape(G, G, N, N, 3)


def relative_errors(sg: SliceGeometry, cg: CellGeometry, tabs: SliceTables, ref: CellReference,
                    tf: ValueTransform) -> Float[Array, "G G"]:
    """Per slab, the sum of |ref - rec| / ref over the points with ref > 0, a block of slabs
    at a time so the reconstruction is never held whole."""
    G = sg.theta.shape[0]
    cp = _cell_prep(sg, cg, tabs)
    dt = cp.az.dtype
    B, _, _, blk, slot, _ = _blocks(sg, cg)

    def body(tb, wt, bl, acc):
        gi, _, s, _, _ = bl
        inv = _window(ref.inv, (jnp.maximum(gi - 1, 0), jnp.maximum(s - 1, 0)), (1, B))[0]
        return acc, _block_err(cg, tb, wt, inv, tf)

    _, s_blk, rows = _scan_blocks(sg, cg, cp, body, ())  # (blocks, B)
    s_reg = s_blk[blk, slot]  # (G-1, G-1)
    row, col = _special_values(sg, cg, rows)
    # theta_i = 0 / theta_v = 0 slabs: the collapsed value is constant along phi_i / phi_v
    N = sg.n_phi
    sp = tf.inverse(jnp.concatenate([row, col])).reshape(2 * G - 1, 1, N * 3)
    inv_sp = ref.inv_row.astype(dt)
    f = next(f for f in (18, 15, 12, 10, 9, 6, 5, 4, 3, 2, 1) if N % f == 0)
    inv_sp = inv_sp.reshape(2 * G - 1, N // f, f, N * 3)
    acc = sum(jnp.abs(sp * inv_sp[:, :, k] - 1) for k in range(f))  # as in _block_err
    s_sp = jnp.where(jnp.isnan(acc), jnp.nan, acc).sum(axis=(1, 2))
    s_row, s_col = s_sp[:G], s_sp[G:]
    s = jnp.concatenate([s_col[:, None], s_reg], 1)
    s = jnp.concatenate([s_row[None], s], 0)
    # a left-out point has inv = 0 and so added exactly 1 above
    return s - ref.n_out.astype(s.dtype)
