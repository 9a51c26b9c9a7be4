"""Mitsuba 3 interop: a dense BRDF.h5 as a Mitsuba BSDF plugin, and tabulation of any
source into a BRDF.h5.

After ``mi.set_variant("scalar_rgb")`` (or ``"llvm_ad_rgb"``, any ``*_rgb`` variant) and
:func:`register`, ``mi.load_dict({"type": "slicejax", "filename": "brdf.h5"})`` is a BSDF
whose ``eval`` is the table's value times cos theta_o (docs/mitsuba.md).

Frame: Mitsuba's local shading frame is slicejax's (docs/conventions.md: n = z, tangent s = x = phi 0, the
anisotropy axis, bitangent t = y), and ``si.wi`` is slicejax's (theta_i, phi_i), ``wo`` its
(theta_v, phi_v): the reading under which Mitsuba's ``measured`` plugin and slicejax's RGL
reader agree (tests/test_measured.py); the ``swap`` property exchanges the roles, so that
a Mitsuba render (``si.wi`` towards the sensor) puts the light at theta_i as slicejax's own
renderer does. Lookup is :class:`slicejax.render.lookup.GridBRDF`'s
multilinear interpolation, written in Dr.Jit so it traces into vectorised variants.
Sampling draws from tabulated distributions of the table over cells of directions
(:func:`sampling_tables`); ``"sampling": "cosine"`` draws cosine-weighted instead.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

__all__ = ["PLUGIN", "register", "load_table", "sampling_tables", "tabulate_source", "tabulate_cmd"]

PLUGIN = "slicejax"
_RAD2DEG = 180.0 / math.pi


def load_table(path):
    """The (table, grid) of a BRDF.h5, validated (:func:`slicejax.io.runs.read_brdf`)."""
    from slicejax.io.runs import read_brdf

    table, grid, _ = read_brdf(path)
    if len(grid.theta) < 2:
        raise ValueError(f"{path}: the grid needs at least two elevations")
    return np.ascontiguousarray(table, np.float32), grid


def sampling_tables(table: np.ndarray, grid, swap: bool = False):
    """Importance-sampling tables of a BRDF table: for every grid node of the conditioning
    direction (theta_i, phi_i; with ``swap`` theta_v, phi_v), a distribution over the cells
    of the other direction proportional to the cell's mean channel-averaged value times its
    integral of cos theta d omega. Cells span neighbouring grid nodes (phi periodic) plus,
    when theta_max < 90, one ring [theta_max, 90] holding the values at theta_max (the
    lookup's clamp). Within a cell directions are drawn cosine-weighted, so the pdf there is
    ``q[node, cell] * cos theta``.

    Returns (cdf, q, sin2_edges): cdf and q float32 (nodes, cells), flattened per node in
    (theta cell, phi cell) order; sin2_edges float64 (theta cells + 1,) the cells' sin^2
    theta bounds.
    """
    G, P = table.shape[0], table.shape[2]
    edges = list(np.asarray(grid.theta, np.float64))
    if grid.theta_max < 90.0:
        edges.append(90.0)
    s2 = np.sin(np.deg2rad(np.asarray(edges))) ** 2
    K = len(edges) - 1
    cos_measure = np.repeat(0.5 * np.deg2rad(grid.phi_step) * np.diff(s2), P)  # per cell: integral of cos
    cdf = np.empty((G * P, K * P), np.float32)
    q = np.empty((G * P, K * P), np.float32)
    for g in range(G):  # one conditioning elevation at a time: peak memory ~ the outputs
        slab = table[:, g] if swap else table[g]  # (theta, phi_i, phi_v, 3) of the other theta
        # lum[p_cond, t, p]: the channel mean of the other direction's values
        lum = (slab.mean(-1, dtype=np.float64).transpose(2, 0, 1) if swap
               else slab.mean(-1, dtype=np.float64).transpose(1, 0, 2))
        if K == G:  # the ring beyond theta_max holds the values at theta_max
            lum = np.concatenate([lum, lum[:, -1:]], axis=1)
        nxt = np.roll(lum, -1, axis=2)
        mean = 0.25 * (lum[:, :-1] + lum[:, 1:] + nxt[:, :-1] + nxt[:, 1:])  # (P, K, P)
        w = mean.reshape(P, -1) * cos_measure
        total = w.sum(1, keepdims=True)
        w = np.where(total > 0, w, cos_measure)  # an all-zero node: cosine sampling
        pmf = w / w.sum(1, keepdims=True)
        c = np.cumsum(pmf, axis=1)
        c[:, -1] = 1.0
        cdf[g * P:(g + 1) * P] = c
        q[g * P:(g + 1) * P] = pmf / cos_measure
    return cdf, q, s2


def _bsdf_class(mi, dr):
    """The plugin class for the variant set now (Mitsuba classes are per variant)."""
    scalar = mi.variant().startswith("scalar")

    class SlicejaxBSDF(mi.BSDF):
        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            if "filename" not in props:
                raise ValueError("slicejax BSDF: the 'filename' property (a BRDF.h5) is required")
            self.filename = str(props["filename"])
            # swap: si.wi is (theta_v, phi_v), so a Mitsuba render puts the light at theta_i
            self.swap = bool(props["swap"]) if "swap" in props else False
            table, grid = load_table(Path(self.filename))
            self.grid = grid
            self._G, self._P = table.shape[0], table.shape[2]
            self._ts, self._ps = float(grid.theta_step), float(grid.phi_step)
            flat = table.reshape(-1)
            if flat.size >= 2**32:
                raise ValueError(f"{self.filename}: {flat.size} values exceed 32-bit indexing")
            # scalar variants index NumPy per call; vectorised ones gather from one JIT array
            self._table = flat if scalar else mi.Float(flat)
            self.sampling = str(props["sampling"]) if "sampling" in props else "importance"
            if self.sampling not in ("importance", "cosine"):
                raise ValueError(f"slicejax BSDF: sampling = {self.sampling!r}; expected 'importance' or 'cosine'")
            if self.sampling == "importance":
                cdf, q, s2 = sampling_tables(table, grid, self.swap)
                self._M = cdf.shape[1]
                self._K = len(s2) - 1
                self._cdf, self._q, self._s2 = ((cdf.reshape(-1), q.reshape(-1), s2) if scalar else
                                                (mi.Float(cdf.reshape(-1)), mi.Float(q.reshape(-1)),
                                                 mi.Float(s2.astype(np.float32))))
            self.m_flags = (mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide
                            | mi.BSDFFlags.Anisotropic)
            self.m_components = [self.m_flags]

        def _angles(self, w):
            """(theta, phi) in degrees of a local unit vector; phi in [0, 360)."""
            theta = dr.atan2(dr.sqrt(dr.square(w.x) + dr.square(w.y)), w.z) * _RAD2DEG
            phi = dr.atan2(w.y, w.x) * _RAD2DEG
            return theta, dr.select(phi < 0, phi + 360.0, phi)

        def _gather(self, idx, active, source=None):
            source = self._table if source is None else source
            if scalar:
                return float(source[int(idx)])
            return dr.gather(mi.Float, source, idx, active)

        def _nodes(self, wi):
            """The four grid nodes of the conditioning direction wi with their lookup
            weights: [(node index, weight)], node = theta node * P + phi node."""
            G, P = self._G, self._P
            t, p = self._angles(wi)
            ti = dr.clip(t / self._ts, 0.0, G - 1.0)
            pi = p / self._ps
            i0 = dr.minimum(dr.floor(ti), G - 2.0)
            p0 = dr.floor(pi)
            fi, fp = ti - i0, pi - p0
            i0, p0 = mi.UInt32(i0), mi.UInt32(p0)
            return [((i0 + bi) * P + (p0 + bp) % P, (fi if bi else 1 - fi) * (fp if bp else 1 - fp))
                    for bi in (0, 1) for bp in (0, 1)]

        def _cell(self, wo):
            """The sampling cell (theta cell * P + phi cell) of a direction."""
            t, p = self._angles(wo)
            k = dr.minimum(dr.floor(t / self._ts), self._K - 1.0)
            j = dr.floor(p / self._ps)
            return mi.UInt32(k) * self._P + mi.UInt32(j) % self._P

        def _importance_pdf(self, si, wo, active):
            cell = self._cell(wo)
            dens = 0.0
            for node, w in self._nodes(si.wi):
                dens = dens + w * self._gather(node * self._M + cell, active, self._q)
            return dens * mi.Frame3f.cos_theta(wo)

        def _importance_sample(self, si, u, sample2, active):
            """A direction drawn from the nodes' mixture: node by u, cell by u reused,
            the point in the cell cosine-weighted by sample2."""
            nodes = self._nodes(si.wi)
            node, lo, hi = nodes[0][0], 0.0, nodes[0][1]
            acc = nodes[0][1]
            for n, w in nodes[1:]:
                take = u >= acc
                node = dr.select(take, n, node)
                lo = dr.select(take, acc, lo)
                hi = dr.select(take, acc + w, hi)
                acc = acc + w
            u = dr.clip((u - lo) / dr.maximum(hi - lo, 1e-12), 0.0, 1.0)
            base = node * self._M
            cell = dr.binary_search(0, self._M - 1,
                                    lambda i: self._gather(base + i, active, self._cdf) <= u)
            k, j = cell // self._P, cell % self._P
            s2a = self._gather(k, active, self._s2)
            s2b = self._gather(k + 1, active, self._s2)
            s2 = s2a + (s2b - s2a) * sample2.y
            phi = (mi.Float(j) + sample2.x) * (self._ps / _RAD2DEG)
            st = dr.sqrt(dr.maximum(s2, 0.0))
            return mi.Vector3f(st * dr.cos(phi), st * dr.sin(phi), dr.sqrt(dr.maximum(1.0 - s2, 0.0)))

        def lookup(self, wi, wo, active=True):
            """The table's RGB value in 1/sr at the pair (wi, wo), no cosine: GridBRDF's
            interpolation (theta clamped to [0, theta_max], phi periodic)."""
            if self.swap:
                wi, wo = wo, wi
            G, P = self._G, self._P
            t_i, p_i = self._angles(wi)
            t_v, p_v = self._angles(wo)
            ti = dr.clip(t_i / self._ts, 0.0, G - 1.0)
            tv = dr.clip(t_v / self._ts, 0.0, G - 1.0)
            pi = p_i / self._ps
            pv = p_v / self._ps
            # the last theta cell's left corner is G-2, so theta_max weighs the last row by 1
            i0 = dr.minimum(dr.floor(ti), G - 2.0)
            v0 = dr.minimum(dr.floor(tv), G - 2.0)
            p0 = dr.floor(pi)
            q0 = dr.floor(pv)
            fi, fv, fp, fq = ti - i0, tv - v0, pi - p0, pv - q0
            i0, v0, p0, q0 = (mi.UInt32(x) for x in (i0, v0, p0, q0))
            out = [0.0, 0.0, 0.0]
            for c in range(16):
                bi, bv, bp, bq = (c >> 3) & 1, (c >> 2) & 1, (c >> 1) & 1, c & 1
                w = ((fi if bi else 1 - fi) * (fv if bv else 1 - fv)
                     * (fp if bp else 1 - fp) * (fq if bq else 1 - fq))
                base = ((((i0 + bi) * G + (v0 + bv)) * P + (p0 + bp) % P) * P + (q0 + bq) % P) * 3
                for ch in range(3):
                    out[ch] = out[ch] + w * self._gather(base + ch, active)
            return mi.Color3f(out[0], out[1], out[2])

        def _active(self, ctx, si, wo, active):
            ok = (mi.Frame3f.cos_theta(si.wi) > 0) & (mi.Frame3f.cos_theta(wo) > 0)
            return ok & active & ctx.is_enabled(mi.BSDFFlags.GlossyReflection, 0)

        def eval(self, ctx, si, wo, active=True):
            ok = self._active(ctx, si, wo, active)
            value = self.lookup(si.wi, wo, ok) * mi.Frame3f.cos_theta(wo)
            return dr.select(ok, value, 0.0)

        def pdf(self, ctx, si, wo, active=True):
            ok = self._active(ctx, si, wo, active)
            if self.sampling == "importance":
                return dr.select(ok, self._importance_pdf(si, wo, ok), 0.0)
            return dr.select(ok, mi.warp.square_to_cosine_hemisphere_pdf(wo), 0.0)

        def eval_pdf(self, ctx, si, wo, active=True):
            return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

        def sample(self, ctx, si, sample1, sample2, active=True):
            bs = dr.zeros(mi.BSDFSample3f)
            up = active & (mi.Frame3f.cos_theta(si.wi) > 0)
            if self.sampling == "importance":
                wo = self._importance_sample(si, sample1, sample2, up)
            else:
                wo = mi.warp.square_to_cosine_hemisphere(sample2)
            ok = self._active(ctx, si, wo, active)
            bs.wo = wo
            bs.pdf = self.pdf(ctx, si, wo, ok)
            bs.eta = 1.0
            bs.sampled_type = mi.UInt32(+mi.BSDFFlags.GlossyReflection)
            bs.sampled_component = mi.UInt32(0)
            ok = ok & (bs.pdf > 0)
            value = self.lookup(si.wi, wo, ok) * mi.Frame3f.cos_theta(wo) / dr.select(ok, bs.pdf, 1.0)
            return bs, dr.select(ok, value, 0.0)

        def traverse(self, callback):
            pass

        def parameters_changed(self, keys):
            pass

        def to_string(self):
            g = self.grid
            return (f"SlicejaxBSDF[filename={self.filename!r}, theta_step={g.theta_step:g}, "
                    f"phi_step={g.phi_step:g}, theta_max={g.theta_max:g}, swap={self.swap}, "
                    f"sampling={self.sampling!r}]")

    return SlicejaxBSDF


def register(name: str = PLUGIN):
    """Register the plugin under ``name`` for the Mitsuba variant set now (call after
    ``mi.set_variant``, once per variant). Returns the plugin class."""
    import drjit as dr
    import mitsuba as mi

    variant = mi.variant()
    if variant is None:
        raise RuntimeError("set a Mitsuba variant first (mi.set_variant('scalar_rgb'))")
    if not variant.endswith("_rgb"):
        raise RuntimeError(f"the slicejax plugin needs an RGB variant (*_rgb), not {variant!r}")
    cls = _bsdf_class(mi, dr)
    mi.register_bsdf(name, lambda props: cls(props))
    return cls


# -- tabulation ---------------------------------------------------------------------------


def tabulate_source(spec, out, grid=None, progress: bool = False) -> Path:
    """Tabulate a source (:func:`slicejax.io.sources.load_source`, or a Source) on ``grid``
    (default the full evaluation grid) and write it as a BRDF.h5 at ``out``. Returns the path written."""
    from slicejax.grid import FULL_GRID
    from slicejax.io.reference import tabulate
    from slicejax.io.runs import file_ref, write_brdf
    from slicejax.io.sources import Source, load_source

    grid = FULL_GRID if grid is None else grid
    src = spec if isinstance(spec, Source) else load_source(str(spec))
    table = tabulate(src.brdf, grid, progress=progress)
    attrs = {"source": src.name, "source_kind": src.kind,
             "source_fingerprint": src.fingerprint, "tabulated": True}
    if src.path:  # relative to the output's folder, as every file slicejax writes
        ref = file_ref(src.path, out, src.fingerprint)
        attrs.update(source_path=ref["path"], source_sha256=ref["sha256"])
    return write_brdf(out, table, grid, attrs)


def tabulate_cmd(args) -> int:
    """``slicejax tabulate SRC --out BRDF.h5 [--theta-step D] [--phi-step D] [--theta-max D]
    [--json]``: prints ``wrote OUT (shape) (s)`` or, with --json, one JSON object. Bad input
    raises :class:`slicejax.errors.InputError` subclasses, which the CLI prints as one line."""
    import json
    import time

    from slicejax.errors import UsageError
    from slicejax.grid import Grid
    from slicejax.io.files import check_output

    t0 = time.perf_counter()
    try:
        grid = Grid(args.theta_step, args.phi_step, args.theta_max)
    except ValueError as e:
        raise UsageError(f"evaluation grid: {e}") from None
    check_output(args.out, (args.src,), "--out")
    from slicejax.io.sources import load_source

    src = load_source(args.src)
    print(f"tabulate {src.name} ({src.kind}): {grid.size:,} values", file=sys.stderr, flush=True)
    path = tabulate_source(src, args.out, grid, progress=True)
    out = {"path": str(path), "shape": list(grid.shape), "source": src.name, "kind": src.kind,
           "seconds": time.perf_counter() - t0}
    if getattr(args, "json", False):
        print(json.dumps(out))
    else:
        print(f"wrote {path} {grid.shape} ({out['seconds']:.1f} s)")
    return 0
