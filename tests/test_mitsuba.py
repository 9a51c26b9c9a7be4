"""The Mitsuba 3 plugin (slicejax.mitsuba) against slicejax's own lookup and against
Mitsuba's `measured` plugin, and tabulation of sources into BRDF.h5 files.

The plugin's `eval / cos θo` must be :class:`slicejax.render.lookup.GridBRDF` at the same
direction pair (si.wi = (θi, φi), wo = (θv, φv), local frames equal), on a random
anisotropic table so that every index and the azimuth convention matter. A measured RGL
file tabulated on a coarse grid and rendered through the plugin must match Mitsuba's
`measured` plugin on the same file where the table covers the pixels' directions.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest
from conftest import RGL_DIR

from slicejax.brdf import evaluate
from slicejax.grid import Grid
from slicejax.io.runs import read_brdf, write_brdf
from slicejax.render.lookup import grid_brdf

mi = pytest.importorskip("mitsuba", reason="Mitsuba 3 (pip install mitsuba==3.9.1) is the reference")
dr = pytest.importorskip("drjit")
sjm = pytest.importorskip("slicejax.mitsuba")

GRID = Grid(10.0, 30.0, 80.0)  # coarse and anisotropic-capable: 9 x 9 x 12 x 12 x 3
RGL_FILE = RGL_DIR / "satin_purple_rgb.bsdf"


def _vec(theta, phi):
    st = np.sin(theta)
    return np.stack([st * np.cos(phi), st * np.sin(phi), np.cos(theta)], axis=-1)


@pytest.fixture(scope="module")
def random_table(tmp_path_factory) -> Path:
    rng = np.random.default_rng(19)
    table = rng.uniform(0.1, 1.0, GRID.shape).astype(np.float32)
    return write_brdf(tmp_path_factory.mktemp("mi") / "random.h5", table, GRID, {"source": "random"})


@pytest.fixture()
def scalar():
    mi.set_variant("scalar_rgb")
    sjm.register()
    return mi


def _pairs(n: int, seed: int = 3) -> np.ndarray:
    """(n, 4) direction pairs in degrees, theta up to 89 (beyond the table's 80: clamped)."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(0.5, 89.0, (n, 2))
    p = rng.uniform(-180.0, 360.0, (n, 2))
    return np.stack([t[:, 0], p[:, 0], t[:, 1], p[:, 1]], axis=1)


def _eval_scalar(bsdf, dirs: np.ndarray, swap: bool = False):
    ctx, si = mi.BSDFContext(), mi.SurfaceInteraction3f()
    r = np.deg2rad(dirs)
    wi, wo = _vec(r[:, 0], r[:, 1]), _vec(r[:, 2], r[:, 3])
    if swap:
        wi, wo = wo, wi
    out = np.empty((len(dirs), 3))
    pdf = np.empty(len(dirs))
    for k in range(len(dirs)):
        si.wi = mi.Vector3f(*wi[k])
        w = mi.Vector3f(*wo[k])
        v, p = bsdf.eval_pdf(ctx, si, w)
        out[k] = (v[0], v[1], v[2])
        pdf[k] = p
    return out, pdf, wo


@pytest.mark.parametrize("swap", [False, True])
def test_eval_equals_slicejax_lookup(scalar, random_table: Path, swap: bool):
    table, grid, _ = read_brdf(random_table)
    ours = evaluate(grid_brdf(table, grid), _pairs(2000))
    bsdf = mi.load_dict({"type": "slicejax", "filename": str(random_table), "swap": swap,
                         "sampling": "cosine"})
    raw, pdf, wo = _eval_scalar(bsdf, _pairs(2000), swap=swap)
    cos_o = wo[:, 2:3]
    np.testing.assert_allclose(raw / cos_o, ours, rtol=5e-6, atol=0)  # float32 vectors in Mitsuba: ~6e-7 seen
    np.testing.assert_allclose(pdf, wo[:, 2] / np.pi, rtol=1e-5)


@pytest.mark.parametrize("sampling", ["importance", "cosine"])
def test_below_horizon_and_sample(scalar, random_table: Path, sampling: str):
    bsdf = mi.load_dict({"type": "slicejax", "filename": str(random_table), "sampling": sampling})
    ctx, si = mi.BSDFContext(), mi.SurfaceInteraction3f()
    si.wi = mi.Vector3f(0.6, 0.0, 0.8)
    assert np.allclose(bsdf.eval(ctx, si, mi.Vector3f(0.0, 0.6, -0.8)), 0.0)
    assert bsdf.pdf(ctx, si, mi.Vector3f(0.0, 0.6, -0.8)) == 0.0
    rng = np.random.default_rng(5)
    for u in rng.uniform(0, 1, (50, 3)):
        bs, weight = bsdf.sample(ctx, si, float(u[0]), mi.Point2f(*u[1:]))
        assert bs.wo.z > 0 and bs.pdf > 0
        value, pdf = bsdf.eval_pdf(ctx, si, bs.wo)
        np.testing.assert_allclose(np.array(weight), np.array(value) / pdf, rtol=1e-5)
        np.testing.assert_allclose(pdf, bs.pdf, rtol=1e-6)
    si.wi = mi.Vector3f(0.6, 0.0, -0.8)  # seen from below: nothing
    bs, weight = bsdf.sample(ctx, si, 0.5, mi.Point2f(0.3, 0.4))
    assert np.allclose(weight, 0.0)


def _bin(wo) -> int:
    """One of 4 x 8 bins of the hemisphere, not aligned with the table's cells."""
    theta = np.degrees(np.arctan2(np.hypot(wo[0], wo[1]), wo[2]))
    phi = (np.degrees(np.arctan2(wo[1], wo[0])) - 10.0) % 360.0
    return int(min(theta // 22.5, 3)) * 8 + int(phi // 45.0)


@pytest.mark.parametrize("swap", [False, True])
def test_importance_sampling(scalar, random_table: Path, swap: bool):
    """The pdf integrates to 1 over the hemisphere, the sampled directions follow it
    (chi-square over 32 bins; expected counts by quadrature), and the mean of the sample
    weights matches the albedo's quadrature. Quadrature: stratified cosine-distributed
    directions of equal measure, each weighing pdf / (cos / pi)."""
    bsdf = mi.load_dict({"type": "slicejax", "filename": str(random_table), "swap": swap})
    ctx, si = mi.BSDFContext(), mi.SurfaceInteraction3f()
    n_strata, n_samples = 80, 4000
    u = (np.arange(n_strata) + 0.5) / n_strata
    for theta, phi in [(20.0, 35.0), (84.0, 200.0)]:
        si.wi = mi.Vector3f(*_vec(np.deg2rad(theta), np.deg2rad(phi)))
        expected, albedo_q = np.zeros(32), np.zeros(3)
        for a in u:
            for b in u:
                wo = mi.warp.square_to_cosine_hemisphere(mi.Point2f(a, b))
                value, pdf = bsdf.eval_pdf(ctx, si, wo)
                expected[_bin(wo)] += pdf * np.pi / wo.z
                albedo_q += np.array(value) * np.pi / wo.z
        expected, albedo_q = expected / n_strata**2, albedo_q / n_strata**2
        assert abs(expected.sum() - 1.0) < 0.01, expected.sum()
        rng = np.random.default_rng(11)
        counts, w = np.zeros(32), np.empty((n_samples, 3))
        for k, x in enumerate(rng.uniform(0, 1, (n_samples, 3))):
            bs, weight = bsdf.sample(ctx, si, float(x[0]), mi.Point2f(*x[1:]))
            counts[_bin(bs.wo)] += 1
            w[k] = np.array(weight)
        e = expected / expected.sum() * n_samples
        chi2 = float((((counts - e) ** 2) / e)[e > 5].sum())
        assert chi2 < 62.0, (chi2, counts, e)  # 31 degrees of freedom: p = 0.001
        err = w.std(0) / np.sqrt(n_samples)
        assert (np.abs(w.mean(0) - albedo_q) < 4 * err + 0.01 * albedo_q).all(), (w.mean(0), albedo_q, err)


def test_bad_file(scalar, tmp_path: Path):
    # Mitsuba re-raises the plugin's RunFormatError as a RuntimeError carrying its message
    with pytest.raises(RuntimeError, match="missing.h5: no such file"):
        mi.load_dict({"type": "slicejax", "filename": str(tmp_path / "missing.h5")})


def test_llvm_variant_matches_scalar(random_table: Path):
    from slicejax.render.mitsuba_render import variant_works

    if "llvm_ad_rgb" not in mi.variants() or not variant_works("llvm_ad_rgb"):
        pytest.skip("Mitsuba's llvm_ad_rgb variant does not run on this machine's LLVM")
    dirs = _pairs(500, seed=7)
    mi.set_variant("scalar_rgb")
    sjm.register()
    ref, _, _ = _eval_scalar(mi.load_dict({"type": "slicejax", "filename": str(random_table)}), dirs)
    try:
        mi.set_variant("llvm_ad_rgb")
        sjm.register()
        bsdf = mi.load_dict({"type": "slicejax", "filename": str(random_table)})
        r = np.deg2rad(dirs)
        si = dr.zeros(mi.SurfaceInteraction3f, len(dirs))
        si.wi = mi.Vector3f(_vec(r[:, 0], r[:, 1]).T.astype(np.float32))
        wo = mi.Vector3f(_vec(r[:, 2], r[:, 3]).T.astype(np.float32))
        got = np.array(bsdf.eval(mi.BSDFContext(), si, wo)).reshape(3, -1).T
    finally:
        mi.set_variant("scalar_rgb")
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=0)


# -- tabulation ---------------------------------------------------------------------------


def test_tabulate_brdf_h5_round_trip(random_table: Path, tmp_path: Path):
    out = sjm.tabulate_source(str(random_table), tmp_path / "again.h5", GRID)
    a, ga, _ = read_brdf(random_table)
    b, gb, attrs = read_brdf(out)
    assert ga == gb and attrs["source"] == "random" and attrs["source_kind"] == "brdf"
    np.testing.assert_allclose(b, a, rtol=1e-5)


def test_tabulate_cmd_material(tmp_path: Path, capsys):
    args = argparse.Namespace(src="kurt-purple-satin", out=str(tmp_path / "satin.h5"),
                              theta_step=20.0, phi_step=60.0, theta_max=80.0, json=False)
    assert sjm.tabulate_cmd(args) == 0
    table, grid, attrs = read_brdf(tmp_path / "satin.h5")
    assert grid == Grid(20.0, 60.0, 80.0) and table.shape == (5, 5, 6, 6, 3)
    assert attrs["source"] == "kurt-purple-satin" and attrs["source_kind"] == "material"
    assert (table > 0).any()
    assert capsys.readouterr().out.startswith(f"wrote {tmp_path / 'satin.h5'} (5, 5, 6, 6, 3)")
    from slicejax.errors import UsageError

    with pytest.raises(UsageError, match="evaluation grid"):
        sjm.tabulate_cmd(argparse.Namespace(**{**vars(args), "theta_step": 7.0}))


def test_tabulate_unknown_source(tmp_path: Path):
    from slicejax.io.sources import SourceError

    with pytest.raises(SourceError, match="not in the library"):
        sjm.tabulate_source("no-such-material", tmp_path / "x.h5", GRID)


# -- rendering ----------------------------------------------------------------------------


def _covered(size: int, theta_deg: float) -> np.ndarray:
    """(size, size) pixels whose view and light elevations are below theta_deg, so the
    directions of all their rays lie within the table (theta_max 80, clamped beyond)."""
    from slicejax.render.scene import default_lights

    c = (2 * np.arange(size) + 1) / size - 1
    x, y = np.meshgrid(c, -c)
    r2 = x * x + y * y
    n = np.stack([x, y, np.sqrt(np.clip(1 - r2, 0, 1))], axis=-1)
    to_l = np.asarray(default_lights("point").position)[0] - n
    to_l /= np.linalg.norm(to_l, axis=-1, keepdims=True)
    cut = np.cos(np.deg2rad(theta_deg))
    return (r2 < 1 - cut**2) & ((n * to_l).sum(-1) > cut)


@pytest.mark.skipif(not RGL_FILE.is_file(), reason=f"{RGL_FILE} is not there")
def test_render_matches_measured_plugin(tmp_path: Path):
    from slicejax.render.mitsuba_render import render_sphere

    h5 = sjm.tabulate_source(str(RGL_FILE), tmp_path / "satin.h5", Grid(5.0, 10.0, 80.0))
    size, spp, seed = 32, 4, 1
    ours = render_sphere({"type": "slicejax", "filename": str(h5)}, size, spp, seed, variant="scalar_rgb")
    ref = render_sphere({"type": "measured", "filename": str(RGL_FILE)}, size, spp, seed, variant="scalar_rgb")
    mask = _covered(size, 75.0)
    assert mask.sum() > 400 and (ref[mask] > 0).all()
    rel = np.abs(ours - ref)[mask] / ref[mask]
    assert rel.mean() < 0.02, f"mean relative pixel error {rel.mean():.4f}"


def test_mitsuba_views_match_slicejax_renderer(tmp_path: Path):
    """The same table through slicejax's renderer and through Mitsuba's (swap: the light at
    theta_i, as slicejax renders): the scenes agree in geometry, lights and units."""
    from slicejax.render.mitsuba_render import bsdf_dict, mitsuba_views
    from slicejax.render.shading import render_sphere

    mi.set_variant("scalar_rgb")
    grid = GRID
    ti, tv = np.meshgrid(grid.theta / 80.0, grid.theta / 80.0, indexing="ij")
    f = (0.2 + 0.5 * ti) * (1.0 + 0.3 * tv) / np.pi  # smooth, isotropic (tangent sign moot), not reciprocal
    smooth = np.broadcast_to(f[:, :, None, None, None] * [1.0, 0.8, 0.6], grid.shape).astype(np.float32)
    h5 = write_brdf(tmp_path / "smooth.h5", smooth, grid, {"source": "smooth"})
    assert bsdf_dict(str(h5)) == {"type": "slicejax", "filename": str(h5), "swap": True}
    assert bsdf_dict(str(RGL_FILE))["type"] == "measured"
    size = 24
    ours = render_sphere(grid_brdf(smooth, grid), size, "point")
    theirs = mitsuba_views(str(h5), size, "point", spp=16, seed=2, variant="scalar_rgb")["sphere"]
    mask = np.asarray(ours.mask) & np.asarray(theirs.mask) & _covered(size, 70.0)
    a, b = np.asarray(theirs.radiance)[mask], np.asarray(ours.radiance)[mask]
    assert mask.sum() > 200
    rel = np.abs(a - b) / b
    assert rel.mean() < 0.015, rel.mean()  # pixel footprint vs centre: ~0.5 % seen


def test_cli_tabulate_then_render_with_the_mitsuba_engine(tmp_path, capsys):
    """`slicejax tabulate` writes a BRDF.h5 that `slicejax render --engine mitsuba` draws."""
    import json

    from slicejax.cli import main

    brdf = tmp_path / "wood.h5"
    assert main(["tabulate", "kurt-wood", "--theta-step", "10", "--phi-step", "30",
                 "--out", str(brdf), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert brdf.is_file() and info
    png = tmp_path / "wood.png"
    assert main(["render", str(brdf), "--engine", "mitsuba", "--size", "32", "--spp", "2",
                 "--out", str(png), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["path"] == str(png) and png.stat().st_size > 0
    assert main(["render", str(brdf), "--engine", "mitsuba", "--spp", "0", "--out", str(png)]) == 2
    assert "--spp 0" in capsys.readouterr().err
