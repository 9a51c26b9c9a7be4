"""The TCP device client under adversarial use: timeouts, bad URIs, broken peers.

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


# --------------------------------------------------------------------------- options and URIs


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
    from slicejax.runner import plan as P
    from slicejax.slices import Placement

    pf = P.write_plan(P.make_plan(60, Placement(28.0, 180.0), estimate_material=None), tmp_path / "p.json")
    rc = main(["acquire", str(pf), "--device", "tcp://127.0.0.1:0", "--journal", str(tmp_path / "r.h5")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "port 0 is outside 1..65535" in err and _one_line(err), err
    assert not (tmp_path / "r.h5").exists()

