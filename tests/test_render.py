"""The renderer against closed forms, the grid lookup against an independent NumPy
lookup, CIEDE2000 against Sharma et al.'s published test data, and the render command."""

import io
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from slicejax.cli import main
from slicejax.grid import Grid
from slicejax.models import Lambert
from slicejax.render import (
    Lights,
    compare,
    delta_e2000,
    grid_brdf,
    psnr,
    render_batch,
    render_patch,
    render_sphere,
    ring_lights,
    srgb_to_lab,
    tonemap,
)
from slicejax.render.scene import patch_surface, sphere_surface

KD = np.array([0.2, 0.5, 0.8])
LIGHTS = Lights(
    jnp.asarray([[-2.0, 3.0, 4.0], [5.0, -1.0, 0.5], [0.0, 0.0, -6.0]]),
    jnp.asarray([[10.0, 20.0, 30.0], [7.0, 7.0, 7.0], [50.0, 50.0, 50.0]]),
)


def _pixels(n):
    s = (2.0 * np.arange(n) + 1.0) / n - 1.0
    return np.meshgrid(s, -s, indexing="xy")  # x across, y up


def _lambert_closed_form(points, normals, lights):
    """Radiance of a Lambertian surface: rho/pi * sum_l I_l cos(theta_l) / d_l^2 (cosine-
    weighted albedo), written from the definitions, sharing nothing with the renderer."""
    out = np.zeros(points.shape[:-1] + (3,))
    for p, inten in zip(np.asarray(lights.position), np.asarray(lights.intensity)):
        to = p - points
        d2 = np.sum(to * to, -1)
        cos = np.sum(to * normals, -1) / np.sqrt(d2)
        out += np.where(cos > 0, cos / d2, 0.0)[..., None] * inten
    return KD / np.pi * out


def test_lambertian_sphere_matches_closed_form():
    n = 16  # one size across these tests: one compilation per light set-up
    r = render_sphere(Lambert(kd=KD), n, LIGHTS)
    x, y = _pixels(n)
    inside = x * x + y * y < 1
    nrm = np.stack([x, y, np.sqrt(np.clip(1 - x * x - y * y, 0, 1))], -1)
    want = np.where(inside[..., None], _lambert_closed_form(nrm, nrm, LIGHTS), 0.0)
    np.testing.assert_array_equal(np.asarray(r.mask), inside)
    # float64 throughout (conftest): only rounding separates the two
    np.testing.assert_allclose(np.asarray(r.radiance), want, rtol=1e-10, atol=1e-13)
    assert np.asarray(r.radiance)[inside].min() >= 0
    assert (np.asarray(r.radiance)[inside] > 0).mean() > 0.5  # the lights do light it


def test_lambertian_patch_matches_closed_form():
    n, g = 16, 70.0
    r = render_patch(Lambert(kd=KD), n, LIGHTS, view_theta_deg=g)
    x, y = _pixels(n)
    gr = np.deg2rad(g)
    nrm = np.array([0.0, np.sin(gr), np.cos(gr)])
    pts = np.stack([x, y, -nrm[1] * y / nrm[2]], -1)
    want = _lambert_closed_form(pts, np.broadcast_to(nrm, pts.shape), LIGHTS)
    np.testing.assert_allclose(np.asarray(r.radiance), want, rtol=1e-10, atol=1e-13)


def test_lambert_under_default_light_is_albedo_times_cosine_at_the_centre():
    # default lights give irradiance pi at the origin under normal incidence, so a
    # Lambertian patch viewed head-on reflects rho * cos(theta_l) at its centre (with the
    # 1/d^2 of a point light at distance 6 from a point at distance ~0 from the origin)
    r = render_patch(Lambert(kd=KD), 2, "point", view_theta_deg=0.0)
    from slicejax.render import default_lights

    lt = default_lights("point", "patch", 0.0)
    d = np.asarray(lt.position)[0]
    for px in np.asarray(r.radiance).reshape(-1, 3):
        assert np.all(px > 0)
    pts = np.array([[-0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, -0.5, 0.0], [0.5, -0.5, 0.0]])
    to = d - pts
    cos = to[:, 2] / np.linalg.norm(to, axis=1)
    e = np.asarray(lt.intensity)[0] * (cos / np.sum(to * to, 1))[:, None]
    np.testing.assert_allclose(np.asarray(r.radiance).reshape(-1, 3), KD / np.pi * e, rtol=1e-10)


def test_ring_lights_share_the_irradiance():
    lt = ring_lights([0, 0, 1], cone_deg=30, count=6, distance=5, irradiance=2.0)
    d = np.linalg.norm(np.asarray(lt.position), axis=1)
    np.testing.assert_allclose(d, 5.0)
    np.testing.assert_allclose(np.sum(np.asarray(lt.intensity) / d[:, None] ** 2, 0), 2.0)
    cos = np.asarray(lt.position)[:, 2] / d
    np.testing.assert_allclose(cos, np.cos(np.deg2rad(30)))


def test_batch_path_matches_the_jitted_path():
    b = Lambert(kd=KD)
    jitted = render_sphere(b, 16, LIGHTS)  # same size and lights as above: compiled already
    from slicejax.brdf import evaluate

    batch = render_batch(lambda d: evaluate(b, d), "sphere", 16, LIGHTS)
    np.testing.assert_allclose(np.asarray(batch.radiance), np.asarray(jitted.radiance), rtol=1e-10)
    surf = patch_surface(8, 60.0, jnp.float64)
    assert surf.position.shape == (64, 3) and bool(np.all(np.asarray(surf.mask)))
    surf = sphere_surface(8, jnp.float64)
    assert surf.position.shape[0] == int(np.asarray(surf.mask).sum()) == 52  # centres inside r = 1


def test_anisotropic_material_renders_finite_and_reciprocal_frame():
    from slicejax.io.sources import resolve

    b = resolve(material="kurt-brushed-aluminium").brdf
    r = render_sphere(b, 16, "ring")
    rad = np.asarray(r.radiance)
    assert np.all(np.isfinite(rad)) and rad.max() > 0
    # the tangent follows the latitude circles: the image is mirror-symmetric left-right
    # under a ring of lights symmetric about the view axis (8 lights, one at azimuth 0)
    np.testing.assert_allclose(rad, rad[:, ::-1], rtol=1e-6, atol=1e-9)


# ------------------------------------------------------------------ dense-table lookup


def _numpy_lookup(table, grid, dirs_deg):
    """Multilinear lookup written independently of GridBRDF (loops over corners, NumPy)."""
    G, P = len(grid.theta), len(grid.phi)
    out = np.zeros((len(dirs_deg), 3))
    for q, (ti, pi, tv, pv) in enumerate(dirs_deg):
        x = [min(max(ti / grid.theta_step, 0), G - 1), min(max(tv / grid.theta_step, 0), G - 1),
             (pi % 360) / grid.phi_step, (pv % 360) / grid.phi_step]
        lo = [min(int(np.floor(x[0])), G - 2), min(int(np.floor(x[1])), G - 2), int(np.floor(x[2])),
              int(np.floor(x[3]))]
        f = [x[k] - lo[k] for k in range(4)]
        for c in range(16):
            bits = [(c >> k) & 1 for k in range(4)]
            w = np.prod([f[k] if bits[k] else 1 - f[k] for k in range(4)])
            out[q] += w * table[lo[0] + bits[0], lo[1] + bits[1], (lo[2] + bits[2]) % P, (lo[3] + bits[3]) % P]
    return out


def test_grid_brdf_matches_independent_lookup_and_nodes():
    grid = Grid(theta_step=20, phi_step=45)
    rng = np.random.default_rng(0)
    table = rng.uniform(0.1, 2.0, grid.shape)
    gb = grid_brdf(table, grid)
    # random pairs, including beyond theta_max (clamped) and negative/wrapping azimuths
    dirs = np.column_stack([rng.uniform(0, 89, 200), rng.uniform(-400, 400, 200),
                            rng.uniform(0, 89, 200), rng.uniform(-400, 400, 200)])
    got = np.asarray(jax.vmap(gb)(jnp.deg2rad(jnp.asarray(dirs))))
    np.testing.assert_allclose(got, _numpy_lookup(table, grid, dirs), rtol=1e-10)
    # at the nodes the table itself comes back
    ti, tv, pi, pv = 2, 4, 7, 3
    node = np.deg2rad([grid.theta[ti], grid.phi[pi], grid.theta[tv], grid.phi[pv]])
    np.testing.assert_allclose(np.asarray(gb(jnp.asarray(node))), table[ti, tv, pi, pv], rtol=1e-10)
    with pytest.raises(ValueError, match="does not match"):
        grid_brdf(table[:, :, :4], grid)


# ------------------------------------------------------------------ colour science

# Sharma, G., Wu, W., Dalal, E. N. (2005). "The CIEDE2000 color-difference formula:
# Implementation notes, supplementary test data, and mathematical observations."
# Color Research & Application 30(1), 21-30, Table 1: all 34 pairs,
# L1 a1 b1 L2 a2 b2 ΔE00 (published to 4 decimals).
SHARMA_2005_TABLE1 = """
50.0000 2.6772 -79.7751 50.0000 0.0000 -82.7485 2.0425
50.0000 3.1571 -77.2803 50.0000 0.0000 -82.7485 2.8615
50.0000 2.8361 -74.0200 50.0000 0.0000 -82.7485 3.4412
50.0000 -1.3802 -84.2814 50.0000 0.0000 -82.7485 1.0000
50.0000 -1.1848 -84.8006 50.0000 0.0000 -82.7485 1.0000
50.0000 -0.9009 -85.5211 50.0000 0.0000 -82.7485 1.0000
50.0000 0.0000 0.0000 50.0000 -1.0000 2.0000 2.3669
50.0000 -1.0000 2.0000 50.0000 0.0000 0.0000 2.3669
50.0000 2.4900 -0.0010 50.0000 -2.4900 0.0009 7.1792
50.0000 2.4900 -0.0010 50.0000 -2.4900 0.0010 7.1792
50.0000 2.4900 -0.0010 50.0000 -2.4900 0.0011 7.2195
50.0000 2.4900 -0.0010 50.0000 -2.4900 0.0012 7.2195
50.0000 -0.0010 2.4900 50.0000 0.0009 -2.4900 4.8045
50.0000 -0.0010 2.4900 50.0000 0.0010 -2.4900 4.8045
50.0000 -0.0010 2.4900 50.0000 0.0011 -2.4900 4.7461
50.0000 2.5000 0.0000 50.0000 0.0000 -2.5000 4.3065
50.0000 2.5000 0.0000 73.0000 25.0000 -18.0000 27.1492
50.0000 2.5000 0.0000 61.0000 -5.0000 29.0000 22.8977
50.0000 2.5000 0.0000 56.0000 -27.0000 -3.0000 31.9030
50.0000 2.5000 0.0000 58.0000 24.0000 15.0000 19.4535
50.0000 2.5000 0.0000 50.0000 3.1736 0.5854 1.0000
50.0000 2.5000 0.0000 50.0000 3.2972 0.0000 1.0000
50.0000 2.5000 0.0000 50.0000 1.8634 0.5757 1.0000
50.0000 2.5000 0.0000 50.0000 3.2592 0.3350 1.0000
60.2574 -34.0099 36.2677 60.4626 -34.1751 39.4387 1.2644
63.0109 -31.0961 -5.8663 62.8187 -29.7946 -4.0864 1.2630
61.2901 3.7196 -5.3901 61.4292 2.2480 -4.9620 1.8731
35.0831 -44.1164 3.7933 35.0232 -40.0716 1.5901 1.8645
22.7233 20.0904 -46.6940 23.0331 14.9730 -42.5619 2.0373
36.4612 47.8580 18.3852 36.2715 50.5065 21.2231 1.4146
90.8027 -2.0831 1.4410 91.1528 -1.6435 0.0447 1.4441
90.9257 -0.5406 -0.9208 88.6381 -0.8985 -0.7239 1.5381
6.7747 -0.2908 -2.4247 5.8714 -0.0985 -2.2286 0.6377
2.0776 0.0795 -1.1350 0.9033 -0.0636 -0.5514 0.9082
"""


def test_ciede2000_sharma_2005_table1():
    t = np.loadtxt(io.StringIO(SHARMA_2005_TABLE1))
    assert t.shape == (34, 7)
    de = jax.jit(delta_e2000)  # one compilation instead of ~100 eager dispatches
    got = np.asarray(de(t[:, :3], t[:, 3:6]))
    # the published values are rounded to 4 decimals: agreement within half a unit of
    # the last digit (plus float64 rounding)
    np.testing.assert_allclose(got, t[:, 6], atol=5e-5 + 1e-9, rtol=0)
    # ΔE00 is symmetric (Sharma et al. note it; pairs 7/8 of the table are swapped copies)
    np.testing.assert_allclose(np.asarray(de(t[:, 3:6], t[:, :3])), got, atol=1e-12)
    assert float(de(t[0, :3], t[0, :3])) == 0.0


def test_ciede2000_float32_matches_to_display_precision():
    t = np.loadtxt(io.StringIO(SHARMA_2005_TABLE1)).astype(np.float32)
    got = np.asarray(jax.jit(delta_e2000)(jnp.asarray(t[:, :3]), jnp.asarray(t[:, 3:6])).astype(jnp.float32))
    # in float32 (how images are scored) the formula keeps ~5 significant digits; pairs
    # 9-15 straddle the hue discontinuity at a* = +-2.49, b* ~ 0.001 and are skipped
    keep = np.r_[0:8, 15:34]
    np.testing.assert_allclose(got[keep], t[keep, 6], atol=2e-3)


def test_srgb_to_lab_known_values():
    lab = np.asarray(jax.jit(srgb_to_lab)(np.array([[1.0, 1, 1], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]])))
    # the commonly tabulated D65 CIELAB of the sRGB primaries (IEC 61966-2-1 matrix)
    want = [[100, 0, 0], [53.2408, 80.0925, 67.2032], [87.7347, -86.1827, 83.1793],
            [32.2970, 79.1875, -107.8602], [0, 0, 0]]
    np.testing.assert_allclose(lab, want, atol=1e-3)


def test_compare_identical_and_different():
    b = Lambert(kd=KD)
    r = render_sphere(b, 16, "point")
    c = compare(r, r)
    assert float(c.delta_e_mean) == 0.0 and np.isinf(float(c.psnr_db))
    r2 = render_sphere(Lambert(kd=KD * 1.1), 16, "point")
    c2 = compare(r, r2)
    assert 0 < float(c2.delta_e_mean) < 10 and 15 < float(c2.psnr_db) < 60
    img = np.asarray(tonemap(r.radiance, 1.0, mask=r.mask))
    assert img.min() >= 0 and img.max() <= 1
    a = np.zeros((4, 4, 3))
    assert abs(float(psnr(a, a + 0.1)) - 20.0) < 1e-9  # MSE 0.01 -> 20 dB


# ------------------------------------------------------------------ the command


def run_cli(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_render_command_writes_png_and_compares(capsys, tmp_path):
    from slicejax.io.runs import write_brdf

    out = tmp_path / "a.png"
    rc, so, err = run_cli(capsys, "render", "--material", "lambert-grey", "--out", str(out), "--size", "16",
                          "--json")
    assert rc == 0, err
    d = json.loads(so)
    assert d["path"] == str(out) and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["a.png"]  # no temporary left behind
    # a Lambertian table on a coarse grid renders like the model (constant in every cell)
    grid = Grid(theta_step=40, phi_step=90)
    table = np.full(grid.shape, 0.5 / np.pi, np.float32)
    h5 = tmp_path / "lam.h5"
    write_brdf(h5, table, grid, {})
    out2 = tmp_path / "b.png"
    rc, so, err = run_cli(capsys, "render", str(h5), "--reference", "lambert-grey", "--out", str(out2),
                          "--size", "16", "--lights", "ring", "--json")
    assert rc == 0, err
    d = json.loads(so)
    assert d["delta_e2000"]["sphere"]["mean"] < 1e-3 and d["psnr_db"]["patch"] > 60
    assert out2.is_file()


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["render", "--out", "x.png"], "give exactly one of"),
        (["render", "--material", "lambert-grey", "--bsdf", "a.bsdf", "--out", "x.png"], "give exactly one of"),
        (["render", "/nonexistent/brdf.h5", "--out", "x.png"], "no such file"),
        (["render", "picture.png", "--out", "x.png"], "expected a dense BRDF .h5"),
        (["render", "--material", "no-such-material", "--out", "x.png"], "'no-such-material' is not in"),
        (["render", "--material", "lambert-grey", "--out", "x.jpg"], "must be a .png"),
        (["render", "--material", "lambert-grey", "--out", "x.png", "--size", "0"], "--size 0"),
        (["render", "--material", "lambert-grey", "--out", "x.png", "--reference", "/no/ref.h5"], "no such file"),
        (["render", "--material", "lambert-grey", "--out", "x.png", "--patch-theta", "95"], "--patch-theta 95"),
        (["render", "--material", "lambert-grey", "--out", "x.png", "--lights", "spot"], "invalid choice"),
    ],
)
def test_render_bad_input_is_one_line_exit_2(capsys, argv, msg, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    try:
        rc, out, err = run_cli(capsys, *argv)
    except SystemExit as e:  # argparse's own errors (usage line + message), also exit 2
        rc = e.code
        out, err = capsys.readouterr()
        assert rc == 2 and msg in err
        return
    assert rc == 2
    assert msg in err
    assert len(err.strip().splitlines()) == 1
    assert "Traceback" not in err
    assert not list(tmp_path.iterdir())  # nothing written
