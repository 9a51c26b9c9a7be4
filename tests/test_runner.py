"""The runner in-process: travel model, ordering, devices, plans, journal, faults, estimate.

The subprocess tests (SIGKILL + resume, the TCP emulator) are in test_runner_process.py.
Budgets are small (placement e_s = 28, a_s = 180, n0 = 55) to keep the run short.
"""

import dataclasses
import fcntl
import json
import math
import os
import signal
import socket

import h5py
import numpy as np
import pytest

from slicejax.cli import _setup_jax, main
from slicejax.io import journal as J
from slicejax.io import plan_file as PF
from slicejax.io.device_profile import load_profile, profile_from_dict
from slicejax.pipeline import structure_for
from slicejax.runner import devices as D
from slicejax.runner import plan as P
from slicejax.runner.acquire import INVALID_CHECK_AFTER, AcquireOptions, acquire
from slicejax.runner.profile import move_seconds, travel
from slicejax.slices import Placement

PL = Placement(28.0, 180.0)
N = 200
MATERIAL = "kurt-red-velvet"
FAST = AcquireOptions(retries=2, backoff_s=0.001, fsync=False, progress_interval_s=1e9)


@pytest.fixture(scope="module", autouse=True)
def _jax_cache():
    _setup_jax()  # the persistent compilation cache main() uses: later runs recompile nothing


@pytest.fixture(scope="module")
def profile():
    return load_profile()


@pytest.fixture(scope="module")
def plan(profile):
    return P.make_plan(N, PL, "", profile=profile, estimate_material=MATERIAL)


def run_cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


# --------------------------------------------------------------------------- travel model


def test_move_time_against_integrated_motion(profile):
    """Trapezoid/triangle durations against a numerical integration of the motion
    (accelerate at a up to v, cruise, decelerate) that shares no formula with the code."""
    ax = profile.axes[0]
    v, a = ax.speed_deg_s, ax.accel_deg_s2
    dt = 5e-5
    for d in (0.05, 0.5, v * v / a * 0.999, v * v / a * 1.001, 25.0):
        x, vel, t = 0.0, 0.0, 0.0
        for _ in range(10**6):  # bounded: at most 50 s of motion at dt
            stop_dist = vel * vel / (2 * a)
            if x + stop_dist >= d:
                vel = max(vel - a * dt, 0.0)
            else:
                vel = min(vel + a * dt, v)
            x += vel * dt
            t += dt
            if vel == 0.0 and x > 0:
                break
        dist = np.zeros(4)
        dist[0] = d
        # tolerance: the Euler scheme is off by a few steps dt at each change of phase
        assert abs(float(move_seconds(profile, dist[None])[0]) - t) < 10 * dt


def test_device_clock_matches_planner_travel(profile):
    """The simulated device's scalar clock and the planner's vectorised travel model agree
    on random paths (wrap-around azimuths, theta = 0 holds included)."""
    rng = np.random.default_rng(1)
    path = np.column_stack([rng.choice([0.0, 20.0, 40.0, 80.0], 60), rng.uniform(0, 360, 60),
                            rng.choice([0.0, 28.0, 56.0], 60), rng.uniform(0, 360, 60)])
    path[5] = path[4]  # a repeat: no move, no settle
    dev = D.SimulatedDevice("lambert-grey", profile=profile)
    dev.open()
    for d in path:
        dev.measure(d[None])
    t = travel(profile, profile.home, path)
    assert dev.clock() == pytest.approx(t.seconds, rel=1e-12)
    assert t.settle_s == pytest.approx(profile.settle_s * 59)


def test_profile_validation(tmp_path):
    d = load_profile().to_dict()
    d["axes"]["phi_v"]["speed_deg_s"] = -1
    with pytest.raises(Exception, match="speed_deg_s = -1 must be > 0"):
        profile_from_dict(d)
    d = load_profile().to_dict()
    d["warp"] = 1
    with pytest.raises(Exception, match=r"unknown key warp \(allowed keys: name, "):
        profile_from_dict(d)


def test_profile_file_errors_are_one_line(tmp_path):
    from slicejax.io.device_profile import ProfileError

    with pytest.raises(ProfileError, match="none.toml: no such file"):
        load_profile(tmp_path / "none.toml")
    with pytest.raises(ProfileError, match="is a directory, expected a device profile TOML file"):
        load_profile(tmp_path)
    (tmp_path / "bad.toml").write_bytes(b"name = \"x\"\n[speed\n")
    with pytest.raises(ProfileError, match="bad.toml: invalid TOML"):
        load_profile(tmp_path / "bad.toml")


# --------------------------------------------------------------------------- ordering


def test_order_is_a_sweep_permutation_and_beats_naive(profile):
    st = structure_for(PL)
    ids = np.flatnonzero(st.initial)
    o = P.order_batch(PL, ids, profile.home, profile)
    assert sorted(o.ids.tolist()) == ids.tolist()
    # each direction names its sample (possibly as the reciprocal image)
    assert np.array_equal(st.sample_ids(o.directions), o.ids)
    # bit-equal physical samples: the simulated device evaluates at the same angles
    assert np.array_equal(D.canonical_pairs(o.directions), st.dirs[o.ids])
    assert o.slices < len(ids)  # samples were grouped into sweeps
    t_opt = travel(profile, profile.home, o.directions)
    t_naive = travel(profile, profile.home, P.naive_order(PL, ids).directions)
    assert t_opt.move_s < t_naive.move_s and t_opt.travel_deg < t_naive.travel_deg
    again = P.order_batch(PL, ids[::-1], profile.home, profile)
    assert np.array_equal(again.ids, o.ids)  # deterministic in the set


def test_plan_estimate_reports_naive_and_optimised(plan):
    e = plan.estimate
    assert e["samples"] == N and e["hours"] < e["hours_naive"]
    assert e["travel_deg"] < e["travel_deg_naive"]
    assert sum(b["samples"] for b in e["batches"]) == N


def test_plan_and_runner_share_one_host_sampler_below_both():
    """The estimate and the runner step the same host driver of the sampler, which sits
    below both modules: the plan module imports neither the runner nor it lazily."""
    import subprocess
    import sys

    from slicejax.runner import _host
    from slicejax.runner import acquire as A

    assert P.HostSampler is _host.HostSampler is A.HostSampler
    code = "import sys, slicejax.runner.plan; sys.exit('slicejax.runner.acquire' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0


# --------------------------------------------------------------------------- devices


def test_noise_is_a_function_of_seed_and_sample():
    dev = D.SimulatedDevice("kurt-red-velvet", noise=0.05, seed=7)
    dev.open()
    a = np.array([[28.0, 90.0, 56.0, 270.0], [0.0, 45.0, 28.0, 10.0]])
    recip = a[:, [2, 3, 0, 1]]
    v1 = dev.measure(a).values
    v2 = dev.measure(a[::-1]).values[::-1]  # other call order
    v3 = dev.measure(recip).values  # reciprocal images are the same sample
    assert np.array_equal(v1, v2) and np.array_equal(v1, v3)
    clean = dev.clean_values(a)
    assert not np.allclose(v1, clean)
    other = D.SimulatedDevice("kurt-red-velvet", noise=0.05, seed=8)
    other.open()
    assert not np.array_equal(other.measure(a).values, v1)


def test_noise_statistics():
    """z is standard normal: mean 0, variance 1 over many samples (5 sigma bounds)."""
    rng = np.random.default_rng(0)
    canon = np.column_stack([rng.uniform(0, 80, 20000), rng.uniform(0, 360, 20000),
                             rng.uniform(0, 80, 20000), rng.uniform(0, 360, 20000)])
    z = D.noise_normals(3, canon).ravel()
    n = len(z)
    assert abs(z.mean()) < 5 / math.sqrt(n)
    assert abs(z.var() - 1) < 5 * math.sqrt(2 / n)


@pytest.mark.parametrize("uri, msg", [
    ("foo:bar", "unknown device URI 'foo:bar'"),
    ("sim:", "no material"),
    ("sim:lambert-grey?nosie=0.1", "unknown parameter 'nosie'"),
    ("sim:lambert-grey?noise=-1", "noise='-1' must be >= 0"),
    ("sim:lambert-grey?faults=fire:0.1", "fault kind 'fire' is unknown"),
    ("sim:lambert-grey?faults=nan:2", "probability must be in [0, 1]"),
    ("sim:no-such-material", "'no-such-material' is not in the library"),
    ("tcp://127.0.0.1", "expected tcp://HOST:PORT"),
    ("tcp://127.0.0.1:99999", "expected tcp://HOST:PORT"),
    ("tcp://127.0.0.1:5000?timeout=0", "timeout='0' must be > 0"),
])
def test_bad_device_uri_is_one_line_exit_2(capsys, tmp_path, plan, uri, msg):
    pf = PF.write_plan(plan, tmp_path / "p.json")
    rc, out, err = run_cli(capsys, "acquire", pf, "--device", uri, "--journal", tmp_path / "r.h5")
    assert rc == 2, err
    assert msg in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "r.h5").exists()


# --------------------------------------------------------------------------- plans


def test_plan_cli_json_h5_roundtrip_and_show(capsys, tmp_path):
    rc, out, err = run_cli(capsys, "plan", "--n", 120, "--out", tmp_path / "p.json", "--json")
    assert rc == 0, err
    d = json.loads(out)
    assert {"n", "e_s", "a_s", "n0", "estimated_hours", "estimated_hours_naive"} <= set(d)
    assert (d["n"], d["e_s"], d["a_s"], d["n0"]) == (120, 28, 180, 55)  # Table 1: n <= 667
    p = PF.read_plan(tmp_path / "p.json")
    PF.write_plan(p, tmp_path / "p.h5")
    q = PF.read_plan(tmp_path / "p.h5")
    assert q.fingerprint() == p.fingerprint() == d["fingerprint"]
    assert np.array_equal(q.initial_directions, p.initial_directions)
    assert q.estimate["hours"] == p.estimate["hours"]
    rc, out, err = run_cli(capsys, "plan", "--show", tmp_path / "p.h5")
    assert rc == 0 and "naive order" in out and "batch  0" in out
    rc, out, _ = run_cli(capsys, "plan", "--show", tmp_path / "p.h5", "--json")
    assert json.loads(out)["fingerprint"] == p.fingerprint()


def test_plan_cli_h5_without_table_reads_back(capsys, tmp_path):
    """`plan --out p.h5` with the placement given (table "") and with a table path starting
    with "[": both read back (the empty string was parsed as JSON)."""
    for name, extra in (("p.h5", ["--e-s", 28, "--a-s", 180]), ("q.h5", [])):
        rc, out, err = run_cli(capsys, "plan", "--n", 120, *extra, "--no-estimate", "--out", tmp_path / name,
                               "--json")
        assert rc == 0, err
        fp = json.loads(out)["fingerprint"]
        rc, out, err = run_cli(capsys, "plan", "--show", tmp_path / name, "--json")
        assert rc == 0, err
        assert json.loads(out)["fingerprint"] == fp and PF.read_plan(tmp_path / name).fingerprint() == fp
    p = PF.read_plan(tmp_path / "p.h5")
    assert p.table == ""
    q = PF.write_plan(dataclasses.replace(p, table="[tables]/t.csv"), tmp_path / "r.h5")
    assert PF.read_plan(q).table == "[tables]/t.csv"


def _plan_variants(plan, tmp_path):
    good = json.loads(PF.write_plan(plan, tmp_path / "good.json").read_text())
    yield "not json", "{oops", "not a JSON plan"
    yield "list", "[1, 2]", "top level is list"
    yield "format", json.dumps({**good, "format": "slicejax-run"}), "expected 'slicejax-plan'"
    yield "version", json.dumps({**good, "format_version": 2}), "plan format_version 2"
    missing = dict(good)
    del missing["placement"]
    yield "missing", json.dumps(missing), "missing 'placement'"
    yield "placement", json.dumps({**good, "placement": {**good["placement"], "a_s": 7}}), "a_s = 7 must divide 360"
    yield "n", json.dumps({**good, "n": 10}), "smaller than n0 = 55"
    yield "n type", json.dumps({**good, "n": "many"}), "is not a positive integer budget"
    yield "dirs shape", json.dumps({**good, "initial_directions": [[1, 2, 3]]}), "initial_directions has shape"
    bad = [list(r) for r in good["initial_directions"]]
    bad[0] = [1.0, 2.0, 3.0, 4.0]
    yield "dirs", json.dumps({**good, "initial_directions": bad}), "are not the 55 slice intersections"
    prof = json.loads(json.dumps(good["profile"]))
    prof["axes"]["theta_i"]["accel_deg_s2"] = 0
    yield "profile", json.dumps({**good, "profile": prof}), "accel_deg_s2 = 0 must be > 0"
    yield "ordering", json.dumps({**good, "ordering": "tsp/9"}), "ordering 'tsp/9'"
    al = good["algorithm"]
    yield "p1 string", json.dumps({**good, "algorithm": {**al, "p1": "5"}}), "p1 = '5' is not an integer"
    yield "p2 bool", json.dumps({**good, "algorithm": {**al, "p2": True}}), "p2 = 'True' is not an integer"
    yield "p1 float", json.dumps({**good, "algorithm": {**al, "p1": 5.0}}), "p1 = '5.0' is not an integer"
    yield "p1 negative", json.dumps({**good, "algorithm": {**al, "p1": -1}}), "p1 = -1 must be in 0..100"
    yield "p2 huge", json.dumps({**good, "algorithm": {**al, "p2": 1000000}}), "p2 = 1000000 must be in 0..100"
    yield "p none", json.dumps({**good, "algorithm": {**al, "p1": 0, "p2": 0}}), "p1 + p2 = 0 must be in 1..100"
    yield "k nan", json.dumps({**good, "algorithm": {**al, "k": float("nan")}}), "k = nan must be in (0, 1]"
    yield "k inf", json.dumps({**good, "algorithm": {**al, "k": float("inf")}}), "k = inf must be in (0, 1]"
    yield "k zero", json.dumps({**good, "algorithm": {**al, "k": 0}}), "k = 0 must be in (0, 1]"
    yield "k big", json.dumps({**good, "algorithm": {**al, "k": 1.5}}), "k = 1.5 must be in (0, 1]"
    yield "k string", json.dumps({**good, "algorithm": {**al, "k": "0.9"}}), "k = '0.9' is not a number"
    yield "algo key", json.dumps({**good, "algorithm": {**al, "q": 1}}), "unknown keys ['q']"
    cap = structure_for(PL).n_samples
    yield "n wraps", json.dumps({**good, "n": 2**32 + 100}), f"n = {2**32 + 100} is more than the {cap} distinct"
    yield "n over", json.dumps({**good, "n": cap + 1}), f"choose n <= {cap}"
    yield "n bool", json.dumps({**good, "n": True}), "is not a positive integer budget"


def test_malformed_plans_are_one_line_exit_2(capsys, tmp_path, plan):
    for name, text, msg in _plan_variants(plan, tmp_path):
        f = tmp_path / f"{name.replace(' ', '_')}.json"
        f.write_text(text)
        for argv in (["plan", "--show", f], ["acquire", f, "--device", "sim:lambert-grey",
                                             "--journal", tmp_path / "r.h5"]):
            rc, out, err = run_cli(capsys, *argv)
            assert rc == 2, (name, err)
            assert msg in err, (name, err)
            assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    h = tmp_path / "garbage.h5"
    h.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 100)
    rc, _, err = run_cli(capsys, "plan", "--show", h)
    assert rc == 2 and "not an HDF5 or JSON plan" in err
    rc, _, err = run_cli(capsys, "plan", "--show", tmp_path / "none.json")
    assert rc == 2 and "no such plan file" in err
    rc, _, err = run_cli(capsys, "plan", "--n", 100, "--out", tmp_path / "p.txt")
    assert rc == 2 and "a plan is .json or .h5" in err
    rc, _, err = run_cli(capsys, "plan", "--n", 100, "--out", tmp_path / "p.json",
                         "--device-profile", tmp_path / "none.toml")
    assert rc == 2 and "no such file" in err


@pytest.mark.parametrize("argv, msg", [
    (["--n", 4294967396], "n = 4294967396 is more than the"),
    (["--n", 4000, "--e-s", 80, "--a-s", 360], "n = 4000 is more than the 3580 distinct samples"),
    (["--n", 200, "--k", "nan"], "k = nan must be in (0, 1]"),
    (["--n", 200, "--k", 0], "k = 0.0 must be in (0, 1]"),
    (["--n", 200, "--p2", 1000000], "p2 = 1000000 must be in 0..100"),
    (["--n", 200, "--p1", -1], "p1 = -1 must be in 0..100"),
])
def test_plan_cli_bounds_are_one_line_exit_2(capsys, tmp_path, argv, msg):
    rc, out, err = run_cli(capsys, "plan", *argv, "--no-estimate", "--out", tmp_path / "p.json")
    assert rc == 2, err
    assert msg in err and len(err.strip().splitlines()) == 1 and len(err.strip()) <= 300, err
    assert "Traceback" not in err and not (tmp_path / "p.json").exists()


def test_budget_beyond_capacity_is_refused_by_the_library(plan):
    cap = structure_for(PL).n_samples
    with pytest.raises(PF.PlanError, match=f"n = {cap + 1} is more than the {cap} distinct samples"):
        P.make_plan(cap + 1, PL, estimate_material=None)
    assert PF.check_budget(cap, PL) == cap
    with pytest.raises(PF.PlanError, match="more than the"):
        acquire(dataclasses.replace(plan, n=2**32 + 100), D.SimulatedDevice(MATERIAL), "/nonexistent/r.h5")


# --------------------------------------------------------------------------- journal


def _rows(n, step=0):
    rng = np.random.default_rng(n)
    return rng.uniform(0, 80, (n, 4)), rng.uniform(0, 1, (n, 3)), np.zeros(n, np.int64)


def _abandon(j):
    """What a kill leaves: the files let go of without closing the journal (the kernel
    drops the lock; the lock file stays)."""
    j._h5.close()
    os.close(j._fd)
    os.close(j._lock._fd)
    j._lock._fd = None


def test_journal_recovers_from_wal(tmp_path):
    path = tmp_path / "run.h5"
    j = J.Journal.create(path, {"placement": {"e_s": 28}}, fsync=False)
    d, v, f = _rows(5)
    for i in range(5):
        j.append(d[i:i + 1], v[i:i + 1], 0, f[i:i + 1])
    # a kill: the process lets go of its files without closing the journal (HDF5 would
    # otherwise share the still-open file with the resume below). A torn line at the end of
    # the WAL is dropped...
    _abandon(j)
    with open(J.wal_path(path), "ab") as fh:
        fh.write(b'{"i": 5, "s": 0, "f": 0, "d": [1.0, 2')
    r = J.Journal.resume(path, fsync=False)
    assert len(r) == 5 and np.array_equal(r.rows().values, v)
    assert any("torn" in n for n in r.notes)
    r.close()
    # ... rows in the WAL but not in the HDF5 file are recovered ...
    with h5py.File(path, "a") as fh:
        for k in ("directions", "values", "step", "flag"):
            fh["samples"][k].resize(3, axis=0)
    r = J.Journal.resume(path, fsync=False)
    assert len(r) == 5 and np.array_equal(r.rows().directions, d)
    r.close()
    # ... and an HDF5 file that cannot be read is rebuilt from the WAL
    path.write_bytes(b"garbage")
    r = J.Journal.resume(path, fsync=False)
    assert len(r) == 5 and np.array_equal(r.rows().values, v)
    assert any("rebuilt" in n for n in r.notes)
    r.close("complete")
    assert not J.wal_path(path).exists()
    with h5py.File(path) as fh:
        assert fh.attrs["journal_state"] == "complete" and fh["samples/values"].shape == (5, 3)


def test_journal_refuses_overwrite_and_damage(tmp_path):
    path = tmp_path / "run.h5"
    J.Journal.create(path, {}, fsync=False).close()
    with pytest.raises(J.JournalError, match="exists; resume it to continue") as e:
        J.Journal.create(path, {}, fsync=False)
    assert "--" not in str(e.value) and e.value.advice == "resume"  # the CLI words it: --resume
    lines = J.wal_path(path).read_bytes().split(b"\n")
    J.wal_path(path).write_bytes(lines[0] + b"\nnot json\n" + _fake_line(1) + b"\n")
    with pytest.raises(J.JournalError, match="damaged in the middle"):
        J.Journal.resume(path, fsync=False)


def _fake_line(i):
    return json.dumps({"i": i, "s": 0, "f": 0, "d": [0, 0, 0, 0], "v": [0, 0, 0]}).encode()


# --------------------------------------------------------------------------- runner


def _read(path):
    with h5py.File(path) as f:
        g = f["samples"]
        return {k: g[k][...] for k in ("directions", "values", "step", "flag")}


def test_acquire_completes_and_reconstructs(capsys, tmp_path, plan):
    pf = PF.write_plan(plan, tmp_path / "p.json")
    run = tmp_path / "run.h5"
    rc, out, err = run_cli(capsys, "acquire", pf, "--device", f"sim:{MATERIAL}?noise=0.01&seed=2",
                           "--journal", run, "--no-fsync", "--json")
    assert rc == 0, err
    d = json.loads(out)
    assert d["n"] == N and d["complete"] is True
    assert "samples/s" in err and "ETA" in err  # progress on stderr
    r = _read(run)
    st = structure_for(PL)
    ids = st.sample_ids(r["directions"])
    assert len(np.unique(ids)) == N and np.all(ids >= 0)
    assert np.all(np.diff(r["step"]) >= 0)  # batch by batch
    # batch 0 in the plan's order
    assert np.array_equal(r["directions"][:plan.n0], plan.initial_directions)
    assert not J.wal_path(run).exists()
    # the journal is a RUN.h5 that reconstruct reads as it is
    from slicejax.io.runs import read_run
    from slicejax.pipeline import state_from_samples

    rr = read_run(run)
    measured, _ = state_from_samples(st, rr.directions, rr.values)
    assert int(np.asarray(measured).sum()) == N and rr.attrs["placement"]["e_s"] == PL.e_s
    # an existing journal is not overwritten; --resume of a complete one measures nothing
    rc, _, err = run_cli(capsys, "acquire", pf, "--device", f"sim:{MATERIAL}", "--journal", run)
    assert rc == 2 and "exists; pass --resume" in err
    assert f"--journal {run}: exists" in err  # the CLI names its option; the library only the file
    with pytest.raises(J.JournalError, match="exists") as e:
        acquire(plan, D.SimulatedDevice(MATERIAL), run, uri=f"sim:{MATERIAL}")
    assert not str(e.value).startswith("--journal")
    rc, out, err = run_cli(capsys, "acquire", pf, "--device", f"sim:{MATERIAL}?noise=0.01&seed=2",
                           "--journal", run, "--resume", "--json", "--no-fsync")
    d = json.loads(out)
    assert rc == 0 and d["measured_now"] == 0 and d["replayed"] == N
    # another plan's journal is refused
    other = P.make_plan(N + 1, PL, profile=plan.profile, estimate_material=None)
    pf2 = PF.write_plan(other, tmp_path / "p2.json")
    rc, _, err = run_cli(capsys, "acquire", pf2, "--device", f"sim:{MATERIAL}", "--journal", run, "--resume")
    assert rc == 2 and "written for another plan" in err


def test_time_estimate_against_clocked_device(plan, profile, tmp_path):
    """A device keeping time by the profile measures the plan's estimate: exactly for the
    estimate's material (same batches, same order), approximately for another one."""
    dev = D.SimulatedDevice(MATERIAL, profile=profile)
    res = acquire(plan, dev, tmp_path / "a.h5", options=FAST)
    assert res.complete and res.n == N
    # rel 1e-9: the same sums in another order (the device adds move by move)
    assert res.device_clock_s == pytest.approx(plan.estimate["seconds"], rel=1e-9)
    dev2 = D.SimulatedDevice("kurt-yellow-satin", profile=profile)
    res2 = acquire(plan, dev2, tmp_path / "b.h5", options=FAST)
    # another material picks other adaptive samples; exposure and settling (same count)
    # dominate, so the estimate holds closely (measured: 0.2-1 % for Kurt and Ward
    # materials, 5 % for a Lambertian one, whose flat errors make the batches ties)
    assert res2.device_clock_s == pytest.approx(plan.estimate["seconds"], rel=0.03)


class _Interrupting(D.SimulatedDevice):
    """Sends itself SIGINT (Ctrl-C) during the k-th request."""

    def __init__(self, *a, at=0, **kw):
        super().__init__(*a, **kw)
        self.at = at

    def measure(self, directions):
        if self._answered == self.at:
            os.kill(os.getpid(), signal.SIGINT)
        return super().measure(directions)


def test_ctrl_c_stops_after_current_sample(plan, tmp_path):
    run = tmp_path / "run.h5"
    res = acquire(plan, _Interrupting(MATERIAL, at=70), run, options=FAST)
    assert res.interrupted and not res.complete and res.n == 71  # the current one journaled
    with h5py.File(run) as f:  # closed cleanly: a readable RUN.h5
        assert f.attrs["journal_state"] == "stopped" and f["samples/values"].shape == (71, 3)
    res = acquire(plan, D.SimulatedDevice(MATERIAL), run, resume=True, options=FAST)
    assert res.complete and res.replayed == 71 and res.n == N
    ref = acquire(plan, D.SimulatedDevice(MATERIAL), tmp_path / "ref.h5", options=FAST)
    assert ref.complete
    a, b = _read(run), _read(tmp_path / "ref.h5")
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_fault_injection_never_loses_a_journaled_sample(plan, tmp_path):
    """Every fault kind, retries exhausted now and then (clean stops), resumed until done:
    what was journaled stays journaled, unchanged; every good row holds the device's true
    value; the flags account for the invalid readings."""
    run = tmp_path / "run.h5"
    faults = {"timeout": 0.08, "drop": 0.08, "nan": 0.05, "negative": 0.05, "inf": 0.03, "huge": 0.03,
              "status": 0.03}
    injected = dict.fromkeys([*D.FAULT_KINDS, "outage"], 0)
    snapshot = None
    stops = 0
    res = None
    for session in range(40):  # bounded; a session ends complete or on a device failure
        # the first session ends in an outage longer than the retries, the others in
        # random faults of every kind
        dev = D.SimulatedDevice(MATERIAL, faults=faults if session else {}, fault_seed=session,
                                dead_after=30 if session == 0 else None)
        # max_invalid=1: this test is about losing nothing; the invalid-share stop has its own
        res = acquire(plan, dev, run, resume=session > 0, options=AcquireOptions(
            retries=1, backoff_s=0.0005, fsync=False, progress_interval_s=1e9, max_invalid=1.0))
        for k, c in dev.stats()["faults_injected"].items():
            injected[k] += c
        rows = _read(run)
        if snapshot is not None:  # nothing journaled before was lost or changed
            n0 = len(snapshot["step"])
            assert all(np.array_equal(rows[k][:n0], snapshot[k], equal_nan=True) for k in rows)
        snapshot = rows
        if res.complete:
            break
        stops += 1
        assert res.stopped.startswith("device failed")
    assert res.complete and len(snapshot["step"]) == N
    assert stops >= 1 and all(injected[k] > 0 for k in injected), injected
    st = structure_for(PL)
    ids = st.sample_ids(snapshot["directions"])
    assert len(np.unique(ids)) == N  # no sample measured twice, none left out
    clean = D.SimulatedDevice(MATERIAL)
    clean.open()
    good = snapshot["flag"] != J.FLAG_INVALID
    assert np.array_equal(snapshot["values"][good], clean.clean_values(snapshot["directions"][good]))
    assert np.all(np.isfinite(snapshot["values"])) and np.all(snapshot["values"] >= 0)
    assert np.all(snapshot["values"] <= np.finfo(np.float32).max)  # 'huge' never reached the sampler
    n_flagged = int(np.sum(snapshot["flag"] != J.FLAG_OK))
    assert 0 < n_flagged <= sum(injected[k] for k in ("nan", "negative", "inf", "huge", "status"))


# --------------------------------------------------------------------------- bad input to acquire


def _one_line(rc, err, code=2):
    assert rc == code, err
    line = err.strip()
    assert len(line.splitlines()) == 1 and len(line) <= 300 and "Traceback" not in line, err
    return line


@pytest.mark.parametrize("opt, msg", [
    (["--backoff", "nan"], "--backoff nan: must be a finite number"),
    (["--backoff", "inf"], "--backoff inf: must be a finite number"),
    (["--backoff", "-1"], "--backoff -1.0: must be a finite number"),
    (["--retries", "-1"], "--retries -1: must be an integer in 0..1000"),
    (["--retries", "100000000"], "--retries 100000000: must be an integer in 0..1000"),
    (["--request-size", "0"], "--request-size 0: must be an integer in 1..100000"),
    (["--progress-interval", "nan"], "--progress-interval nan: must be a finite"),
    (["--progress-interval", "-5"], "--progress-interval -5.0: must be a finite"),
    (["--max-invalid", "nan"], "--max-invalid nan: must be a share in [0, 1]"),
    (["--max-invalid", "1.5"], "--max-invalid 1.5: must be a share in [0, 1]"),
])
def test_bad_acquire_options_are_one_line_exit_2(capsys, tmp_path, plan, opt, msg):
    pf = PF.write_plan(plan, tmp_path / "p.json")
    rc, _, err = run_cli(capsys, "acquire", pf, "--device", "tcp://127.0.0.1:9", "--journal",
                         tmp_path / "r.h5", *opt)
    assert msg in _one_line(rc, err)
    assert sorted(os.listdir(tmp_path)) == ["p.json"]


def test_library_errors_name_fields_the_cli_names_options(plan):
    """The library's messages name no command-line option; the error carries the advice and
    its facts, which the CLI words with its flags (the test above)."""
    from slicejax.cli.acquire import worded
    from slicejax.runner.acquire import AcquireError

    with pytest.raises(AcquireError) as e:
        AcquireOptions(retries=-1).check()
    assert str(e.value) == "retries -1: must be an integer in 0..1000" and e.value.advice == "option"
    assert worded(str(e.value), e.value.advice, e.value.facts) == "--retries -1: must be an integer in 0..1000"
    with pytest.raises(AcquireError, match=r"^backoff_max_s -1: ") as e:  # no option sets it
        AcquireOptions(backoff_max_s=-1).check()
    assert worded(str(e.value), e.value.advice, e.value.facts) == str(e.value)
    cap = int(structure_for(PL).n_samples)
    with pytest.raises(PF.PlanError) as e:
        PF.check_budget(cap + 1, PL)
    assert "--" not in str(e.value) and str(e.value).endswith("(smaller e_s / a_s)")
    inner = e.value.within("plan.json: ")
    assert str(inner).startswith("plan.json: n = ")
    assert worded(str(inner), inner.advice, inner.facts) == str(inner).replace("e_s / a_s)", "--e-s / --a-s)")


def test_bad_journal_paths_fail_before_any_device_io(capsys, tmp_path, plan):
    """A journal path that is a folder, or in a missing or read-only folder: one line, exit
    2, nothing written. The device is a closed port: opening it would retry and exit 1."""
    pf = PF.write_plan(plan, tmp_path / "p.json")
    (tmp_path / "dir.h5").mkdir()
    cases = [(tmp_path / "dir.h5", "is a folder"), (tmp_path / "none" / "r.h5", "does not exist")]
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        cases.append((ro / "r.h5", "is not writable"))
    for journal, msg in cases:
        for extra in ([], ["--resume"]):
            rc, _, err = run_cli(capsys, "acquire", pf, "--device", "tcp://127.0.0.1:9", "--journal", journal,
                                 "--retries", "0", *extra)
            assert msg in _one_line(rc, err), err
    assert not (tmp_path / "none").exists() and os.listdir(tmp_path / "dir.h5") == []


def test_resume_on_a_simulate_result_is_refused_untouched(capsys, tmp_path, plan):
    run = tmp_path / "sim.h5"
    rc, _, err = run_cli(capsys, "simulate", "--material", MATERIAL, "--n", N, "--e-s", 28, "--a-s", 180,
                         "--no-mre", "--out", run)
    assert rc == 0, err
    before = run.read_bytes()
    pf = PF.write_plan(plan, tmp_path / "p.json")
    rc, _, err = run_cli(capsys, "acquire", pf, "--device", f"sim:{MATERIAL}", "--journal", run, "--resume")
    assert "sim.h5 is a simulate result, not an acquisition journal" in _one_line(rc, err)
    assert run.read_bytes() == before and sorted(os.listdir(tmp_path)) == ["p.json", "sim.h5"]


# --------------------------------------------------------------------------- one process per journal


def test_lock_refuses_a_second_user_and_names_the_holder(tmp_path):
    path = tmp_path / "run.h5"
    j = J.Journal.create(path, {"placement": {}}, fsync=False)
    holder = json.loads(J.lock_path(path).read_text())
    assert holder["pid"] == os.getpid() and holder["host"] == socket.gethostname()
    for attempt in (lambda: J.Journal.resume(path, fsync=False), lambda: J.Journal.create(path, {}),
                    lambda: J.JournalLock(path)):
        with pytest.raises(J.JournalError, match=f"in use by another acquisition \\(pid {os.getpid()} on "):
            attempt()
    j.append(*_rows(1)[:2], 0, [0])
    j.close()
    assert not J.lock_path(path).exists()  # released and removed
    r = J.Journal.resume(path, fsync=False)  # free again
    assert len(r) == 1
    r.close()


def test_a_symlink_to_a_journal_in_use_is_refused(capsys, tmp_path, plan):
    """The lock is named after the real file: a second acquire through a symlink is refused."""
    (tmp_path / "real").mkdir()
    path = tmp_path / "real" / "run.h5"
    link = tmp_path / "link.h5"
    link.symlink_to(path)
    assert J.lock_path(link) == J.lock_path(path) and J.wal_path(link) == J.wal_path(path)
    pf = PF.write_plan(plan, tmp_path / "p.json")
    with J.JournalLock(path):  # an acquisition holding the journal (not created yet)
        rc, _, err = run_cli(capsys, "acquire", pf, "--device", f"sim:{MATERIAL}", "--journal", link,
                             "--resume", "--no-fsync")
        assert "in use by another acquisition" in _one_line(rc, err)
        assert not path.exists() and sorted(os.listdir(tmp_path / "real")) == ["run.h5.lock"]
    j = J.Journal.create(path, {}, fsync=False)
    with pytest.raises(J.JournalError, match="in use by another acquisition"):
        J.Journal.resume(link, fsync=False)
    j.append(*_rows(2)[:2], 0, [0, 0])
    j.close()
    r = J.Journal.resume(link, fsync=False)  # through the link: the journal's own WAL, not a new one
    assert len(r) == 2 and not r.notes
    r.close()
    assert link.is_symlink() and sorted(os.listdir(tmp_path)) == ["link.h5", "p.json", "real"]


def test_a_stale_lock_file_of_a_killed_process_does_not_block(tmp_path):
    path = tmp_path / "run.h5"
    j = J.Journal.create(path, {}, fsync=False)
    _abandon(j)  # the lock file stays, its flock is gone
    assert J.lock_path(path).exists()
    r = J.Journal.resume(path, fsync=False)
    assert json.loads(J.lock_path(path).read_text())["pid"] == os.getpid()
    r.close()


def test_an_hdf5_file_in_use_is_refused_never_rebuilt(tmp_path):
    """Another program holding the HDF5 file (HDF5's own flock): resume refuses in one line
    and leaves both files as they were; a genuinely corrupt file is still rebuilt."""
    path = tmp_path / "run.h5"
    j = J.Journal.create(path, {}, fsync=False)
    d, v, f = _rows(3)
    j.append(d, v, 0, f)
    j.close()
    before = (path.read_bytes(), J.wal_path(path).read_bytes())
    fd = os.open(path, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(J.JournalError, match="cannot open it .*another program using it"):
            J.Journal.resume(path, fsync=False)
    finally:
        os.close(fd)
    assert (path.read_bytes(), J.wal_path(path).read_bytes()) == before
    assert not J.lock_path(path).exists()
    path.write_bytes(path.read_bytes()[:100])  # truncated: corrupt, rebuilt from the WAL
    r = J.Journal.resume(path, fsync=False)
    assert len(r) == 3 and np.array_equal(r.rows().values, v) and any("rebuilt" in n for n in r.notes)
    r.close()


# --------------------------------------------------------------------------- torn last line


def test_torn_last_wal_line_with_the_row_in_hdf5_is_recovered(tmp_path):
    path = tmp_path / "run.h5"
    j = J.Journal.create(path, {"placement": {}}, fsync=False)
    d, v, f = _rows(5)
    for i in range(5):
        j.append(d[i:i + 1], v[i:i + 1], 0, f[i:i + 1])
    _abandon(j)
    wal = J.wal_path(path)
    full = wal.read_bytes()
    last = full[:-1].rfind(b"\n") + 1
    wal.write_bytes(full[:last + 20])  # the last line torn; the HDF5 file has that row
    r = J.Journal.resume(path, fsync=False)
    assert len(r) == 5 and np.array_equal(r.rows().values, v) and np.array_equal(r.rows().directions, d)
    assert any("recovered 1 samples from run.h5 into the write-ahead log" in n for n in r.notes), r.notes
    assert wal.read_bytes() == full  # the WAL line is back, byte for byte
    r.close()
    # rows of the HDF5 file that disagree with the WAL are still refused
    with h5py.File(path, "a") as fh:
        fh["samples/values"][2] = [9.0, 9.0, 9.0]
    with pytest.raises(J.JournalError, match="disagree"):
        J.Journal.resume(path, fsync=False)


# --------------------------------------------------------------------------- faults


def test_faults_are_keyed_by_sample_and_attempt():
    pairs = P.initial_order(PL, load_profile()).directions[:40]

    def pattern(dev, order):
        dev.open()
        out = {}
        for _ in range(3):  # attempts 0, 1, 2 of every sample
            for i in order:
                out.setdefault(i, []).append(bool(np.isnan(dev.measure(pairs[i:i + 1]).values).any()))
        return out

    a = pattern(D.SimulatedDevice(MATERIAL, faults={"nan": 0.5}, fault_seed=4), range(40))
    b = pattern(D.SimulatedDevice(MATERIAL, faults={"nan": 0.5}, fault_seed=4), range(39, -1, -1))
    assert a == b  # the same sample's attempt draws the same, whatever came before
    # retries of a sample draw independently: some fail then pass, some pass then fail
    assert any(x[0] and not x[1] for x in a.values()) and any(x[1] and not x[0] for x in a.values())
    c = pattern(D.SimulatedDevice(MATERIAL, faults={"nan": 0.5}), range(40))
    d = pattern(D.SimulatedDevice(MATERIAL, faults={"nan": 0.5}), range(40))
    assert c != d != a  # without a seed, every instance (process) draws its own


def test_timeouts_of_one_in_two_eventually_finish(plan, tmp_path):
    """faults=timeout:0.5 with three retries stops once in 16 samples; each resume draws new
    faults, so the run ends, with every sample's value untouched by the faults."""
    run = tmp_path / "run.h5"
    res, sessions = None, 0
    for sessions in range(1, 101):  # bounded; expected about 14 sessions
        res = acquire(plan, D.SimulatedDevice(MATERIAL, faults={"timeout": 0.5}), run, resume=sessions > 1,
                      options=AcquireOptions(retries=3, backoff_s=0.0, fsync=False, progress_interval_s=1e9),
                      log=lambda m: None)
        if res.complete:
            break
    assert res.complete and res.n == N and sessions > 1
    ref = acquire(plan, D.SimulatedDevice(MATERIAL), tmp_path / "ref.h5", options=FAST, log=lambda m: None)
    a, b = _read(run), _read(tmp_path / "ref.h5")
    assert ref.complete and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("kind", ["nan", "inf", "huge", "status", "negative"])
def test_a_device_of_invalid_readings_stops_with_exit_1(capsys, tmp_path, plan, kind):
    pf = PF.write_plan(plan, tmp_path / "p.json")
    run = tmp_path / "run.h5"
    argv = ["acquire", pf, "--device", f"sim:{MATERIAL}?faults={kind}:1.0", "--journal", run, "--no-fsync",
            "--json", "--progress-interval", "1000"]
    rc, out, err = run_cli(capsys, *argv)
    d = json.loads(out)
    assert rc == 1 and not d["complete"], err
    assert "50 of 50 this session's readings are invalid" in d["stopped"] and "--max-invalid" in err
    with h5py.File(run) as f:
        assert f.attrs["journal_state"] == "stopped" and "invalid" in f.attrs["stop_reason"]
        vals, flag = f["samples/values"][...], f["samples/flag"][...]
    assert len(flag) == INVALID_CHECK_AFTER == 50
    assert np.all(flag == J.FLAG_INVALID) and np.all(np.isfinite(vals)) and np.all(vals >= 0)
    assert np.all(vals <= np.finfo(np.float32).max)
    # a resume on a good device continues, keeping the journaled rows; at the end the whole
    # journal is judged (50 of 200 invalid), so it completes once the user accepts that share
    good = ["acquire", pf, "--device", f"sim:{MATERIAL}", "--journal", run, "--no-fsync", "--json", "--resume",
            "--progress-interval", "1000"]
    rc, out, err = run_cli(capsys, *good)
    d = json.loads(out)
    assert rc == 1 and d["n"] == N and d["measured_now"] == N - 50, err
    assert d["stopped"].startswith("50 of 200 journaled readings are invalid (25.0 %")
    rc, out, err = run_cli(capsys, *good, "--max-invalid", "0.25")
    d = json.loads(out)
    assert rc == 0 and d["complete"] and d["n"] == N and d["replayed"] == N and d["measured_now"] == 0, err
    r = _read(run)
    assert np.array_equal(r["values"][:50], vals) and int(np.sum(r["flag"] == J.FLAG_INVALID)) == 50


class _OneBadSample(D.SimulatedDevice):
    """Invalid twice on the third sample only (its reading and its re-measurement)."""

    def measure(self, directions):
        r = super().measure(directions)
        if self._answered in (3, 4):
            return D.Reading(np.full_like(r.values, np.nan), r.status)
        return r


def test_one_unlucky_reading_early_does_not_stop_a_good_device(plan, tmp_path):
    """1 invalid among the first 50 readings is 2 %, but not clearly above 1 %: the run goes
    on, and the journal (1 of 200, 0.5 %) is complete."""
    res = acquire(plan, _OneBadSample(MATERIAL), tmp_path / "r.h5", options=FAST, log=lambda m: None)
    assert res.complete and res.n == N and res.still_invalid == 1, res.stopped
    assert int(np.sum(_read(tmp_path / "r.h5")["flag"] == J.FLAG_INVALID)) == 1


def test_invalid_share_is_judged_at_the_end_too(tmp_path):
    """Under INVALID_CHECK_AFTER rows nothing is judged until the end: a short journal of
    invalid rows is not reported complete."""
    small = P.make_plan(40, Placement(40.0, 360.0), estimate_material=None)
    assert small.n < INVALID_CHECK_AFTER
    res = acquire(small, D.SimulatedDevice(MATERIAL, faults={"nan": 1.0}), tmp_path / "r.h5", options=FAST,
                  log=lambda m: None)
    assert not res.complete and res.stopped.startswith(f"{res.n} of {res.n} journaled readings are invalid")
    with h5py.File(tmp_path / "r.h5") as f:
        assert f.attrs["journal_state"] == "stopped"


def test_exhaustion_names_invalid_readings_not_the_placement(plan, tmp_path):
    logs = []
    res = acquire(plan, D.SimulatedDevice(MATERIAL, faults={"huge": 1.0}), tmp_path / "r.h5",
                  options=dataclasses.replace(FAST, max_invalid=1.0), log=logs.append)
    r = _read(tmp_path / "r.h5")
    assert np.all(r["values"] == 0) and np.all(r["flag"] == J.FLAG_INVALID)  # never inf in the sampler
    if res.exhausted:
        assert "invalid" in res.exhausted_reason and "placement" not in res.exhausted_reason
    else:
        assert res.complete and res.n == N


# --------------------------------------------------------------------------- identity on resume


def test_resume_with_another_device_is_refused_or_recorded(capsys, tmp_path, plan):
    pf = PF.write_plan(plan, tmp_path / "p.json")
    run = tmp_path / "run.h5"
    first = f"sim:{MATERIAL}?noise=0.01&seed=2&latency=0"
    ctl = _Interrupting(MATERIAL, noise=0.01, seed=2, at=80)  # a stopped journal to resume
    res = acquire(plan, ctl, run, uri=first, options=FAST, log=lambda m: None)
    assert res.interrupted and res.n == 81
    with h5py.File(run) as f:
        info = json.loads(f.attrs["device_info"])
    assert info["material"] == MATERIAL and info["seed"] == 2 and info["noise"] == 0.01
    before = _read(run)
    base = ["acquire", pf, "--journal", run, "--resume", "--no-fsync", "--json", "--progress-interval", "1000"]
    # another material: refused before any device I/O
    rc, _, err = run_cli(capsys, *base, "--device", "sim:kurt-wood")
    assert "was measured with --device sim:kurt-red-velvet" in _one_line(rc, err)
    assert "--allow-device-change" in err
    # the same device name describing itself otherwise (another noise seed): refused at open
    rc, _, err = run_cli(capsys, *base, "--device", f"sim:{MATERIAL}?noise=0.01&seed=3")
    assert "the device describes itself otherwise than the journal's (seed 2 -> 3)" in _one_line(rc, err)
    # session parameters (faults, latency) are not another device
    after = _read(run)
    assert all(np.array_equal(before[k], after[k]) for k in before)
    with h5py.File(run) as f:
        assert "device_changes" not in f.attrs and f.attrs["journal_state"] == "stopped"
    # with the flag: accepted, and the change recorded with the row where it began
    rc, out, err = run_cli(capsys, *base, "--device", "sim:kurt-wood", "--allow-device-change")
    d = json.loads(out)
    assert rc == 0 and d["complete"] and d["device_changed"], err
    with h5py.File(run) as f:
        ch = json.loads(f.attrs["device_changes"])
        assert f.attrs["device"] == first
    assert len(ch) == 1 and ch[0]["row"] == 81 and ch[0]["device"] == "sim:kurt-wood"
    assert ch[0]["info"]["material"] == "kurt-wood"
    # and the new device is now the one a further resume is compared with
    rc, _, err = run_cli(capsys, *base, "--device", f"sim:{MATERIAL}?noise=0.01&seed=2")
    assert "was measured with --device sim:kurt-wood" in _one_line(rc, err)


def _snapshot(folder):
    """Every file of the folder and its bytes' hash (a refusal must change neither)."""
    import hashlib

    return {n: hashlib.sha256((folder / n).read_bytes()).hexdigest() for n in sorted(os.listdir(folder))}


def test_refused_resumes_leave_the_journal_untouched(capsys, tmp_path, plan):
    """Another plan, another device (URI or self-description), or invalid rows: refused in one
    line on a read-only look, before anything is written (no .wal, same bytes)."""
    pf = PF.write_plan(plan, tmp_path / "p.json")
    other = PF.write_plan(P.make_plan(N + 1, PL, profile=plan.profile, estimate_material=None), tmp_path / "p2.json")
    uri = f"sim:{MATERIAL}?noise=0.01&seed=2"
    done, stopped = tmp_path / "done.h5", tmp_path / "stopped.h5"
    assert acquire(plan, D.SimulatedDevice(MATERIAL, noise=0.01, seed=2), done, uri=uri, options=FAST,
                   log=lambda m: None).complete
    assert acquire(plan, _Interrupting(MATERIAL, noise=0.01, seed=2, at=80), stopped, uri=uri, options=FAST,
                   log=lambda m: None).interrupted
    opts = ["--resume", "--no-fsync", "--progress-interval", "1000"]
    cases = [(pf2, run, dev, msg) for run in (done, stopped) for pf2, dev, msg in (
        (other, uri, "was written for another plan"),
        (pf, "sim:kurt-wood", "was measured with --device sim:kurt-red-velvet"))]
    cases.append((pf, stopped, f"sim:{MATERIAL}?noise=0.01&seed=3", "describes itself otherwise"))
    for pf2, run, dev, msg in cases:
        before = _snapshot(tmp_path)
        rc, _, err = run_cli(capsys, "acquire", pf2, "--device", dev, "--journal", run, *opts)
        assert msg in _one_line(rc, err), (run, dev)
        assert _snapshot(tmp_path) == before, (run, dev, msg)
    with h5py.File(done) as f:
        assert f.attrs["journal_state"] == "complete" and not J.wal_path(done).exists()
    # rows acquire never journals, in a completed journal (row 57, flag 0)
    edits = [("values", [np.nan, 0.1, 0.1], "row 57 has value [NaN, 0.1, 0.1]"),
             ("values", [-1.0, 0.1, 0.1], "row 57 has value [-1.0, 0.1, 0.1]"),
             ("values", [np.inf, 0.1, 0.1], "row 57 has value [Infinity, 0.1, 0.1]"),
             ("values", [1e39, 0.1, 0.1], "row 57 has value [1e+39, 0.1, 0.1]"),
             ("flag", 5, "row 57 has flag 5"), ("step", -1, "row 57 has step -1"),
             ("journal_state", "paused", "journal_state 'paused' is not running, stopped or complete")]
    good = done.read_bytes()
    for key, val, msg in edits:
        done.write_bytes(good)
        with h5py.File(done, "a") as f:
            if key == "journal_state":
                f.attrs[key] = val
            else:
                f["samples"][key][57] = val
        before = _snapshot(tmp_path)
        rc, _, err = run_cli(capsys, "acquire", pf, "--device", uri, "--journal", done, *opts)
        line = _one_line(rc, err)
        assert msg in line and "done.h5" in line and "unchanged" in line, (key, val, line)
        assert _snapshot(tmp_path) == before, (key, val)
        with pytest.raises(J.JournalError, match="unchanged"):
            J.Journal.resume(done, fsync=False)
        assert _snapshot(tmp_path) == before, (key, val)
    # the untouched journals still resume
    done.write_bytes(good)
    rc, out, err = run_cli(capsys, "acquire", pf, "--device", uri, "--journal", done, *opts, "--json")
    assert rc == 0 and json.loads(out)["replayed"] == N, err
    rc, out, err = run_cli(capsys, "acquire", pf, "--device", uri, "--journal", stopped, *opts, "--json")
    d = json.loads(out)
    assert rc == 0 and d["complete"] and d["replayed"] == 81, err


# --------------------------------------------------------------------------- value transform


def test_plan_with_transform_acquires_as_simulate_decides(capsys, tmp_path, profile):
    """A plan's transform drives the hardware runner's decisions with the offset of the first
    batch: on a noise-free device the journal holds the samples `simulate` chooses, and
    `reconstruct` on it uses the same transform."""
    from slicejax import pipeline
    from slicejax.io.runs import read_run
    from slicejax.io.sources import resolve
    from slicejax.transform import TransformSpec

    spec = TransformSpec("log", 1e-4)
    pf = tmp_path / "p.json"
    rc, out, err = run_cli(capsys, "plan", "--n", N, "--e-s", PL.e_s, "--a-s", PL.a_s, "--no-estimate",
                           "--transform", "log", "--transform-rel", "1e-4", "--out", pf, "--json")
    assert rc == 0, err
    assert json.loads(out)["transform"] == spec.to_dict()
    plan = PF.read_plan(pf)
    assert plan.transform == spec
    assert plan.fingerprint() != dataclasses.replace(plan, transform=TransformSpec()).fingerprint()
    run = tmp_path / "run.h5"
    rc, _, err = run_cli(capsys, "acquire", pf, "--device", f"sim:{MATERIAL}", "--journal", run, "--no-fsync")
    assert rc == 0, err
    rr = read_run(run)
    st = structure_for(PL)
    got = st.sample_ids(rr.directions)
    state = pipeline.simulate(resolve(MATERIAL).brdf, N, PL, transform=spec)
    want = np.flatnonzero(np.asarray(state.measured))
    np.testing.assert_array_equal(np.sort(got), want)
    np.testing.assert_array_equal(rr.step, np.asarray(state.step_of)[got])
    assert rr.attrs["transform"]["kind"] == "log"
    np.testing.assert_allclose(rr.attrs["transform"]["offset"], np.asarray(state.offset), rtol=1e-6)
    # untransformed, the same device gives another acquisition
    plain = pipeline.simulate(resolve(MATERIAL).brdf, N, PL)
    assert (np.asarray(plain.measured) != np.asarray(state.measured)).any()
    out_h5 = tmp_path / "brdf.h5"
    rc, out, err = run_cli(capsys, "reconstruct", run, "--out", out_h5, "--theta-step", "10", "--phi-step", "30",
                           "--json")
    assert rc == 0, err
    rec = json.loads(out)["transform"]
    assert rec["kind"] == "log" and rec["rel"] == 1e-4
    np.testing.assert_allclose(rec["offset"], np.asarray(state.offset), rtol=1e-6)


def test_plan_transform_is_checked(tmp_path, plan):
    pf = PF.write_plan(plan, tmp_path / "p.json")
    d = json.loads(pf.read_text())
    assert d["transform"]["kind"] == "none"
    for bad, msg in (({"kind": "sqrt", "rel": 1e-4}, "'sqrt'"), ({"kind": "log", "rel": -1}, "rel"),
                     ({"kind": "log"}, "not a table"),
                     ("log", "not a table"), ({"kind": "log", "rel": True}, "not a table"),
                     ({"kind": "log", "d": 1}, "not a table")):
        d["transform"] = bad
        pf.write_text(json.dumps(d))
        with pytest.raises(PF.PlanError, match=msg):
            PF.read_plan(pf)
    del d["transform"]  # a plan from before transforms: the untransformed method, same fingerprint
    pf.write_text(json.dumps(d))
    old = PF.read_plan(pf)
    assert old.transform.kind == "none" and old.fingerprint() == plan.fingerprint()
