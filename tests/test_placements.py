"""Non-uniform placements: explicit elevation lists, a rotation phi_0 of the azimuthal lattice,
placement files and placement tables naming them; uniform placements unchanged bit for bit."""

import dataclasses
import json

import equinox as eqx
import h5py
import jax.numpy as jnp
import numpy as np
import pytest

from slicejax import reconstruct as R
from slicejax import sampling as S
from slicejax.cli import main
from slicejax.grid import Grid
from slicejax.io.placement_file import PlacementFileError, load_placement
from slicejax.io.tables import TableError, load_table, placement_for, table_placement
from slicejax.slices import Placement, PlacementError, build_structure

SMALL = Grid(theta_step=10, phi_step=30)


def run_cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def highlight(dirs_deg):
    """A smooth anisotropic test BRDF (independent of slicejax's models)."""
    d = np.deg2rad(np.asarray(dirs_deg, np.float64))
    ti, pi, tv, pv = d.T
    wi = np.stack([np.sin(ti) * np.cos(pi), np.sin(ti) * np.sin(pi), np.cos(ti)], 1)
    wv = np.stack([np.sin(tv) * np.cos(pv), np.sin(tv) * np.sin(pv), np.cos(tv)], 1)
    c = np.sum(wi * np.array([-1.0, -1.0, 1.0]) * wv, 1)
    lobe = 3.0 * np.exp(-(1.0 - c) * 20.0 * (1.0 + 0.5 * np.cos(2.0 * pi)))
    return (0.1 + lobe)[:, None] * np.array([1.0, 0.6, 0.3])


def grid_dirs(grid):
    th, ph = grid.theta, grid.phi
    ti, tv, pi, pv = np.meshgrid(th, th, ph, ph, indexing="ij")
    return np.stack([ti, pi, tv, pv], -1).reshape(-1, 4)


def simulated(st, n, values=None):
    vals = highlight(st.dirs) if values is None else values
    return S.run_jit(S.Sampler(S.geometry(st), jnp.asarray(S.schedule(n, st.n0)), jnp.asarray(n)),
                     jnp.asarray(vals))


def assert_same_structure(a, b):
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y), f.name
        elif f.name != "placement":
            assert x == y, f.name


# --------------------------------------------------------------------------- the placement


def test_explicit_uniform_list_is_the_uniform_placement_bit_for_bit():
    for e_s, a_s in ((16, 36), (14, 36), (28, 180)):
        uni = Placement(e_s, a_s)
        elev = [k * e_s for k in range(int(np.ceil(80 / e_s)))] + [80]
        exp = Placement.from_elevations(elev, a_s, phi_0=0)
        assert_same_structure(build_structure(uni), build_structure(exp))
        assert exp.e_s == max(np.diff(elev))
    # a uniform placement keeps its repr (a cache key) and its record
    assert repr(Placement(16, 36)) == "Placement(e_s=16, a_s=36, theta_max=80.0, min_step=0.5, hv=True)"
    assert Placement(16, 36).to_dict() == {"e_s": 16, "a_s": 36, "theta_max": 80.0, "min_step": 0.5, "hv": True}
    p = Placement.from_elevations([0, 8, 18, 30, 44, 60, 80], 36, phi_0=5)
    assert Placement(**json.loads(json.dumps(p.to_dict()))) == p


def test_non_uniform_structure():
    p = Placement.from_elevations([0, 8, 18, 30, 44, 60, 80], 180)
    st = build_structure(p)
    assert st.elev.tolist() == [0, 8, 18, 30, 44, 60, 80]
    assert set(st.elev) <= set(st.h_t) and st.h_t[-1] == 80
    assert np.array_equal(st.sample_ids(st.dirs), np.arange(st.n_samples))
    assert st.summary()["elevations"] == [0, 8, 18, 30, 44, 60, 80]


@pytest.mark.parametrize("kw, msg", [
    (dict(elevations=[0, 10, 10, 80]), "strictly increasing (10 then 10)"),
    (dict(elevations=[0, 30, 20, 80]), "strictly increasing (30 then 20)"),
    (dict(elevations=[5, 10, 80]), "must start at 0"),
    (dict(elevations=[0, 10, 70]), "must end at theta_max = 80"),
    (dict(elevations=[0]), "at least 0 and theta_max"),
    (dict(elevations=[0, 40, 80], a_s=7), "a_s = 7 must divide 360"),
    (dict(elevations=[0, 40, 80], phi_0=20), "phi_0 = 20 must be in [0, a_s/2)"),
    (dict(elevations=[0, 40, 80], phi_0=-1), "phi_0 = -1 must be in [0, a_s/2)"),
    (dict(elevations=[0, 40, 80], e_s=10), "largest elevation interval"),
    (dict(elevations=[0, "x", 80]), "is not a finite number"),
])
def test_bad_explicit_placements_are_one_line(kw, msg):
    kw = {"e_s": None, "a_s": 36, **kw}
    with pytest.raises(PlacementError) as e:
        Placement(**kw)
    assert msg in str(e.value) and "\n" not in str(e.value)


def test_phi_0_rotates_the_directions_only():
    base, rot = build_structure(Placement(20, 60)), build_structure(Placement(20, 60, phi_0=7))
    for f in ("az_u", "h_u", "corner_u", "az_t", "h_t", "points", "initial", "keys"):
        assert np.array_equal(getattr(base, f), getattr(rot, f)), f
    moved = base.dirs[:, [0, 2]] > 0
    want = np.where(moved, np.mod(base.dirs[:, [1, 3]] + 7, 360), 0.0)
    np.testing.assert_allclose(rot.dirs[:, [1, 3]], want, atol=1e-12)
    assert np.array_equal(rot.sample_ids(rot.dirs), np.arange(rot.n_samples))
    assert np.all(rot.sample_ids(base.dirs[moved.all(1)]) == -1)  # the unrotated lattice is off it


# --------------------------------------------------------------------------- reconstruction


def test_reconstruction_is_rotation_equivariant():
    """A material measured with the lattice rotated by phi_0 reconstructs, at rotated points,
    what the unrotated lattice gives at the points (same values at the same lattice
    positions): the pointwise formula's phi_0 against phi_0 = 0."""
    p0, p1 = Placement(20, 60), Placement(20, 60, phi_0=11.5)
    st0, st1 = build_structure(p0), build_structure(p1)
    s = simulated(st0, 1500)
    rng = np.random.default_rng(3)
    q = np.stack([rng.uniform(0, 80, 400), rng.uniform(0, 360, 400), rng.uniform(0, 80, 400),
                  rng.uniform(0, 360, 400)], 1)
    q[:40, 0] = 0.0  # theta_i = 0 and measured elevations too
    q[40:80, 2] = 40.0
    qr = q.copy()
    qr[:, [1, 3]] = np.mod(q[:, [1, 3]] + 11.5, 360)
    for interp in ("linear", "pchip"):
        a = R.reconstruct_points(st0, s.measured, s.values, q, interp)
        b = R.reconstruct_points(st1, s.measured, s.values, qr, interp)
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12)
    # the measured values are reproduced at the rotated sample positions
    m = np.flatnonzero(np.asarray(s.measured))
    got = R.reconstruct_points(st1, s.measured, s.values, st1.dirs[m], "pchip")
    np.testing.assert_allclose(got, np.asarray(s.values)[m], rtol=1e-9)


@pytest.mark.parametrize("phi_0, fast", [(30.0, True), (7.0, False), (15.0, False)])
def test_grid_kernels_with_phi_0_equal_points(phi_0, fast):
    """phi_0 a multiple of the grid's phi step keeps the cell layout; any other goes to the
    gather kernel; both equal the pointwise formula."""
    st = build_structure(Placement(20, 180, phi_0=phi_0))
    s = simulated(st, 400)
    rg = R.recon_geometry(st, SMALL)
    assert rg.fast == fast
    rec = np.asarray(R.reconstruct_grid_jit(rg, s.measured, s.values, "pchip")).reshape(-1, 3)
    want = R.reconstruct_points(st, s.measured, s.values, grid_dirs(SMALL), "pchip")
    np.testing.assert_array_less(np.abs(rec - want).max(), 1e-10 * np.abs(want).max())
    if fast:
        gg = dataclasses.replace(rg, cells=None)  # the gather kernel on the same geometry
        rec_g = np.asarray(R.reconstruct_grid_jit(gg, s.measured, s.values, "pchip")).reshape(-1, 3)
        np.testing.assert_array_less(np.abs(rec_g - want).max(), 1e-10 * np.abs(want).max())


def test_non_uniform_grid_kernel_equals_points():
    st = build_structure(Placement.from_elevations([0, 10, 30, 50, 80], 180))
    s = simulated(st, 400)
    rg = R.recon_geometry(st, SMALL)
    assert rg.fast
    rec = np.asarray(R.reconstruct_grid_jit(rg, s.measured, s.values, "linear")).reshape(-1, 3)
    want = R.reconstruct_points(st, s.measured, s.values, grid_dirs(SMALL), "linear")
    np.testing.assert_array_less(np.abs(rec - want).max(), 1e-10 * np.abs(want).max())


# --------------------------------------------------------------------------- files and tables


def test_placement_files(tmp_path):
    t = tmp_path / "p.toml"
    t.write_text("elevations = [0, 8, 18, 30, 44, 60, 80]\na_s = 36\nphi_0 = 5\n")
    p = load_placement(t)
    assert p == Placement.from_elevations([0, 8, 18, 30, 44, 60, 80], 36, phi_0=5)
    j = tmp_path / "p.json"
    j.write_text(json.dumps({"e_s": 16, "a_s": 36, "min_step": 1}))
    assert load_placement(j) == Placement(16, 36, min_step=1)
    t.write_text("e_s = 28\na_s = 180\n")  # the placement --e-s 28 --a-s 180 names, repr (cache key) too
    assert repr(load_placement(t)) == repr(Placement(28.0, 180.0))
    bad = [
        ("elevations = [0, 30, 20, 80]\na_s = 36", "strictly increasing"),
        ("elevations = [0, 30, 70]\na_s = 36\ntheta_max = 80", "must end at theta_max = 80"),
        ("elevations = [2, 30, 80]\na_s = 36", "must start at 0"),
        ("elevations = [0, 30, 80]\na_s = 35", "a_s = 35 must divide 360"),
        ("elevations = [0, 30, 80]", "a_s (the azimuthal step, degrees) is missing"),
        ("elevations = [0, 30, 80]\ne_s = 30\na_s = 36", "one of them"),
        ("elevations = [0, 30, 80]\na_s = 36\nfoo = 1", "unknown key(s) foo"),
        ("elevations = [0, 30, 80]\na_s = 36\nphi_0 = 18", "phi_0 = 18 must be in [0, a_s/2)"),
        ("elevations = [0, 30, 100]\na_s = 36\ntheta_max = 100", "theta_max = 100 must be in (0, 90)"),
        ("elevations = 3\na_s = 36", "must be a list of degrees"),
        ("a_s = [", "invalid TOML"),
    ]
    for text, msg in bad:
        t.write_text(text)
        with pytest.raises(PlacementFileError) as e:
            load_placement(t)
        assert msg in str(e.value) and str(t) in str(e.value) and "\n" not in str(e.value), text
    with pytest.raises(PlacementFileError, match="no such file"):
        load_placement(tmp_path / "none.toml")


def test_tables_name_non_uniform_placements(capsys, tmp_path):
    c = tmp_path / "t.csv"
    c.write_text("n_max,e_s,a_s,elevations,phi_0\n1000,28,180,,\n5000,,60,0 10 30 50 80,7\ninf,14,36,,\n")
    assert table_placement(500, c)[0] == Placement(28.0, 180.0)
    pl, path = table_placement(3000, c)
    assert pl == Placement.from_elevations([0, 10, 30, 50, 80], 60, phi_0=7) and path == str(c)
    assert load_table(c)[1] == (5000, 30, 60)
    assert placement_for(500, c) == (28, 180, str(c))
    with pytest.raises(TableError, match="non-uniform"):
        placement_for(3000, c)
    t = tmp_path / "t.toml"
    t.write_text('rows = [{n_max = 1000, a_s = 60, elevations = [0, 10, 30, 50, 80]},\n'
                 '        {n_max = inf, e_s = 14, a_s = 36}]\n')
    assert table_placement(800, t)[0] == Placement.from_elevations([0, 10, 30, 50, 80], 60)
    rc, out, err = run_cli(capsys, "plan", "--n", 2000, "--table", c, "--no-estimate", "--out", tmp_path / "p.json",
                           "--json")
    assert rc == 0, err
    assert json.loads(out)["table"] == str(c) and json.loads(out)["a_s"] == 60
    from slicejax.io.plan_file import read_plan

    assert read_plan(tmp_path / "p.json").placement == Placement.from_elevations([0, 10, 30, 50, 80], 60, phi_0=7)
    c.write_text("n_max,e_s,a_s,elevations\ninf,,60,0 30 20 80\n")
    with pytest.raises(TableError, match="strictly increasing"):
        table_placement(10, c)


# --------------------------------------------------------------------------- the command line


def _file(tmp_path, text, name="pl.toml"):
    f = tmp_path / name
    f.write_text(text)
    return f


def test_simulate_and_reconstruct_uniform_file_is_bit_identical(capsys, tmp_path):
    f = _file(tmp_path, "elevations = [0, 20, 40, 60, 80]\na_s = 180\nphi_0 = 0\n")
    common = ["simulate", "--material", "kurt-red-velvet", "--n", 700, "--theta-step", 10,
              "--phi-step", 30, "--json"]
    outs, runs = [], []
    for i, extra in enumerate((["--e-s", 20, "--a-s", 180], ["--placement", f])):
        run = tmp_path / f"run{i}.h5"
        rc, out, err = run_cli(capsys, *common, *extra, "--out", run)
        assert rc == 0, err
        outs.append(json.loads(out))
        runs.append(run)
    assert outs[0]["mre_percent"] == outs[1]["mre_percent"] and outs[1]["elevations"] == [0, 20, 40, 60, 80]
    with h5py.File(runs[0]) as a, h5py.File(runs[1]) as b:
        for k in ("directions", "values", "step"):
            assert np.array_equal(a["samples"][k][...], b["samples"][k][...]), k
        assert "elevations" in json.loads(b.attrs["placement"])
    brdfs = []
    for i, run in enumerate(runs):
        o = tmp_path / f"brdf{i}.h5"
        rc, _, err = run_cli(capsys, "reconstruct", run, "--out", o, "--theta-step", 10, "--phi-step", 30)
        assert rc == 0, err
        with h5py.File(o) as h:
            brdfs.append(h["brdf"][...])
    assert np.array_equal(brdfs[0], brdfs[1])


def test_simulate_non_uniform_and_rotated(capsys, tmp_path):
    f = _file(tmp_path, "elevations = [0, 12, 30, 52, 70]\na_s = 180\nphi_0 = 7\ntheta_max = 70\n")
    run = tmp_path / "run.h5"
    rc, out, err = run_cli(capsys, "simulate", "--material", "kurt-red-velvet", "--n", 700, "--placement", f,
                           "--theta-step", 10, "--phi-step", 30, "--json", "--out", run)
    assert rc == 0, err
    d = json.loads(out)
    assert d["theta_max"] == 70 and d["phi_0"] == 7 and 0 < d["mre_percent"] < 100
    o = tmp_path / "brdf.h5"
    rc, _, err = run_cli(capsys, "reconstruct", run, "--out", o, "--theta-step", 10, "--phi-step", 30)
    assert rc == 0, err
    with h5py.File(o) as h:
        assert h["brdf"].shape == (8, 8, 12, 12, 3)
        assert json.loads(h.attrs["placement"])["phi_0"] == 7


@pytest.mark.parametrize("argv, msg", [
    (["simulate", "--material", "lambert-grey", "--n", 100, "--no-mre", "--e-s", 20], "not both"),
    (["slices", "--placement", "BAD"], "strictly increasing"),
    (["plan", "--n", 100, "--out", "p.json", "--placement", "BAD"], "strictly increasing"),
])
def test_bad_placement_options_are_one_line(capsys, tmp_path, argv, msg):
    bad = _file(tmp_path, "elevations = [0, 30, 20, 80]\na_s = 180\n", "bad.toml")
    good = _file(tmp_path, "e_s = 28\na_s = 180\n")
    argv = [str(bad) if a == "BAD" else a for a in argv]
    if msg == "not both":
        argv += ["--placement", good]
    argv = [str(tmp_path / a) if a == "p.json" else a for a in argv]
    rc, _, err = run_cli(capsys, *argv)
    assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1, err


def _bit_equal_pairs(d, canon):
    """Each pair equals its canonical direction pair or that pair's reciprocal image, bit for bit."""
    return bool(np.all(np.all(d == canon, 1) | np.all(d == canon[:, [2, 3, 0, 1]], 1)))


def test_plan_and_acquire_follow_a_non_uniform_placement(capsys, tmp_path):
    from slicejax.io import plan_file as PF

    f = _file(tmp_path, "elevations = [0, 18, 44, 80]\na_s = 180\nphi_0 = 30\n")
    pf = tmp_path / "p.json"
    rc, out, err = run_cli(capsys, "plan", "--n", 120, "--placement", f, "--no-estimate", "--out", pf, "--json")
    assert rc == 0, err
    plan = PF.read_plan(pf)
    pl = load_placement(f)
    assert plan.placement == pl and json.loads(out)["fingerprint"] == plan.fingerprint()
    st = build_structure(pl)
    ids = st.sample_ids(plan.initial_directions)
    assert np.all(ids >= 0) and np.all(st.initial[ids])
    assert _bit_equal_pairs(plan.initial_directions, st.dirs[ids])
    run = tmp_path / "run.h5"
    rc, out, err = run_cli(capsys, "acquire", pf, "--device", "sim:kurt-red-velvet", "--journal", run,
                           "--no-fsync", "--json")
    assert rc == 0, err
    with h5py.File(run) as h:
        d = h["samples/directions"][...]
        assert Placement(**json.loads(h.attrs["placement"])) == pl
    got = st.sample_ids(d)
    assert len(d) == 120 and np.all(got >= 0) and len(np.unique(got)) == 120
    assert _bit_equal_pairs(d, st.dirs[got])


# --------------------------------------------------------------------------- the objective


class _Lobe(eqx.Module):
    """highlight() as a JAX model (radians), so values at moved positions are differentiable."""

    def __call__(self, d):
        ti, pi, tv, pv = d[0], d[1], d[2], d[3]
        wi = jnp.stack([jnp.sin(ti) * jnp.cos(pi), jnp.sin(ti) * jnp.sin(pi), jnp.cos(ti)])
        wv = jnp.stack([jnp.sin(tv) * jnp.cos(pv), jnp.sin(tv) * jnp.sin(pv), jnp.cos(tv)])
        c = jnp.sum(wi * jnp.array([-1.0, -1.0, 1.0]) * wv)
        lobe = 3.0 * jnp.exp(-(1.0 - c) * 20.0 * (1.0 + 0.5 * jnp.cos(2.0 * pi)))
        return (0.1 + lobe) * jnp.array([1.0, 0.6, 0.3])


def test_elevation_objective_gradient_matches_finite_differences():
    """At the placement's own elevations the objective is the pointwise MRE; its gradient in
    the interior elevations equals central differences (random query points: no selection
    changes within +-eps)."""
    import jax

    from slicejax.metrics import mre_percent as subset_mre
    from slicejax.optimise import elevation_objective

    brdf = _Lobe()
    st = build_structure(Placement.from_elevations([0, 14, 36, 60, 80], 180))
    s = simulated(st, 400)
    rng = np.random.default_rng(0)
    q = np.stack([rng.uniform(0, 80, 200), rng.uniform(0, 360, 200), rng.uniform(0, 80, 200),
                  rng.uniform(0, 360, 200)], 1)
    f, x0 = elevation_objective(st, s.measured, brdf, q, "linear")
    assert np.array_equal(np.asarray(x0), [14, 36, 60])
    fj = jax.jit(f)
    ref = np.asarray(jax.vmap(brdf)(jnp.deg2rad(jnp.asarray(q))))
    want = float(subset_mre(ref, R.reconstruct_points(st, s.measured, jax.vmap(brdf)(jnp.deg2rad(st.dirs)), q,
                                                      "linear")))
    np.testing.assert_allclose(float(fj(x0)), want, rtol=1e-10)
    g = np.asarray(jax.jit(jax.grad(f))(x0))
    eps = 1e-5
    fd = np.array([(float(fj(x0.at[i].add(eps))) - float(fj(x0.at[i].add(-eps)))) / (2 * eps)
                   for i in range(len(x0))])
    assert np.all(np.abs(g) > 1e-3)  # the elevations matter
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8)


def test_grid_objective_gradient_matches_finite_differences():
    """The same on a whole (reduced) grid by the gather kernel: at the placement's elevations
    it is the dense reconstruction's MRE."""
    import jax

    from slicejax.optimise import grid_objective

    brdf = _Lobe()
    st = build_structure(Placement.from_elevations([0, 14, 36, 63, 80], 180))
    s = simulated(st, 400)
    ref = np.asarray(jax.vmap(brdf)(jnp.deg2rad(jnp.asarray(grid_dirs(SMALL))))).reshape(SMALL.shape)
    f, x0 = grid_objective(st, s.measured, brdf, SMALL, ref, "pchip")
    fj = jax.jit(f)
    vals = jax.vmap(brdf)(jnp.deg2rad(st.dirs))
    rec = np.asarray(R.reconstruct_grid_jit(R.recon_geometry(st, SMALL), s.measured, vals, "pchip"))
    np.testing.assert_allclose(float(fj(x0)), 100.0 * np.mean(np.abs(rec - ref) / ref), rtol=1e-9)
    g = np.asarray(jax.jit(jax.grad(f))(x0))
    eps = 1e-5
    fd = np.array([(float(fj(x0.at[i].add(eps))) - float(fj(x0.at[i].add(-eps)))) / (2 * eps)
                   for i in range(len(x0))])
    assert np.all(np.abs(g) > 1e-3)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8)
