"""``slicejax device-emulator``: a simulated device behind the TCP line protocol, on the
loopback interface only (tests and demos; docs/device-protocol.md).

One client at a time, like a real instrument. Other connections are accepted at once and
wait their turn in a queue; one that has waited ``busy_wait`` seconds while another client
holds the device is answered ``ERR busy ...`` and closed (the client retries later), so a
crowd of clients each gets its greeting or a clear refusal within a bounded time.

Only commands count as activity: a client that sends no command (empty lines, unknown or
malformed requests, nothing at all) for ``idle_timeout`` seconds is disconnected, and the
server ends when it is serving nobody and no command has come for ``idle_timeout`` seconds,
on SIGTERM/SIGINT, or after ``max_seconds``.
"""

from __future__ import annotations

import json
import math
import signal
import socket
import sys
import threading
import time
from collections import deque

import numpy as np

from slicejax.runner.devices import (
    GREETING,
    MAX_BATCH,
    MAX_LINE,
    PROTOCOL_VERSION,
    DeviceDisconnected,
    DeviceTimeout,
    SimulatedDevice,
    check_seconds,
    fmt_float,
)

__all__ = ["HOST", "BUSY_WAIT_S", "MAX_WAITING", "Emulator", "check_pair"]

HOST = "127.0.0.1"  # loopback only: the emulator is never reachable from another machine
BUSY_WAIT_S = 2.0  # below the client's default connect_timeout (5 s): busy comes first
MAX_WAITING = 64  # queued connections; more are told busy at once (a bound on open sockets)
POLL_S = 0.1  # socket timeouts: how often loops look at stop requests and deadlines


class _Closed(Exception):
    """The client went away (or must be dropped)."""


def check_pair(row: list[str]) -> tuple[list[float] | None, str]:
    """A MEASURE line's direction pair, or (None, why it is refused).

    theta (from the normal) must lie in [0, 90] degrees, phi may be any finite number of
    degrees (read modulo 360).
    """
    if len(row) != 4:
        return None, f"expected 4 numbers theta_i phi_i theta_v phi_v (degrees), got {len(row)} fields"
    try:
        v = [float(x) for x in row]
    except ValueError:
        return None, "expected 4 numbers theta_i phi_i theta_v phi_v (degrees)"
    for name, x in zip(("theta_i", "phi_i", "theta_v", "phi_v"), v):
        if not math.isfinite(x):
            return None, f"{name}={x!r} is not finite"
        if name.startswith("theta") and not 0.0 <= x <= 90.0:
            return None, f"{name}={x!r} is outside [0, 90] degrees"
    return v, ""


class Emulator:
    """Serve a :class:`SimulatedDevice` over the line protocol.

    Args:
        device: the simulated device (its faults become protocol behaviour: a timeout is an
            ``ERR timeout`` answer, a dropped connection closes the socket).
        port: TCP port on 127.0.0.1; 0 picks a free one (see :attr:`port` after :meth:`bind`).
        idle_timeout: seconds without a command before a client is disconnected and, when
            no client is served, before the server ends.
        max_seconds: lifetime of the server, seconds.
        log: function taking one line (default: stderr).
        busy_wait: seconds a queued connection waits while another client holds the
            device before it is answered ``ERR busy`` (0: at once).
    """

    def __init__(self, device: SimulatedDevice, port: int = 0, idle_timeout: float = 300.0,
                 max_seconds: float = 86400.0, log=None, busy_wait: float = BUSY_WAIT_S):
        if not 0 <= int(port) <= 65535:
            raise ValueError(f"port={port!r} is outside 0..65535")
        self.device = device
        self.port = int(port)
        self.idle_timeout = check_seconds("idle_timeout", idle_timeout)
        self.max_seconds = check_seconds("max_seconds", max_seconds)
        self.busy_wait = check_seconds("busy_wait", busy_wait, strict=False)
        self.log = log or (lambda m: print(m, file=sys.stderr, flush=True))
        self.stop = threading.Event()
        self._srv: socket.socket | None = None
        self._lock = threading.Condition()
        self._waiting: deque[tuple[socket.socket, float]] = deque()
        self._serving = False
        self._start = self._active_at = time.monotonic()
        self.connections = 0  # served
        self.busy = 0  # answered busy
        self.requests = 0

    def bind(self) -> int:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((HOST, self.port))
        srv.listen(socket.SOMAXCONN)  # a crowd of connects is accepted, not left to SYN retries
        srv.settimeout(POLL_S)
        self._srv = srv
        self.port = srv.getsockname()[1]
        return self.port

    # -- the server
    def _why_end(self, now: float) -> str:
        if now - self._start > self.max_seconds:
            return f"out of time (max_seconds={self.max_seconds:g})"
        if now - self._active_at > self.idle_timeout:
            return f"no command for {self.idle_timeout:g} s (idle_timeout)"
        return ""

    def serve(self) -> None:
        """Accept and serve clients until stopped, idle or out of time."""
        if self._srv is None:
            self.bind()
        self._start = self._active_at = time.monotonic()
        self.device.open()
        acceptor = threading.Thread(target=self._accept_loop, name="device-emulator-accept", daemon=True)
        acceptor.start()
        try:
            while not self.stop.is_set():
                why = self._why_end(time.monotonic())
                if why:
                    self.log(f"device-emulator: {why}; exiting")
                    break
                conn = self._next_client()
                if conn is None:
                    continue
                self.connections += 1
                try:
                    self._handle(conn)
                finally:
                    conn.close()
                    with self._lock:
                        self._serving = False
        finally:
            self.stop.set()
            acceptor.join(timeout=10)
            with self._lock:
                left, self._waiting = list(self._waiting), deque()
            for conn, _ in left:
                self._refuse(conn, "busy the device is shutting down")
            self._srv.close()
            self.device.close()

    def _next_client(self) -> socket.socket | None:
        with self._lock:
            if not self._waiting:
                self._lock.wait(POLL_S)
            if not self._waiting:
                return None
            self._serving = True
            return self._waiting.popleft()[0]

    def _accept_loop(self) -> None:
        while not self.stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except TimeoutError:
                conn = None
            except OSError:
                if self.stop.is_set():
                    return
                time.sleep(POLL_S)  # e.g. out of file descriptors: try again, do not spin
                continue
            now = time.monotonic()
            refuse = []
            with self._lock:
                if self._serving:
                    while self._waiting and now - self._waiting[0][1] >= self.busy_wait:
                        refuse.append(self._waiting.popleft()[0])
                if conn is not None:
                    if len(self._waiting) >= MAX_WAITING or (self._serving and self.busy_wait == 0):
                        refuse.append(conn)
                    else:
                        self._waiting.append((conn, now))
                        self._lock.notify()
            for c in refuse:
                self.busy += 1
                self._refuse(c, "busy serving another client; try again later")

    @staticmethod
    def _refuse(conn: socket.socket, answer: str) -> None:
        try:
            conn.setblocking(False)
            try:  # read what the client already sent: closing with unread data resets the
                conn.recv(MAX_LINE)  # connection, and the reset may discard the answer
            except OSError:
                pass
            conn.sendall(f"ERR {answer}\n".encode())
            conn.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        finally:
            conn.close()

    # -- one connection
    def _handle(self, conn: socket.socket) -> None:
        conn.settimeout(POLL_S)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        buf = bytearray()
        connected = time.monotonic()

        def check(since: float) -> None:
            now = time.monotonic()
            if self.stop.is_set():
                raise _Closed("stopping")
            if now - self._start > self.max_seconds:
                raise _Closed("out of time")
            if now - max(self._active_at, connected, since) > self.idle_timeout:
                raise _Closed("idle")

        def readline(since: float = 0.0) -> bytes:
            # a line within idle_timeout of the last command (or of `since`)
            while True:
                i = buf.find(b"\n")
                if i >= 0:
                    line = bytes(buf[:i])
                    del buf[: i + 1]
                    return line
                if len(buf) > MAX_LINE:
                    send(f"ERR bad-request line longer than {MAX_LINE} bytes; closing\n")
                    raise _Closed("line too long")
                check(since)
                try:
                    chunk = conn.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    raise _Closed("reset") from None
                if not chunk:
                    raise _Closed("eof")
                buf.extend(chunk)

        def send(text: str) -> None:
            # in pieces, so that a client that does not read is dropped after idle_timeout
            # and a stop request is noticed
            data = memoryview(text.encode())
            since = time.monotonic()
            while data:
                check(since)
                try:
                    n = conn.send(data[:65536])
                except TimeoutError:
                    continue
                except OSError:
                    raise _Closed("send failed") from None
                data = data[n:]
                since = time.monotonic()

        def done() -> None:
            self._active_at = time.monotonic()

        try:
            info = {"material": self.device.material, "noise": self.device.noise, "seed": self.device.seed}
            send(f"{GREETING} {PROTOCOL_VERSION} {json.dumps(info)}\n")
            for _ in range(10**9):  # ends with the client; the bound is a guard
                raw = readline()
                try:
                    cmd = raw.decode("utf-8").split()
                except UnicodeDecodeError:
                    send("ERR bad-request the line is not UTF-8 text\n")
                    continue
                if not cmd:
                    continue
                op = cmd[0].upper()
                if op == "MEASURE":
                    self._measure(cmd, readline, send, done)
                elif op in ("CLOCK", "STATS", "PING", "QUIT") and len(cmd) > 1:
                    send(f"ERR bad-request {op} takes no arguments\n")
                elif op == "CLOCK":
                    c = self.device.clock()
                    send(f"OK {fmt_float(c) if c is not None else 'nan'}\n")
                    done()
                elif op == "STATS":
                    send(f"OK {json.dumps(self.device.stats())}\n")
                    done()
                elif op == "PING":
                    send("OK PONG\n")
                    done()
                elif op == "QUIT":
                    send("OK BYE\n")
                    done()
                    return
                else:
                    send(f"ERR bad-request unknown command {op[:20]!r}\n")
        except _Closed:
            return

    def _measure(self, cmd, readline, send, done) -> None:
        try:
            k = int(cmd[1])
            if not 0 < k <= MAX_BATCH or len(cmd) != 2:
                raise ValueError
        except (IndexError, ValueError):
            send(f"ERR bad-request MEASURE needs a count in 1..{MAX_BATCH}\n")
            return
        since = time.monotonic()  # the k lines must follow within idle_timeout
        rows = []
        bad = ""
        for i in range(k):
            raw = readline(since)
            if bad:
                continue
            try:
                row, why = check_pair(raw.decode("utf-8").split())
            except UnicodeDecodeError:
                row, why = None, "the line is not UTF-8 text"
            if row is None:
                bad = f"pair {i + 1}: {why}"
            else:
                rows.append(row)
        if bad:
            send(f"ERR bad-request {bad}\n")
            return
        self.requests += 1
        try:
            r = self.device.measure(np.asarray(rows))
        except DeviceTimeout as e:
            send(f"ERR timeout {e}\n")
            done()
            return
        except DeviceDisconnected:
            # a dropped connection: close without an answer, ready for the next client
            self.device.open()
            raise _Closed("simulated drop") from None
        except Exception as e:  # noqa: BLE001 - one bad request must not end the server
            self.log(f"device-emulator: request failed: {type(e).__name__}: {' '.join(str(e).split())[:200]}")
            send(f"ERR internal {type(e).__name__}\n")
            return
        out = [f"OK {k}"] + [f"{int(s)} " + " ".join(fmt_float(x) for x in v)
                             for s, v in zip(r.status, r.values)]
        send("\n".join(out) + "\n")
        done()


def run_emulator(device: SimulatedDevice, port: int, idle_timeout: float, max_seconds: float,
                 on_ready=None, busy_wait: float = BUSY_WAIT_S) -> Emulator:
    """Bind, report, serve until SIGTERM/SIGINT (host side of ``slicejax device-emulator``)."""
    emu = Emulator(device, port, idle_timeout, max_seconds, busy_wait=busy_wait)
    emu.bind()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda s, f: emu.stop.set())
    if on_ready:
        on_ready(emu)
    emu.serve()
    return emu
