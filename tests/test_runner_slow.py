"""The reliability checks at full size (slow: minutes): n = 8911 on the paper's placement
(e_s = 14, a_s = 36), every fault kind, outages that exhaust the retries, and SIGKILLs at
random points, the journal must lose nothing (prints the tally); and a kill campaign of 24
random SIGKILLs of `slicejax acquire` on a faulty device, whose final journal must equal an
uninterrupted run's bit for bit (faults keyed by sample and attempt make that possible).

    pytest -m slow tests/test_runner_slow.py -s
"""

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from slicejax.io import journal as J
from slicejax.io import plan_file as PF
from slicejax.pipeline import structure_for
from slicejax.runner import devices as D
from slicejax.runner import plan as P
from slicejax.slices import Placement

KILLS = 24

N = 8911
MATERIAL = "kurt-brushed-aluminium"
FAULTS = "timeout:0.01,drop:0.01,nan:0.01,negative:0.01,inf:0.005,huge:0.005,status:0.01"
WAIT_S = 1800


_CHECK = """
import json, sys, h5py, numpy as np
from slicejax.runner import devices as D
with h5py.File(sys.argv[1]) as f:
    d, v, fl = f["samples/directions"][...], f["samples/values"][...], f["samples/flag"][...]
dev = D.SimulatedDevice(sys.argv[2], noise=0.01, seed=1)
dev.open()
good = fl != 2
t = np.concatenate([dev.measure(x[None]).values for x in d[good]])
print(json.dumps({"mismatch": int(np.sum(np.any(t != v[good], axis=1)))}))
"""


def _env():
    env = dict(os.environ)
    env.pop("JAX_ENABLE_X64", None)
    return env


def _journal_rows(path):
    """What is journaled: the WAL while it exists (it is ahead of the HDF5 file after a
    kill), else the HDF5 file."""
    if J.wal_path(path).exists():
        return J._read_wal(J.wal_path(path))[1]
    with h5py.File(path) as f:
        g = f["samples"]
        return J.JournalRows(g["directions"][...], g["values"][...], g["step"][...].astype(np.int64),
                             g["flag"][...].astype(np.int64))


@pytest.mark.slow
def test_n8911_faults_outages_and_kills_lose_nothing(tmp_path):
    plan = P.make_plan(N, Placement(14.0, 36.0), estimate_material=None)
    pf = PF.write_plan(plan, tmp_path / "plan.json")
    run = tmp_path / "run.h5"
    rng = np.random.default_rng(8911)
    # sessions: outages (dead_after) and kills mixed with random faults; the last runs clean
    schedule = [("outage", 1500), ("kill", 2500), ("outage", 1200), ("kill", 5200), ("kill", 5300),
                ("outage", 1000), ("kill", 8000), ("run", None)]
    tally = {"sessions": 0, "kills": 0, "stops": 0, "lost": 0, "changed": 0,
             "faults_injected": dict.fromkeys([*D.FAULT_KINDS, "outage"], 0), "device_errors": {},
             "retries": 0, "remeasured": 0, "still_invalid": 0}
    snap = None
    t0 = time.monotonic()
    for k, (kind, arg) in enumerate(schedule):
        uri = f"sim:{MATERIAL}?noise=0.01&seed=1&faults={FAULTS}&fault_seed={k}"
        if kind == "outage":
            uri += f"&dead_after={arg}"
        cmd = [sys.executable, "-m", "slicejax", "acquire", str(pf), "--device", uri, "--journal", str(run),
               "--resume", "--no-fsync", "--retries", "3", "--backoff", "0.001", "--progress-interval", "60",
               "--json"]
        proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        tally["sessions"] += 1
        if kind == "kill":
            deadline = time.monotonic() + WAIT_S
            while proc.poll() is None and time.monotonic() < deadline:
                try:
                    rows = J.wal_path(run).read_bytes().count(b"\n") - 1
                except FileNotFoundError:
                    rows = 0
                if rows >= arg:
                    time.sleep(rng.uniform(0, 0.02))
                    proc.send_signal(signal.SIGKILL)
                    tally["kills"] += 1
                    break
                time.sleep(0.005)
            proc.communicate(timeout=60)
        else:
            out, _ = proc.communicate(timeout=WAIT_S)
            res = json.loads(out)
            for name, c in res["device_stats"].get("faults_injected", {}).items():
                tally["faults_injected"][name] += c
            for name, c in res["device_errors"].items():
                tally["device_errors"][name] = tally["device_errors"].get(name, 0) + c
            tally["retries"] += res["retries"]
            tally["stops"] += int(not res["complete"])
        rows = _journal_rows(run)
        if snap is not None:
            n0 = len(snap)
            tally["lost"] += max(0, n0 - len(rows))
            m = min(n0, len(rows))
            same = (np.all(rows.directions[:m] == snap.directions[:m], axis=1)
                    & np.all(rows.values[:m] == snap.values[:m], axis=1)
                    & (rows.step[:m] == snap.step[:m]) & (rows.flag[:m] == snap.flag[:m]))
            tally["changed"] += int(np.sum(~same))
        snap = rows
    final = _journal_rows(run)
    tally["samples"] = len(final)
    tally["remeasured"] = int(np.sum(final.flag == J.FLAG_REMEASURED))
    tally["still_invalid"] = int(np.sum(final.flag == J.FLAG_INVALID))
    tally["minutes"] = (time.monotonic() - t0) / 60
    ids = structure_for(plan.placement).sample_ids(final.directions)
    tally["distinct"] = int(len(np.unique(ids)))
    # good rows hold the device's value for that sample (noise is a function of the sample),
    # checked bit for bit in a process of the acquiring processes' precision (no x64)
    check = subprocess.run([sys.executable, "-c", _CHECK, str(run), MATERIAL], env=_env(),
                           capture_output=True, text=True, timeout=WAIT_S)
    assert check.returncode == 0, check.stderr
    tally["good_rows_wrong"] = json.loads(check.stdout)["mismatch"]
    print("\nTALLY " + json.dumps(tally))
    assert not J.wal_path(run).exists()  # completed
    assert tally["samples"] == N and tally["distinct"] == N
    assert tally["lost"] == 0 and tally["changed"] == 0 and tally["good_rows_wrong"] == 0
    assert all(v > 0 for v in tally["faults_injected"].values())


def _wal_count(path) -> int:
    try:
        return max(J.wal_path(path).read_bytes().count(b"\n") - 1, 0)
    except FileNotFoundError:
        return 0


def _rows_of(path):
    with h5py.File(path) as f:
        g = f["samples"]
        return {k: g[k][...] for k in ("directions", "values", "step", "flag")}


@pytest.mark.slow
def test_kill_campaign_resume_is_identical_to_an_uninterrupted_run(tmp_path):
    """KILLS kill -9 of `slicejax acquire` at random moments (a request in flight, a journal
    write, start-up), each followed by --resume, on a noisy device with NaN, status and
    timeout faults keyed by (sample, attempt): the final journal equals an uninterrupted
    run's in every row, value and flag."""
    n = 400
    plan = P.make_plan(n, Placement(28.0, 180.0), estimate_material=None)
    pf = PF.write_plan(plan, tmp_path / "plan.json")
    dev = "sim:kurt-red-velvet?noise=0.02&seed=11&faults=nan:0.03,status:0.02,timeout:0.03&fault_seed=5"

    def cmd(run, uri, *extra):
        return [sys.executable, "-m", "slicejax", "acquire", str(pf), "--device", uri, "--journal", str(run),
                "--no-fsync", "--backoff", "0.001", "--progress-interval", "1000", *extra]

    ref = tmp_path / "ref.h5"
    p = subprocess.run(cmd(ref, dev, "--json"), env=_env(), capture_output=True, text=True, timeout=WAIT_S)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["flags_total"]["remeasured"] > 0  # the faults did happen
    run = tmp_path / "run.h5"
    rng = np.random.default_rng(2015)
    targets = np.sort(rng.choice(np.arange(1, n - 1), KILLS, replace=False))
    kills, killed_at = 0, []
    for target in targets:
        proc = subprocess.Popen(cmd(run, dev + "&latency=0.005", "--resume"), env=_env(),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + WAIT_S
        while _wal_count(run) < target and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.002)
        time.sleep(rng.uniform(0, 0.01))  # land anywhere in a request or a journal write
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.wait(timeout=60)
        killed_at.append(_wal_count(run))
    final = subprocess.run(cmd(run, dev, "--resume", "--json"), env=_env(), capture_output=True, text=True,
                           timeout=WAIT_S)
    assert final.returncode == 0, final.stderr
    out = json.loads(final.stdout)
    assert out["complete"] and out["n"] == n and out["resumed"]
    print(f"\nKILLS {kills} at journal rows {killed_at}")
    assert kills >= 20 and len(set(killed_at)) > 10
    a, b = _rows_of(run), _rows_of(ref)
    for k in a:
        assert np.array_equal(a[k], b[k]), (k, killed_at)
    assert not J.wal_path(run).exists() and not J.lock_path(run).exists()
