"""The TCP device emulator and client under adversarial use: refused directions, idle
clients, a crowd of connections, timeouts, bad options and URIs, broken peers.

In-process servers on 127.0.0.1 only; every wait and every loop is bounded.
"""

import contextlib
import socket
import threading
import time

import pytest

from slicejax.cli import main
from slicejax.runner import devices as D
from slicejax.runner.emulator import Emulator

MATERIAL = "lambert-grey"
LOOP = "127.0.0.1"


@contextlib.contextmanager
def emulator(**kw):
    """An Emulator serving in a thread; yields it (port in .port), stops and joins it."""
    kw = {"idle_timeout": 30.0, "max_seconds": 120.0, "log": lambda m: None, **kw}
    emu = Emulator(D.SimulatedDevice(MATERIAL), 0, **kw)
    emu.bind()
    th = threading.Thread(target=emu.serve, daemon=True)
    th.start()
    try:
        yield emu
    finally:
        emu.stop.set()
        th.join(timeout=10)
        assert not th.is_alive(), "emulator did not stop"


class Raw:
    """A bare line client (bounded reads)."""

    def __init__(self, port, timeout=10.0):
        self.s = socket.create_connection((LOOP, port), timeout=timeout)
        self.f = self.s.makefile("rb")

    def line(self) -> bytes:
        return self.f.readline()

    def send(self, data: bytes) -> None:
        self.s.sendall(data)

    def ask(self, data: bytes) -> bytes:
        self.send(data)
        return self.line()

    def close(self):
        self.f.close()
        self.s.close()


@contextlib.contextmanager
def fake_server(handler):
    """A one-connection-at-a-time server running ``handler(conn)``; yields its port."""
    srv = socket.socket()
    srv.bind((LOOP, 0))
    srv.listen(8)
    srv.settimeout(0.1)
    stop = threading.Event()

    def loop():
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            with conn:
                conn.settimeout(10)
                try:
                    handler(conn, stop)
                except OSError:
                    pass

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    try:
        yield srv.getsockname()[1]
    finally:
        stop.set()
        th.join(timeout=10)
        srv.close()


def _one_line(msg: str) -> bool:
    return "\n" not in msg and len(msg) <= 300 and "Traceback" not in msg


# --------------------------------------------------------------------------- directions


@pytest.mark.parametrize("pair, why", [
    (b"90.5 0 10 0", b"theta_i=90.5 is outside [0, 90] degrees"),
    (b"10 0 -0.1 0", b"theta_v=-0.1 is outside [0, 90] degrees"),
    (b"10 0 1e300 0", b"theta_v=1e+300 is outside [0, 90] degrees"),
    (b"nan 0 10 0", b"theta_i=nan is not finite"),
    (b"10 inf 10 0", b"phi_i=inf is not finite"),
    (b"10 0 10 -nan", b"phi_v=nan is not finite"),
    (b"10 0 10 1e999", b"phi_v=inf is not finite"),
    (b"10 0 10", b"expected 4 numbers"),
    (b"10 0 10 0 5", b"expected 4 numbers"),
    (b"ten 0 10 0", b"expected 4 numbers"),
    (b"10 \xff 10 0", b"not UTF-8"),
])
def test_directions_out_of_range_or_non_finite_are_refused(pair, why):
    with emulator() as emu:
        c = Raw(emu.port)
        assert c.line().startswith(b"SLICEJAX-DEVICE 1 ")
        # the bad pair second: the error names it, and the third line is still read
        ans = c.ask(b"MEASURE 3\n10 0 10 0\n" + pair + b"\n20 0 20 0\n")
        assert ans.startswith(b"ERR bad-request pair 2: ") and why in ans, ans
        assert c.ask(b"PING\n") == b"OK PONG\n"  # still in step
        c.close()
    assert emu.requests == 0  # nothing was measured


def test_directions_at_the_limits_are_measured():
    with emulator() as emu:
        dev = D.TcpDevice(LOOP, emu.port, timeout=60)
        dev.open()
        # theta 0 and 90 are inside; phi is any finite angle (read modulo 360)
        r = dev.measure([[0.0, 0.0, 90.0, 0.0], [45.0, -720.5, 30.0, 1e6], [45.0, 359.5, 30.0, 1e6 % 360]])
        dev.close()
    assert r.values.shape == (3, 3) and (r.status == 0).all()
    assert (r.values[1] == r.values[2]).all()


def test_client_reports_a_refused_direction_as_a_protocol_error():
    with emulator() as emu:
        dev = D.TcpDevice(LOOP, emu.port, timeout=60)
        dev.open()
        with pytest.raises(D.DeviceProtocolError, match=r"theta_v=120.0 is outside \[0, 90\]") as e:
            dev.measure([[10.0, 0.0, 120.0, 0.0]])
        assert _one_line(str(e.value))
        with pytest.raises(D.DeviceProtocolError, match=r"theta_i=nan is not finite"):
            dev.measure([[float("nan"), 0.0, 10.0, 0.0]])
        dev.close()


# --------------------------------------------------------------------------- idle clients


def test_empty_lines_and_non_commands_do_not_hold_the_device():
    idle = 1.0
    with emulator(idle_timeout=idle) as emu:
        c = Raw(emu.port)
        c.line()
        t0 = time.monotonic()
        closed_after = None
        for i in range(100):  # bounded: 10 s
            try:
                c.send([b"\n", b"   \n", b"NOPE\n", b"MEASURE x\n", b"PING extra\n"][i % 5])
                got = c.s.recv(4096, socket.MSG_DONTWAIT)
                if got == b"":
                    closed_after = time.monotonic() - t0
                    break
            except BlockingIOError:
                pass
            except OSError:  # reset: the server closed
                closed_after = time.monotonic() - t0
                break
            time.sleep(0.1)
        c.close()
        assert closed_after is not None and idle * 0.8 < closed_after < idle + 2.0, closed_after
        # no command came at all: the server ends too, soon after the client is dropped
        for _ in range(50):
            if emu.stop.is_set():
                break
            time.sleep(0.1)
        assert emu.stop.is_set()


def test_commands_keep_a_client_connected_past_the_idle_timeout():
    idle = 1.0
    with emulator(idle_timeout=idle) as emu:
        c = Raw(emu.port)
        c.line()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.5 * idle:
            assert c.ask(b"PING\n") == b"OK PONG\n"
            time.sleep(0.2)
        c.close()
        assert not emu.stop.is_set()


def test_a_client_is_disconnected_at_max_seconds():
    with emulator(max_seconds=1.0) as emu:
        c = Raw(emu.port)
        c.line()
        t0 = time.monotonic()
        ended = None
        for _ in range(100):  # bounded: about 10 s
            try:
                if c.ask(b"PING\n") != b"OK PONG\n":
                    ended = time.monotonic() - t0
                    break
            except OSError:
                ended = time.monotonic() - t0
                break
            time.sleep(0.05)
        c.close()
        assert ended is not None and ended < 3.0, ended


# --------------------------------------------------------------------------- crowds


def _crowd(port, n, hold=None):
    """n concurrent connects; each returns (first line, seconds to it) or the exception."""
    out = [None] * n
    start = threading.Barrier(n)

    def one(i):
        try:
            start.wait(timeout=10)
            t0 = time.monotonic()
            c = Raw(port, timeout=15)
            first = c.line()
            dt = time.monotonic() - t0
            if first.startswith(b"SLICEJAX-DEVICE"):
                assert c.ask(b"PING\n") == b"OK PONG\n"
                c.ask(b"QUIT\n")
            c.close()
            out[i] = (first, dt)
        except Exception as e:  # noqa: BLE001 - reported by the test
            out[i] = e

    threads = [threading.Thread(target=one, args=(i,), daemon=True) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=40)
    assert not any(t.is_alive() for t in threads), "a client hung"
    return out


def test_fifty_concurrent_clients_each_get_their_turn():
    with emulator(busy_wait=10.0) as emu:
        out = _crowd(emu.port, 50)
    errors = [o for o in out if isinstance(o, BaseException)]
    assert not errors, errors[:3]
    assert all(first.startswith(b"SLICEJAX-DEVICE 1 ") for first, _ in out)
    assert max(dt for _, dt in out) < 10.0
    assert emu.connections == 50 and emu.busy == 0


def test_fifty_clients_behind_a_holder_are_told_busy_in_bounded_time():
    busy_wait = 0.5
    with emulator(busy_wait=busy_wait) as emu:
        holder = Raw(emu.port)
        assert holder.line().startswith(b"SLICEJAX-DEVICE")
        stop = threading.Event()

        def keep():
            while not stop.is_set():
                holder.ask(b"PING\n")
                time.sleep(0.05)

        th = threading.Thread(target=keep, daemon=True)
        th.start()
        try:
            out = _crowd(emu.port, 50)
            with pytest.raises(D.DeviceDisconnected, match="device busy") as e:
                D.TcpDevice(LOOP, emu.port, connect_timeout=5).open()
            assert _one_line(str(e.value))
        finally:
            stop.set()
            th.join(timeout=5)
            holder.close()
    errors = [o for o in out if isinstance(o, BaseException)]
    assert not errors, errors[:3]
    assert all(first == b"ERR busy serving another client; try again later\n" for first, _ in out)
    assert max(dt for _, dt in out) < busy_wait + 5.0
    assert emu.busy == 51


def test_a_reconnect_right_after_close_waits_instead_of_busy():
    with emulator(busy_wait=2.0) as emu:
        for _ in range(20):
            dev = D.TcpDevice(LOOP, emu.port, connect_timeout=5)
            dev.open()
            dev.close()
    assert emu.connections == 20 and emu.busy == 0


# --------------------------------------------------------------------------- timeouts


def test_no_greeting_is_a_connect_timeout_with_its_value():
    def silent(conn, stop):
        stop.wait(3)

    with fake_server(silent) as port:
        dev = D.TcpDevice(LOOP, port, timeout=60, connect_timeout=0.3)
        t0 = time.monotonic()
        with pytest.raises(D.DeviceTimeout) as e:
            dev.open()
        assert time.monotonic() - t0 < 2.0
    msg = str(e.value)
    assert "connect timeout" in msg and "connect_timeout=0.3 s" in msg and "60 s" not in msg, msg
    assert _one_line(msg)


def test_no_answer_is_a_read_timeout_with_its_value():
    def greets_then_silent(conn, stop):
        conn.sendall(b"SLICEJAX-DEVICE 1 {}\n")
        stop.wait(3)

    with fake_server(greets_then_silent) as port:
        dev = D.TcpDevice(LOOP, port, timeout=0.4, connect_timeout=5)
        dev.open()
        with pytest.raises(D.DeviceTimeout) as e:
            dev.measure([[10.0, 0.0, 10.0, 0.0]])
    msg = str(e.value)
    assert "read timeout" in msg and "timeout=0.4 s" in msg and "MEASURE 1" in msg and "connect" not in msg, msg


# --------------------------------------------------------------------------- broken peers


def _serve_lines(greeting: bytes, answer: bytes | None = None, close=True):
    def handler(conn, stop):
        conn.sendall(greeting)
        if answer is not None:
            conn.recv(65536)
            conn.sendall(answer)
        if not close:
            stop.wait(3)
    return handler


@pytest.mark.parametrize("greeting, answer, exc, msg", [
    (b"\xff\xfe\x00garbage\n", None, D.DeviceProtocolError, "not a slicejax device"),
    (b"SLICEJAX-DEVICE 7 {}\n", None, D.DeviceProtocolError, "protocol version '7'"),
    (b"x" * 70000, None, D.DeviceProtocolError, "longer than 65536 bytes"),
    (b"", None, D.DeviceDisconnected, "closed by the device (waiting for greeting)"),
    (b"ERR busy try later\n", None, D.DeviceDisconnected, "device busy"),
    (b"SLICEJAX-DEVICE 1 [1, 2]\n", b"OK 2\n0 0.1 0.1 0.1\n", D.DeviceDisconnected, "closed by the device"),
    (b"SLICEJAX-DEVICE 1 {}\n", b"OK 2\n0 0.1 0.1\n", D.DeviceProtocolError, "bad value line 1"),
    (b"SLICEJAX-DEVICE 1 {}\n", b"OK 2\n0 0.1 0.1 0.1\n\xff 1 2 3\n", D.DeviceProtocolError, "bad value line 2"),
    (b"SLICEJAX-DEVICE 1 {}\n", b"OK 3\n", D.DeviceProtocolError, "expected 'OK 2'"),
    (b"SLICEJAX-DEVICE 1 {}\n", b"ERR timeout " + b"y" * 5000 + b"\n", D.DeviceTimeout, "the device timed out"),
    (b"SLICEJAX-DEVICE 1 {}\n", b"ERR weird " + b"z" * 5000 + b"\n", D.DeviceError, "device error weird"),
])
def test_a_broken_server_gives_one_line_errors_of_the_runners_classes(greeting, answer, exc, msg):
    with fake_server(_serve_lines(greeting, answer)) as port:
        dev = D.TcpDevice(LOOP, port, timeout=5, connect_timeout=5)
        with pytest.raises(exc) as e:
            dev.open()
            dev.measure([[10.0, 0.0, 10.0, 0.0], [20.0, 0.0, 20.0, 0.0]])
        dev.close()
    assert msg in str(e.value) and _one_line(str(e.value)), str(e.value)[:400]


def test_bytes_nobody_asked_for_are_a_protocol_error():
    with fake_server(_serve_lines(b"SLICEJAX-DEVICE 1 {}\nOK 1\n", close=False)) as port:
        dev = D.TcpDevice(LOOP, port, timeout=5, connect_timeout=5)
        dev.open()
        with pytest.raises(D.DeviceProtocolError, match="nobody asked for"):
            dev.measure([[10.0, 0.0, 10.0, 0.0]])


def test_garbage_long_lines_and_vanishing_clients_leave_the_emulator_serving():
    with emulator() as emu:
        c = Raw(emu.port)
        c.line()
        assert c.ask(b"\xff\xfe\xfd\n") == b"ERR bad-request the line is not UTF-8 text\n"
        assert c.ask(b"\x00\x01 HELLO\n").startswith(b"ERR bad-request unknown command")
        assert c.ask(b"MEASURE 100001\n").startswith(b"ERR bad-request MEASURE needs a count")
        assert c.ask(b"MEASURE -1\n").startswith(b"ERR bad-request MEASURE needs a count")
        c.send(b"A" * 70000)
        assert c.line() == b"ERR bad-request line longer than 65536 bytes; closing\n"
        assert c.line() == b""  # closed
        c.close()
        # a client that leaves in the middle of a request
        c = Raw(emu.port)
        c.line()
        c.send(b"MEASURE 3\n10 0 10 0\n")
        c.close()
        # a client that leaves without reading a large answer
        c = Raw(emu.port)
        c.line()
        c.send(b"MEASURE 2000\n" + b"10 0 10 0\n" * 2000)
        c.close()
        dev = D.TcpDevice(LOOP, emu.port, timeout=60)
        dev.open()
        assert dev.measure([[10.0, 0.0, 10.0, 0.0]]).values.shape == (1, 3)
        dev.close()


# --------------------------------------------------------------------------- options and URIs


def _parsed(opt, text):
    return int(text) if opt in ("--port", "--seed", "--fault-seed", "--dead-after") else float(text)


@pytest.mark.parametrize("opt, value, expected", [
    ("--noise", "nan", "a finite number >= 0"),
    ("--noise", "-0.1", "a finite number >= 0"),
    ("--latency", "nan", "a finite number of seconds in [0, 1e+09]"),
    ("--latency", "-1", "a finite number of seconds in [0, 1e+09]"),
    ("--latency", "inf", "a finite number of seconds in [0, 1e+09]"),
    ("--idle-timeout", "0", "a finite number of seconds in (0, 1e+09]"),
    ("--idle-timeout", "nan", "a finite number of seconds in (0, 1e+09]"),
    ("--max-seconds", "-5", "a finite number of seconds in (0, 1e+09]"),
    ("--max-seconds", "1e300", "a finite number of seconds in (0, 1e+09]"),
    ("--busy-wait", "-1", "a finite number of seconds in [0, 1e+09]"),
    ("--port", "70000", "an integer in 0..65535"),
    ("--port", "-1", "an integer in 0..65535"),
    ("--seed", "-3", "an integer >= 0"),
    ("--fault-seed", "-3", "an integer >= 0"),
    ("--dead-after", "-1", "an integer >= 0"),
])
def test_bad_emulator_options_are_one_line_exit_2(capsys, opt, value, expected):
    args = {"--port": "0", "--material": MATERIAL, "--idle-timeout": "1", "--max-seconds": "1", opt: value}
    rc = main(["device-emulator", *(x for kv in args.items() for x in kv)])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert f"{opt} {_parsed(opt, value)!r}: " in err
    assert f"expected {expected}" in err and _one_line(err), err


@pytest.mark.parametrize("uri, msg", [
    ("tcp://127.0.0.1:0", "port 0 is outside 1..65535"),
    ("tcp://127.0.0.1:65536", "port 65536 is outside 1..65535"),
    ("tcp://127.0.0.1:99999999999999999999", "is outside 1..65535"),
    ("tcp://:5000", "no host"),
    ("tcp://127.0.0.1", "no port"),
    ("tcp://127.0.0.1:", "no port"),
    ("tcp://127.0.0.1:abc", "port 'abc' is not a number"),
    ("tcp://127.0.0.1:-5", "port '-5' is not a number"),
    ("tcp://127.0.0.1:+5", "port '+5' is not a number"),
    ("tcp://127.0.0.1:5000/x", "a path"),
    ("tcp://me@127.0.0.1:5000", "user information"),
    ("tcp://127.0.0.1:5000#frag", "fragment"),
    ("tcp://[::1:5000", "bad [IPv6] host"),
    ("tcp://127.0.0.1:5000?timeout=nan", "timeout='nan' must be > 0 and at most 1e+09 (finite seconds)"),
    ("tcp://127.0.0.1:5000?timeout=-1", "timeout='-1' must be > 0 and at most 1e+09 (finite seconds)"),
    ("tcp://127.0.0.1:5000?timeout=1e300", "timeout='1e300' must be > 0 and at most 1e+09"),
    ("tcp://127.0.0.1:5000?timeout=", "timeout='' is not a number"),
    ("tcp://127.0.0.1:5000?connect_timeout=inf", "connect_timeout='inf' must be > 0"),
    ("tcp://127.0.0.1:5000?connect_timeout=0", "connect_timeout='0' must be > 0 and at most 1e+09 (finite seconds)"),
    ("tcp://127.0.0.1:5000?timeout=1&timeout=2", "parameter 'timeout' given twice"),
    ("tcp://127.0.0.1:5000?retries=3", "unknown parameter 'retries'"),
])
def test_bad_tcp_uris_fail_the_uri_check_in_one_line(uri, msg):
    with pytest.raises(D.DeviceURIError) as e:
        D.from_uri(uri)
    assert msg in str(e.value) and _one_line(str(e.value)), str(e.value)


@pytest.mark.parametrize("uri, host, port, timeout, connect", [
    ("tcp://127.0.0.1:5555", "127.0.0.1", 5555, 60.0, 5.0),
    ("tcp://localhost:1?timeout=0.5&connect_timeout=2", "localhost", 1, 0.5, 2.0),
    ("tcp://[::1]:65535", "::1", 65535, 60.0, 5.0),
])
def test_good_tcp_uris(uri, host, port, timeout, connect):
    dev = D.from_uri(uri)
    assert (dev.host, dev.port, dev.timeout, dev.connect_timeout) == (host, port, timeout, connect)


def test_a_bad_tcp_uri_is_exit_2_before_anything_else(capsys, tmp_path):
    from slicejax.io import plan_file as PF
    from slicejax.runner import plan as P
    from slicejax.slices import Placement

    pf = PF.write_plan(P.make_plan(60, Placement(28.0, 180.0), estimate_material=None), tmp_path / "p.json")
    rc = main(["acquire", str(pf), "--device", "tcp://127.0.0.1:0", "--journal", str(tmp_path / "r.h5")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "port 0 is outside 1..65535" in err and _one_line(err), err
    assert not (tmp_path / "r.h5").exists()


def test_the_runner_retries_a_busy_device_and_completes(tmp_path):
    from slicejax.runner import plan as P
    from slicejax.runner.acquire import AcquireOptions, acquire
    from slicejax.slices import Placement

    plan = P.make_plan(60, Placement(28.0, 180.0), estimate_material=None)
    with emulator(busy_wait=0.0) as emu:
        holder = Raw(emu.port)
        assert holder.line().startswith(b"SLICEJAX-DEVICE")

        def hold():  # holds the device for about a second, then leaves
            for _ in range(10):
                holder.ask(b"PING\n")
                time.sleep(0.1)
            holder.ask(b"QUIT\n")

        th = threading.Thread(target=hold, daemon=True)
        th.start()
        logs = []
        res = acquire(plan, D.TcpDevice(LOOP, emu.port, timeout=30), tmp_path / "run.h5",
                      uri=f"tcp://{LOOP}:{emu.port}",
                      options=AcquireOptions(retries=8, backoff_s=0.2, fsync=False, progress_interval_s=1e9),
                      log=logs.append)
        th.join(timeout=10)
        holder.close()
    assert res.complete and res.n == 60
    assert res.device_errors.get("DeviceDisconnected", 0) >= 1 and emu.busy >= 1
    assert any("device busy" in m for m in logs), logs
