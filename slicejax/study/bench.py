"""``python -m slicejax.study bench``: the performance benchmark (issue: adaptive acquisition).

Measures, in one run and on this machine:

(a) jitted acquisition of n samples after compilation, with the default value transform;
(b) full-grid reconstruction + MRE (3 x 41 x 41 x 180 x 180 values) after compilation:
    linear and PCHIP without a transform (what the NumPy baseline computes) and the default
    method (PCHIP, log transform);
(c) the same reconstruction + MRE vectorised in plain NumPy (the baseline for (b));
(d) compile times of (a) and (b), cold (the run starts a fresh persistent compilation cache),
    and in a second process that reads that cache;
(e) a whole ``slicejax simulate`` process with the reference grid cached (best of
    ``--repeat`` after a first run that fills the caches);

and prints the ratios. Timings are best-of-``--repeat`` wall-clock seconds.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from slicejax import pipeline, sampling
from slicejax import reconstruct as rec
from slicejax.brdf import evaluate
from slicejax.defaults import DEFAULT_INTERP, DEFAULT_TRANSFORM, DEFAULT_TRANSFORM_REL
from slicejax.grid import FULL_GRID
from slicejax.io.reference import reference_grid
from slicejax.io.sources import resolve
from slicejax.io.tables import placement_for
from slicejax.slices import Placement
from slicejax.transform import TransformSpec

__all__ = ["run_bench", "numpy_reconstruct_mre"]


def _best(fn, repeat):
    best = float("inf")
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best, out


def numpy_reconstruct_mre(structure, measured, values, ref, grid=FULL_GRID, interp="linear"):
    """Baseline: the reconstruction + MRE in vectorised NumPy, the way a careful user without
    JAX would write it (slice tables by fancy indexing, one theta_i slab at a time, linear
    interpolation along slices). Returns (sum of relative errors, points used)."""
    if interp != "linear":
        raise ValueError("the NumPy baseline implements linear interpolation only")
    rg = rec.recon_geometry(structure, grid)  # index arrays only; evaluation below is NumPy
    A = {k: np.asarray(v) for part in (rg.slices, rg.gather) for k, v in vars(part).items() if isinstance(v, jax.Array)}
    m = np.asarray(measured)
    v = np.asarray(values, np.float32)

    def rows_at(u_rows, t, periodic, tq):
        R, M = u_rows.shape
        mm = m[u_rows]
        vv = v[u_rows]
        idx = np.arange(M)
        last = np.maximum.accumulate(np.where(mm, idx, -1), axis=1)
        first = np.minimum.accumulate(np.where(mm, idx, M)[:, ::-1], axis=1)[:, ::-1]
        if periodic:
            tq = np.mod(tq, 360.0)
        j = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, M - 1)
        r = np.arange(R)[:, None]
        a = last[r, j]
        b = np.where(j + 1 < M, first[r, np.minimum(j + 1, M - 1)], M)
        if periodic:
            aw, bw = a < 0, b >= M
            a = np.where(aw, last[:, -1:], a)
            b = np.where(bw, first[:, :1], b)
            ta = t[a] - np.where(aw, 360.0, 0.0)
            tb = t[b] + np.where(bw, 360.0, 0.0)
        else:
            a0 = a
            a = np.where(a < 0, b, a)
            b = np.where(b >= M, a0, b)
            ta, tb = t[a], t[b]
        h = tb - ta
        s = np.where(h > 0, (tq - ta) / np.where(h > 0, h, 1.0), 0.0)[..., None]
        return (vv[r, a] * (1 - s) + vv[r, b] * s).astype(np.float32)

    E, a_n, T = rg.slices.e_n, rg.slices.a_n, rg.slices.n_targets
    az = rows_at(A["az_u"], A["az_t"], True, A["az_targets"]).reshape(E, E, 2 * a_n * T, 3)
    C = A["swap"].shape[0]
    h = rows_at(A["h_u"], A["h_t"], False, np.broadcast_to(A["theta"], (A["h_u"].shape[0], len(A["theta"]))))
    h = h.reshape(E, C, -1, 3)
    corner = v[A["corner_u"]]
    G = len(A["theta"])
    ref = np.asarray(ref).reshape(G, G, -1, 3)
    total, count = 0.0, 0
    b, w = A["th_a"], A["th_z"].astype(np.float32)[:, None, None]
    for gi in range(G):
        a, z = int(A["th_a"][gi]), np.float32(A["th_z"][gi])
        var = A["variant"][gi]
        g_ = np.arange(G)[:, None]
        ax0, ax1 = A["ax_idx"][0][var], A["ax_idx"][1][var]
        dg0, dg1 = A["dg_idx"][0][var], A["dg_idx"][1][var]
        y, x = A["y"][var].astype(np.float32)[..., None], A["x"][var].astype(np.float32)[..., None]
        cid = [A["corners"][j][var] for j in range(4)]
        subs = [((1 - z) * (1 - w), az[a][b], corner[a][b]), ((1 - z) * w, az[a][b + 1], corner[a][b + 1]),
                (z * (1 - w), az[a + 1][b], corner[a + 1][b]), (z * w, az[a + 1][b + 1], corner[a + 1][b + 1])]
        tab = sum(wt * t_ for wt, t_, _ in subs)
        tmin = np.minimum(np.minimum(subs[0][1], subs[1][1]), np.minimum(subs[2][1], subs[3][1]))
        cv = sum(wt * c for wt, _, c in subs)
        h0, h1 = np.swapaxes(h[a], 0, 1), np.swapaxes(h[a + 1], 0, 1)
        v0, v1 = h[b][:, A["swap"], gi], h[b + 1][:, A["swap"], gi]
        kc = (1 - z) * h0 + z * h1 + (1 - w) * v0 + w * v1 - 3 * cv
        kmin = np.minimum(np.minimum(h0, h1), np.minimum(v0, v1))
        k4 = [kc[g_, c] for c in cid]
        r = ((1 - y) * tab[g_, ax0] + y * tab[g_, ax1] + (1 - x) * tab[g_, dg0] + x * tab[g_, dg1]
             + (1 - x) * ((1 - y) * k4[0] + y * k4[1]) + x * ((1 - y) * k4[2] + y * k4[3]))
        mn = np.minimum(np.minimum(tmin[g_, ax0], tmin[g_, ax1]), np.minimum(tmin[g_, dg0], tmin[g_, dg1]))
        for c in cid:
            mn = np.minimum(mn, kmin[g_, c])
        r = np.maximum(r, mn)
        rf = ref[gi]
        ok = rf > 0
        total += float(np.sum(np.abs(rf - r)[ok] / rf[ok], dtype=np.float64))
        count += int(ok.sum())
    return total, count


def _subprocess_seconds(cmd, env) -> tuple[float, str]:
    t = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {p.stderr.strip()[-500:]}")
    return dt, p.stdout


_COMPILE_PROBE = r"""
import json, sys, time
from slicejax.cli import _setup_jax
_setup_jax()
import jax, jax.numpy as jnp
from slicejax import pipeline, sampling
from slicejax import reconstruct as rec
from slicejax.slices import Placement
from slicejax.grid import FULL_GRID
from slicejax.transform import TransformSpec, ValueTransform
e_s, a_s, n = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
spec = TransformSpec(sys.argv[4], float(sys.argv[5]))
pl = Placement(e_s, a_s)
st = pipeline.structure_for(pl)
sm = pipeline.sampler_for(pl, n, transform=spec)
tab = jnp.zeros((st.n_samples, 3), jnp.float32)
t = time.perf_counter(); sampling.run_jit.lower(sm, tab).compile(); ca = time.perf_counter() - t
rg = pipeline.recon_geometry(pl, FULL_GRID)
ref = jax.ShapeDtypeStruct(FULL_GRID.shape, jnp.float32)
refp = jax.eval_shape(rec.prepare_reference_jit, rg, ref)
m = jax.ShapeDtypeStruct((st.n_samples,), bool)
t = time.perf_counter(); rec.prepare_reference_jit.lower(rg, ref).compile(); cp = time.perf_counter() - t
out = {"compile_acquisition": ca, "compile_prepare_reference": cp}
tf = ValueTransform(jnp.ones(3, jnp.float32), spec.kind)
for name, interp, t_ in (("linear", "linear", None), ("pchip", "pchip", None), ("default", sys.argv[6], tf)):
    t = time.perf_counter(); rec.grid_mre_jit.lower(rg, m, tab, refp, interp, t_).compile()
    out["compile_reconstruction_" + name] = time.perf_counter() - t
print(json.dumps(out))
"""


def _fresh_compilation_cache() -> str:
    """Point JAX's persistent compilation cache at a new empty folder, so this process's
    compile times are cold and the second process measures what the cache saves."""
    import tempfile

    from jax._src import compilation_cache

    d = tempfile.mkdtemp(prefix="slicejax-bench-jax-")
    jax.config.update("jax_compilation_cache_dir", d)
    compilation_cache.reset_cache()  # re-initialised at the next compile, with the new folder
    return d


def run_bench(args) -> int:
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    jax_cache = _fresh_compilation_cache()
    src = resolve(args.material)
    n = args.n
    e_s, a_s, table = placement_for(n)  # the placement `slicejax simulate` picks, so (e) runs the same
    pl = Placement(e_s, a_s)
    st = pipeline.structure_for(pl)
    log(f"bench: {src.name}, n={n}, e_s={e_s:g}, a_s={a_s:g} ({table}), n0={st.n0}, {jax.devices()[0]}")
    from slicejax.study.framework import git_commit

    res: dict = {"material": src.name, "n": n, "e_s": e_s, "a_s": a_s, "commit": git_commit(),
                 "device": str(jax.devices()[0]), "cpu_count": os.cpu_count(),
                 "load_average_1min_start": os.getloadavg()[0]}  # other work on the machine skews timings

    spec = TransformSpec(DEFAULT_TRANSFORM, DEFAULT_TRANSFORM_REL)
    sampler = pipeline.sampler_for(pl, n, transform=spec)  # as `slicejax simulate` runs it
    table = jnp.asarray(evaluate(src.brdf, st.dirs))
    t = time.perf_counter()
    compiled = sampling.run_jit.lower(sampler, table).compile()
    res["d_compile_acquisition_s"] = time.perf_counter() - t
    res["a_acquisition_s"], state = _best(lambda: compiled(sampler, table), args.repeat)
    log(f"  (a) acquisition {res['a_acquisition_s']:.3f} s (compile {res['d_compile_acquisition_s']:.2f} s)")

    ref_np = reference_grid(src)
    ref = jnp.asarray(ref_np)
    rg = pipeline.recon_geometry(pl, FULL_GRID)
    # the reference reordered once into the placement's cell layout (reused by every
    # acquisition scored against it with this placement), then reconstruction + MRE
    t = time.perf_counter()
    prep_c = rec.prepare_reference_jit.lower(rg, ref).compile()
    res["d_compile_prepare_reference_s"] = time.perf_counter() - t
    res["b_prepare_reference_s"], refp = _best(lambda: prep_c(rg, ref), args.repeat)
    log(f"  (b) reference to cell layout {res['b_prepare_reference_s']:.3f} s (once per reference and placement)")
    tf = pipeline.value_transform(spec, state)
    # linear: the NumPy baseline's interpolation; PCHIP; the default method (transform)
    for interp, sfx, t_ in (("linear", "", None), ("pchip", "_pchip", None), (DEFAULT_INTERP, "_default", tf)):
        t = time.perf_counter()
        mre_c = rec.grid_mre_jit.lower(rg, state.measured, state.values, refp, interp, t_).compile()
        res[f"d_compile_reconstruction{sfx}_s"] = time.perf_counter() - t
        res[f"b_reconstruction_mre{sfx}_s"], terms = _best(
            lambda mre_c=mre_c, t_=t_: mre_c(rg, state.measured, state.values, refp, t_), args.repeat)
        res[f"mre{sfx}_percent"] = rec.mre_from_terms(terms)[0]
        res[f"b_total{sfx}_s"] = res[f"b_reconstruction_mre{sfx}_s"] + res["b_prepare_reference_s"]
        what = interp + (f" + {spec.kind}" if t_ is not None else "")
        log(f"  (b) {what}: reconstruction + MRE {res[f'b_reconstruction_mre{sfx}_s']:.3f} s (with the "
            f"reordering {res[f'b_total{sfx}_s']:.3f} s; compile {res[f'd_compile_reconstruction{sfx}_s']:.2f} s), "
            f"MRE {res[f'mre{sfx}_percent']:.3f} %")

    if not args.skip_numpy:
        t = time.perf_counter()
        s_np, c_np = numpy_reconstruct_mre(st, state.measured, state.values, ref_np)
        res["c_numpy_reconstruction_mre_s"] = time.perf_counter() - t
        res["numpy_mre_percent"] = 100.0 * s_np / c_np
        res["ratio_numpy_over_jax"] = res["c_numpy_reconstruction_mre_s"] / res["b_reconstruction_mre_s"]
        res["ratio_numpy_over_jax_with_reordering"] = res["c_numpy_reconstruction_mre_s"] / res["b_total_s"]
        log(f"  (c) NumPy baseline {res['c_numpy_reconstruction_mre_s']:.2f} s "
            f"(MRE {res['numpy_mre_percent']:.3f} %): JAX is {res['ratio_numpy_over_jax']:.1f}x faster "
            f"({res['ratio_numpy_over_jax_with_reordering']:.1f}x counting the reordering)")

    if not args.skip_process:
        env = dict(os.environ, SLICEJAX_JAX_CACHE=jax_cache)  # the cache this process filled
        probe = [sys.executable, "-c", _COMPILE_PROBE, str(e_s), str(a_s), str(n), spec.kind, str(spec.rel),
                 DEFAULT_INTERP]
        _, out = _subprocess_seconds(probe, env)
        res["d_second_process_compile"] = json.loads(out)
        log(f"  (d) second process compile: {res['d_second_process_compile']}")
        cmd = [sys.executable, "-m", "slicejax", "simulate", "--material", src.name,
               "--n", str(n), "--json"]
        # first run: compiles what the probe did not (the evaluation of the material at the
        # samples, the traced kernels, ...) and writes the prepared reference if it is not
        # cached; the others: everything from the caches, as a user's rerun
        res["e_simulate_process_first_s"], _ = _subprocess_seconds(cmd, env)
        runs = [_subprocess_seconds(cmd, env)[0] for _ in range(args.repeat)]  # best of, as above
        res["e_simulate_process_runs_s"] = runs
        res["e_simulate_process_s"] = min(runs)
        log(f"  (e) whole `slicejax simulate` process: {res['e_simulate_process_s']:.2f} s, best of "
            f"{', '.join(f'{t:.2f}' for t in runs)} (first run {res['e_simulate_process_first_s']:.2f} s)")

    # b_total_s (with the reference's reordering, once per reference and placement; kept on
    # disk by `slicejax simulate`) is reported without a target: (b) is reconstruction + MRE
    targets_ = {"a_acquisition_s": 0.5, "b_reconstruction_mre_s": 0.3, "b_reconstruction_mre_pchip_s": 0.3,
                "b_reconstruction_mre_default_s": 0.3,
                "d_compile_acquisition_s": 2.0, "d_compile_reconstruction_s": 2.0,
                "d_compile_reconstruction_pchip_s": 2.0, "d_compile_reconstruction_default_s": 2.0,
                "d_compile_prepare_reference_s": 2.0,
                "e_simulate_process_s": 3.0}
    res["load_average_1min_end"] = os.getloadavg()[0]
    res["targets"] = {k: {"target_s": v, "measured_s": res.get(k), "met": res.get(k, 1e9) <= v}
                      for k, v in targets_.items() if k in res}
    if "ratio_numpy_over_jax" in res:
        res["targets"]["ratio_numpy_over_jax"] = {"target": 20.0, "measured": res["ratio_numpy_over_jax"],
                                                  "met": res["ratio_numpy_over_jax"] >= 20.0}
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res["targets"].items():
            print(f"{k:32s} {v}")
    return 0
