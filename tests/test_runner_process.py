"""The runner as separate processes: SIGKILL at random points + resume, and the TCP path
against the device emulator. Network traffic goes to 127.0.0.1 only; every wait is bounded.
"""

import json
import os
import select
import signal
import subprocess
import sys
import threading
import time

import h5py
import numpy as np
import pytest

from slicejax.io import journal as J
from slicejax.io import plan_file as PF
from slicejax.io.device_profile import default_profile_path
from slicejax.runner import devices as D
from slicejax.runner import plan as P
from slicejax.runner.acquire import AcquireOptions, acquire
from slicejax.runner.emulator import Emulator
from slicejax.slices import Placement

PL = Placement(28.0, 180.0)
N = 200
MATERIAL = "kurt-red-velvet"
NOISE = "noise=0.02&seed=11"
WAIT_S = 180  # longest any single process may take (a loaded machine)
PROFILE = default_profile_path()


@pytest.fixture(scope="module")
def plan_file(tmp_path_factory):
    p = P.make_plan(N, PL, estimate_material=None)
    return PF.write_plan(p, tmp_path_factory.mktemp("plan") / "plan.json")


def _env():
    env = dict(os.environ)
    env.pop("JAX_ENABLE_X64", None)  # every process runs the sampler in the same precision
    return env


def _acquire_cmd(plan_file, uri, journal, *extra):
    return [sys.executable, "-m", "slicejax", "acquire", str(plan_file), "--device", uri,
            "--journal", str(journal), "--no-fsync", "--progress-interval", "1000", *extra]


def _read(path):
    with h5py.File(path) as f:
        g = f["samples"]
        return {k: g[k][...] for k in ("directions", "values", "step", "flag")}


def _wal_rows(path) -> int:
    try:
        return max(J.wal_path(path).read_bytes().count(b"\n") - 1, 0)
    except FileNotFoundError:
        return 0


@pytest.fixture(scope="module")
def reference(plan_file, tmp_path_factory):
    """An uninterrupted run on the simulated device (latency does not change values)."""
    ref = tmp_path_factory.mktemp("ref") / "ref.h5"
    p = subprocess.run(_acquire_cmd(plan_file, f"sim:{MATERIAL}?{NOISE}", ref), env=_env(),
                       capture_output=True, text=True, timeout=WAIT_S)
    assert p.returncode == 0, p.stderr
    return _read(ref)


def _kill_and_resume(plan_file, reference, tmp_path, kills: int, seed: int):
    uri = f"sim:{MATERIAL}?{NOISE}&latency=0.01"
    run = tmp_path / "run.h5"
    rng = np.random.default_rng(seed)
    targets = np.sort(rng.choice(np.arange(1, N - 1), kills, replace=False))
    killed_at = []
    for target in targets:
        proc = subprocess.Popen(_acquire_cmd(plan_file, uri, run, "--resume"), env=_env(),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + WAIT_S
        while _wal_rows(run) < target and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.002)
        time.sleep(rng.uniform(0, 0.012))  # land anywhere in a request / journal write
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        killed_at.append(_wal_rows(run))
    final = subprocess.run(_acquire_cmd(plan_file, uri, run, "--resume", "--json"), env=_env(),
                           capture_output=True, text=True, timeout=WAIT_S)
    assert final.returncode == 0, final.stderr
    out = json.loads(final.stdout)
    assert out["complete"] and out["n"] == N and out["resumed"]
    a, b = _read(run), reference
    for k in a:
        assert np.array_equal(a[k], b[k]), (k, killed_at)
    assert not J.wal_path(run).exists()
    return killed_at


def test_sigkill_at_random_points_then_resume_is_identical(plan_file, reference, tmp_path):
    # two kills keep the default run short (each process start costs a JAX import); the
    # slow variant below kills ten times
    killed_at = _kill_and_resume(plan_file, reference, tmp_path, kills=2, seed=2024)
    assert len(killed_at) == 2 and max(killed_at) < N


@pytest.mark.slow
def test_sigkill_many_times(plan_file, reference, tmp_path):
    _kill_and_resume(plan_file, reference, tmp_path, kills=10, seed=7)


def _start_emulator(*extra):
    proc = subprocess.Popen(
        [sys.executable, "-m", "slicejax", "device-emulator", "--port", "0", "--material", MATERIAL,
         "--json", "--idle-timeout", "120", "--max-seconds", "600", *extra],
        env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stdout], [], [], 0.5)
        if r:
            line = proc.stdout.readline()
            if line:
                info = json.loads(line)
                assert info["host"] == "127.0.0.1"
                return proc, info["port"]
        if proc.poll() is not None:
            break
    proc.kill()
    raise AssertionError(f"emulator did not start: {proc.stderr.read()}")


def test_tcp_emulator_gives_the_same_table_as_the_simulated_device(plan_file, reference, tmp_path):
    emu, port = _start_emulator("--noise", "0.02", "--seed", "11", "--profile", str(PROFILE))
    try:
        tcp = subprocess.run(_acquire_cmd(plan_file, f"tcp://127.0.0.1:{port}", tmp_path / "tcp.h5", "--json"),
                             env=_env(), capture_output=True, text=True, timeout=WAIT_S)
        assert tcp.returncode == 0, tcp.stderr
        out = json.loads(tcp.stdout)
        assert out["complete"] and out["n"] == N
        # CLOCK and STATS over the wire: the emulator keeps time by the profile
        assert out["device_clock_s"] > N * 6.0 and out["device_stats"]["requests_answered"] == N
    finally:
        emu.send_signal(signal.SIGTERM)
        try:
            emu.wait(timeout=20)
        except subprocess.TimeoutExpired:
            emu.kill()
            emu.wait(timeout=10)
    assert emu.returncode == 0
    a, b = _read(tmp_path / "tcp.h5"), reference
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def test_emulator_rejects_a_port_in_use(capsys):
    import socket

    from slicejax.cli import main

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    try:
        rc = main(["device-emulator", "--port", str(s.getsockname()[1]), "--material", "lambert-grey"])
    finally:
        s.close()
    err = capsys.readouterr().err
    assert rc == 2 and "cannot listen on 127.0.0.1" in err and len(err.strip().splitlines()) == 1


def test_tcp_faults_of_every_kind_lose_nothing(tmp_path):
    """In-process emulator thread with every fault kind; the TCP client maps them onto
    retries (reconnecting after drops) and the journal keeps everything."""
    plan = P.make_plan(120, PL, estimate_material=None)
    dev = D.SimulatedDevice(MATERIAL, faults={"timeout": 0.05, "drop": 0.05, "nan": 0.04, "negative": 0.04,
                                              "inf": 0.03, "huge": 0.03, "status": 0.03}, fault_seed=3)
    emu = Emulator(dev, 0, idle_timeout=60, max_seconds=120, log=lambda m: None)
    port = emu.bind()
    th = threading.Thread(target=emu.serve, daemon=True)
    th.start()
    run = tmp_path / "run.h5"
    try:
        res = None
        for session in range(20):  # bounded
            client = D.TcpDevice("127.0.0.1", port, timeout=10)
            # max_invalid=1: this test is about losing nothing; the invalid-share stop has its own
            res = acquire(plan, client, run, uri=f"tcp://127.0.0.1:{port}", resume=session > 0,
                          options=AcquireOptions(retries=3, backoff_s=0.001, fsync=False,
                                                 progress_interval_s=1e9, max_invalid=1.0), log=lambda m: None)
            if res.complete:
                break
    finally:
        emu.stop.set()
        th.join(timeout=10)
    assert res.complete and res.n == 120
    inj = dev.stats()["faults_injected"]
    assert all(inj[k] > 0 for k in D.FAULT_KINDS), inj
    assert res.device_errors.get("DeviceDisconnected", 0) > 0 and res.device_errors.get("DeviceTimeout", 0) > 0
    rows = _read(run)
    good = rows["flag"] != J.FLAG_INVALID
    clean = D.SimulatedDevice(MATERIAL)
    assert np.array_equal(rows["values"][good], clean.clean_values(rows["directions"][good]))
    assert np.all(rows["values"] <= np.finfo(np.float32).max)  # 1e300 over the wire never kept


def test_a_second_acquisition_on_a_running_journal_is_refused(plan_file, reference, tmp_path, capsys):
    """While one acquire runs (a slow device), a second one on its journal, with or without
    --resume, is refused at once in one line naming the holder, and touches nothing: the
    first completes with the journal of an uninterrupted run."""
    from slicejax.cli import main

    run = tmp_path / "run.h5"
    first = subprocess.Popen(_acquire_cmd(plan_file, f"sim:{MATERIAL}?{NOISE}&latency=0.03", run, "--json"),
                             env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + WAIT_S
        while _wal_rows(run) < 5 and first.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert first.poll() is None, first.communicate()
        for extra in ([], ["--resume"]):
            rc = main(["acquire", str(plan_file), "--device", f"sim:{MATERIAL}?{NOISE}", "--journal", str(run),
                       "--no-fsync", *extra])
            err = capsys.readouterr().err.strip()
            assert rc == 2 and len(err.splitlines()) == 1 and len(err) <= 300, err
            assert "in use by another acquisition" in err and f"(pid {first.pid} on " in err, err
        assert first.poll() is None  # the refusals came while it ran
        out, err = first.communicate(timeout=WAIT_S)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait(timeout=30)
    assert first.returncode == 0, err
    d = json.loads(out)
    assert d["complete"] and d["n"] == N and d["measured_now"] == N
    a = _read(run)
    for k in a:
        assert np.array_equal(a[k], reference[k]), k
    assert not J.wal_path(run).exists() and not J.lock_path(run).exists()
