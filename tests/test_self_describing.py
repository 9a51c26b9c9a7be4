"""Files that describe themselves to generic tools (netCDF dimension scales, units,
conventions, relative source references, the full command line), journal timestamps, and
the eval lookup that reads only the chunks it needs."""

import hashlib
import json
import shlex
import sys
import time

import h5py
import numpy as np
import pytest

from slicejax.cli import _setup_jax, main
from slicejax.cli.main import _brdf_lookup
from slicejax.io import journal as J
from slicejax.io import plan_file as PF
from slicejax.io.device_profile import load_profile
from slicejax.io.runs import read_brdf, read_run
from slicejax.runner import plan as P
from slicejax.slices import Placement

MATERIAL = "kurt-purple-satin"
SMALL = ["--e-s", "20", "--a-s", "90"]
GRID = ["--theta-step", "10", "--phi-step", "30"]


@pytest.fixture(scope="module", autouse=True)
def _jax_cache():
    _setup_jax()


def _cli(monkeypatch, *argv):
    argv = [str(a) for a in argv]
    monkeypatch.setattr(sys, "argv", ["/some/bin/slicejax", *argv])
    assert main(argv) == 0
    return shlex.join(["slicejax", *argv])


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("described")
    (d / "out").mkdir()
    mp = pytest.MonkeyPatch()
    try:
        run, brdf = d / "my run.h5", d / "out" / "brdf.h5"
        sim = _cli(mp, "simulate", "--material", MATERIAL, "--n", "400", *SMALL, "--no-mre", "--out", run)
        rec = _cli(mp, "reconstruct", run, "--out", brdf, *GRID)
    finally:
        mp.undo()
    return {"run": run, "brdf": brdf, "sim": sim, "rec": rec}


def test_brdf_opens_in_xarray_with_named_dims_and_the_grid(files):
    xr = pytest.importorskip("xarray")
    pytest.importorskip("h5netcdf")
    data, grid, attrs = read_brdf(files["brdf"])
    with xr.open_dataset(files["brdf"], engine="h5netcdf") as ds:
        b = ds["brdf"]
        assert b.dims == ("theta_i", "theta_v", "phi_i", "phi_v", "channel")
        for name, axis in (("theta_i", grid.theta), ("theta_v", grid.theta), ("phi_i", grid.phi),
                           ("phi_v", grid.phi)):
            assert np.array_equal(ds[name].values, axis)
            assert ds[name].attrs["units"] == "degree"
        assert list(ds["channel"].values) == ["r", "g", "b"]
        assert b.attrs["units"] == "1/sr"
        assert np.array_equal(b.values, data)


def test_brdf_states_its_conventions_command_and_source(files):
    _, grid, attrs = read_brdf(files["brdf"])
    conv = attrs["conventions"]
    assert conv["theta_range_deg"] == [0.0, grid.theta_max]
    assert "light" in conv["roles"] and "view" in conv["roles"]
    assert "cosine" in conv["values"] and "tangent" in conv["phi"] and "Rec. 709" in conv["rgb"]
    assert attrs["command"] == files["rec"]
    # the run, relative to the BRDF's folder, with its content hash
    assert attrs["run"] == "../my run.h5"
    assert (files["brdf"].parent / attrs["run"]).resolve() == files["run"].resolve()
    assert attrs["run_sha256"] == hashlib.sha256(files["run"].read_bytes()).hexdigest()
    with h5py.File(files["brdf"]) as f:
        assert f["axes/theta"][...].tolist() == grid.theta.tolist()  # the layout old readers know


def test_run_opens_in_xarray_and_names_its_source(files):
    xr = pytest.importorskip("xarray")
    pytest.importorskip("h5netcdf")
    run = read_run(files["run"])
    with xr.open_dataset(files["run"], engine="h5netcdf", group="samples") as ds:
        assert ds["directions"].dims == ("sample", "angle")
        assert ds["values"].dims == ("sample", "channel")
        assert list(ds["angle"].values) == ["theta_i", "phi_i", "theta_v", "phi_v"]
        assert ds["directions"].attrs["units"] == "degree" and ds["values"].attrs["units"] == "1/sr"
        assert np.array_equal(ds["values"].values, run.values)
    a = run.attrs
    assert a["command"] == files["sim"]
    src = (files["run"].parent / a["source_path"]).resolve()
    assert src.is_file() and not a["source_path"].startswith("/")
    assert a["source_sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()
    assert a["conventions"]["theta_range_deg"] == [0.0, 80.0]


def _old_brdf(new, old):
    """A BRDF.h5 in the layout written before dimension scales (gzip, /axes only)."""
    data, grid, attrs = read_brdf(new)
    with h5py.File(old, "w") as f:
        f.create_dataset("brdf", data=data, chunks=(1, 1) + grid.shape[2:], compression="gzip",
                         compression_opts=1, shuffle=True)
        f.create_dataset("axes/theta", data=grid.theta)
        f.create_dataset("axes/phi", data=grid.phi)
        for k in ("format", "format_version", "slicejax_version", "units", "axes", "interp", "source"):
            f.attrs[k] = attrs[k]
        f.attrs["grid"] = json.dumps(grid.to_dict())
    return data, grid


def _full_lookup(data, grid, dirs):
    """The multilinear lookup on the whole table (the reference the chunked read must match)."""
    G, N = len(grid.theta), len(grid.phi)
    ti, tv = (np.clip(dirs[:, k] / grid.theta_step, 0, G - 1) for k in (0, 2))
    pi, pv = (np.mod(dirs[:, k], 360.0) / grid.phi_step for k in (1, 3))
    i0 = [np.minimum(np.floor(x).astype(int), G - 2) for x in (ti, tv)]
    j0 = [np.floor(x).astype(int) for x in (pi, pv)]
    fr = [ti - i0[0], tv - i0[1], pi - j0[0], pv - j0[1]]
    out = np.zeros((len(dirs), 3))
    for c in range(16):
        bits = [(c >> k) & 1 for k in range(4)]
        w = np.ones(len(dirs))
        for k in range(4):
            w *= fr[k] if bits[k] else 1 - fr[k]
        out += w[:, None] * data[i0[0] + bits[0], i0[1] + bits[1], (j0[0] + bits[2]) % N, (j0[1] + bits[3]) % N]
    return out


@pytest.mark.parametrize("n", [4, 300])  # a few subspaces read chunk by chunk; most of the table: all
def test_eval_lookup_reads_chunks_and_matches_the_whole_table_on_old_and_new_files(files, tmp_path, n):
    rng = np.random.default_rng(n)
    dirs = np.c_[rng.uniform(0, 85, n), rng.uniform(-30, 400, n), rng.uniform(0, 85, n), rng.uniform(0, 360, n)]
    dirs[0] = [80, 0, 80, 358]  # the last theta node and the phi wrap
    old = tmp_path / "old.h5"
    data, grid = _old_brdf(files["brdf"], old)
    want = _full_lookup(data, grid, dirs)
    assert np.array_equal(_brdf_lookup(str(files["brdf"]), dirs), want)
    assert np.array_equal(_brdf_lookup(str(old), dirs), want)
    rd, _, _ = read_brdf(old)
    assert np.array_equal(rd, data)


def test_eval_lookup_refuses_a_bad_value_in_what_it_reads(files, tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(files["brdf"].read_bytes())
    with h5py.File(bad, "a") as f:
        f["brdf"][1, 2, 3, 4, 1] = np.nan
    from slicejax.io.runs import RunFormatError
    with pytest.raises(RunFormatError, match=r"/brdf\[1, 2, 3, 4, 1\] = nan"):
        _brdf_lookup(str(bad), np.array([[10.0, 90.0, 20.0, 120.0]]))
    # a point whose corners avoid the bad node reads only good subspaces
    assert np.all(np.isfinite(_brdf_lookup(str(bad), np.array([[50.0, 0.0, 50.0, 0.0]]))))


# --------------------------------------------------------------------------- journals


def _rows(n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 80, (n, 4)), rng.uniform(0, 1, (n, 3))


def test_journal_rows_carry_utc_timestamps_into_hdf5_wal_and_a_rebuild(tmp_path):
    path = tmp_path / "run.h5"
    attrs = {"placement": {"e_s": 20.0, "a_s": 90.0, "theta_max": 80.0, "min_step": 0.5, "hv": True},
             "command": "slicejax acquire x"}
    j = J.Journal.create(path, attrs, fsync=False)
    d, v = _rows(5)
    j.append(d[:3], v[:3], 0, [0, 0, 0], times=[1.0e9, 1.0e9 + 0.5, 1.0e9 + 1.25])
    t0 = time.time()
    j.append(d[3:], v[3:], 1, [0, 0])
    j.close("stopped")
    with h5py.File(path) as f:
        t = f["samples/time"][...]
        assert f["samples/time"].attrs["units"].startswith("seconds since 1970-01-01")
        assert f["samples/sample"].shape == (5,)
        assert json.loads(f.attrs["conventions"])["theta_range_deg"] == [0.0, 80.0]
    assert t[:3].tolist() == [1.0e9, 1.0e9 + 0.5, 1.0e9 + 1.25] and abs(t[3] - t0) < 60 and t[3] == t[4]
    lines = [json.loads(x) for x in J.wal_path(path).read_text().splitlines()[1:]]
    assert [r["t"] for r in lines] == t.tolist()
    path.unlink()  # rebuilt from the WAL: the times come back
    j = J.Journal.resume(path, fsync=False)
    assert np.array_equal(j.rows().time, t) and "rebuilt" in " ".join(j.notes)
    j.close("stopped")
    with h5py.File(path) as f:
        assert np.array_equal(f["samples/time"][...], t)


def test_journal_opens_in_xarray(tmp_path):
    xr = pytest.importorskip("xarray")
    pytest.importorskip("h5netcdf")
    path = tmp_path / "run.h5"
    j = J.Journal.create(path, {"placement": {"theta_max": 80.0}}, fsync=False)
    d, v = _rows(7)
    j.append(d, v, 0, [0] * 7, times=1.7e9)
    j.close("stopped")
    with xr.open_dataset(path, engine="h5netcdf", group="samples") as ds:
        assert ds["flag"].dims == ("sample",) and ds.sizes["sample"] == 7
        assert ds["time"].values.dtype.kind == "M"  # decoded as dates (CF units)


def _old_journal(path, d, v):
    """A journal as written before timestamps and dimension scales (HDF5 and WAL)."""
    attrs = {"placement": {"theta_max": 80.0}, "journal_state": "stopped"}
    with h5py.File(path, "w") as f:
        g = f.create_group("samples")
        for name, a, dt in (("directions", d, np.float64), ("values", v, np.float64),
                            ("step", np.zeros(len(d)), np.int32), ("flag", np.zeros(len(d)), np.int8)):
            g.create_dataset(name, data=np.asarray(a, dt), maxshape=(None,) + np.shape(a)[1:],
                             chunks=(512,) + np.shape(a)[1:])
        f.attrs.update({"format": "slicejax-run", "format_version": 1, "slicejax_version": "0.1.0",
                        "placement": json.dumps(attrs["placement"]), "journal_state": "stopped"})
    head = json.dumps({"wal": "slicejax-journal-wal", "version": 1, "attrs": attrs}) + "\n"
    body = "".join(json.dumps({"i": i, "s": 0, "f": 0, "d": d[i].tolist(), "v": v[i].tolist()}) + "\n"
                   for i in range(len(d)))
    J.wal_path(path).write_text(head + body)


@pytest.mark.parametrize("lose", [0, 2])  # both files whole; the HDF5 file two rows behind its WAL
def test_an_old_journal_resumes_with_nan_times_for_its_old_rows(tmp_path, lose):
    path = tmp_path / "run.h5"
    d, v = _rows(6)
    _old_journal(path, d[:4], v[:4])
    if lose:
        with h5py.File(path, "a") as f:
            for k in ("directions", "values", "step", "flag"):
                f["samples"][k].resize(4 - lose, axis=0)
    j = J.Journal.resume(path, fsync=False)
    assert len(j) == 4 and np.all(np.isnan(j.rows().time))
    j.append(d[4:], v[4:], 1, [0, 0], times=2.0e9)
    j.close("stopped")
    with h5py.File(path) as f:
        t = f["samples/time"][...]
        assert f["samples/directions"].shape == (6, 4)
        resumes = json.loads(f.attrs["resumes"])
    assert np.all(np.isnan(t[:4])) and t[4:].tolist() == [2.0e9, 2.0e9]
    assert [r["row"] for r in resumes] == [4] and resumes[0]["command"]  # the resuming session's command
    j = J.Journal.resume(path, fsync=False)  # and resumes again, both files agreeing
    assert np.array_equal(j.rows().time, t, equal_nan=True)
    j.release()


def test_acquire_journal_records_the_device_description_the_command_and_times(tmp_path, monkeypatch):
    plan = P.make_plan(80, Placement(28.0, 180.0), "", profile=load_profile(), estimate_material=None)
    pf = PF.write_plan(plan, tmp_path / "p.json")
    run = tmp_path / "run.h5"
    cmd = _cli(monkeypatch, "acquire", pf, "--device", "sim:kurt-red-velvet?noise=0.01&seed=2", "--journal", run,
               "--no-fsync")
    with h5py.File(run) as f:
        t = f["samples/time"][...]
        n = f["samples/step"].shape[0]
    r = read_run(run)
    assert r.attrs["command"] == cmd
    assert isinstance(r.attrs["device_info"], dict) and r.attrs["device_info"]  # what the device said it is
    assert len(t) == n and np.all(np.isfinite(t)) and np.all(np.diff(t) >= 0)
