"""``slicejax device-emulator``: a simulated device behind the TCP line protocol, on the
loopback interface only (tests and demos; docs/device-protocol.md).

One client at a time, like a real instrument: a second connection waits in the listen
backlog until the first one ends. The server ends on SIGTERM/SIGINT, after ``idle_timeout``
seconds without a client, or after ``max_seconds``.
"""

from __future__ import annotations

import json
import signal
import socket
import sys
import threading
import time

import numpy as np

from slicejax.runner.devices import (
    GREETING,
    MAX_BATCH,
    MAX_LINE,
    PROTOCOL_VERSION,
    DeviceDisconnected,
    DeviceTimeout,
    SimulatedDevice,
    fmt_float,
)

__all__ = ["HOST", "Emulator"]

HOST = "127.0.0.1"  # loopback only: the emulator is never reachable from another machine


class _Closed(Exception):
    """The client went away (or must be dropped)."""


class Emulator:
    """Serve a :class:`SimulatedDevice` over the line protocol.

    Args:
        device: the simulated device (its faults become protocol behaviour: a timeout is an
            ``ERR timeout`` answer, a dropped connection closes the socket).
        port: TCP port on 127.0.0.1; 0 picks a free one (see :attr:`port` after :meth:`bind`).
        idle_timeout: seconds without any client (or a silent client) before the server
            (or that connection) ends.
        max_seconds: lifetime of the server, seconds.
        log: function taking one line (default: stderr).
    """

    def __init__(self, device: SimulatedDevice, port: int = 0, idle_timeout: float = 300.0,
                 max_seconds: float = 86400.0, log=None):
        self.device = device
        self.port = int(port)
        self.idle_timeout = float(idle_timeout)
        self.max_seconds = float(max_seconds)
        self.log = log or (lambda m: print(m, file=sys.stderr, flush=True))
        self.stop = threading.Event()
        self._srv: socket.socket | None = None
        self.connections = 0
        self.requests = 0

    def bind(self) -> int:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((HOST, self.port))
        srv.listen(4)
        srv.settimeout(0.25)  # wake up to notice stop requests
        self._srv = srv
        self.port = srv.getsockname()[1]
        return self.port

    def serve(self) -> None:
        """Accept and serve clients until stopped, idle or out of time."""
        if self._srv is None:
            self.bind()
        start = last_client = time.monotonic()
        self.device.open()
        try:
            while not self.stop.is_set():
                now = time.monotonic()
                if now - start > self.max_seconds or now - last_client > self.idle_timeout:
                    self.log("device-emulator: idle or out of time; exiting")
                    break
                try:
                    conn, _ = self._srv.accept()
                except TimeoutError:
                    continue
                self.connections += 1
                try:
                    self._handle(conn)
                finally:
                    conn.close()
                    last_client = time.monotonic()
        finally:
            self._srv.close()
            self.device.close()

    # -- one connection
    def _handle(self, conn: socket.socket) -> None:
        conn.settimeout(0.25)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        buf = bytearray()
        last = time.monotonic()

        def readline() -> str:
            nonlocal last
            while True:
                i = buf.find(b"\n")
                if i >= 0:
                    line = bytes(buf[:i])
                    del buf[: i + 1]
                    last = time.monotonic()
                    return line.decode("utf-8", "replace").strip()
                if len(buf) > MAX_LINE:
                    raise _Closed("line too long")
                if self.stop.is_set() or time.monotonic() - last > self.idle_timeout:
                    raise _Closed("idle")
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
            try:
                conn.sendall(text.encode())
            except OSError:
                raise _Closed("send failed") from None

        info = {"material": self.device.material, "noise": self.device.noise, "seed": self.device.seed}
        send(f"{GREETING} {PROTOCOL_VERSION} {json.dumps(info)}\n")
        try:
            for _ in range(10**9):  # ends with the client; the bound is a guard
                line = readline()
                cmd = line.split()
                if not cmd:
                    continue
                op = cmd[0].upper()
                if op == "MEASURE":
                    self._measure(cmd, readline, send)
                elif op == "CLOCK":
                    c = self.device.clock()
                    send(f"OK {fmt_float(c) if c is not None else 'nan'}\n")
                elif op == "STATS":
                    send(f"OK {json.dumps(self.device.stats())}\n")
                elif op == "PING":
                    send("OK PONG\n")
                elif op == "QUIT":
                    send("OK BYE\n")
                    return
                else:
                    send(f"ERR bad-request unknown command {op[:20]!r}\n")
        except _Closed:
            return

    def _measure(self, cmd, readline, send) -> None:
        try:
            k = int(cmd[1])
            if not 0 < k <= MAX_BATCH or len(cmd) != 2:
                raise ValueError
        except (IndexError, ValueError):
            send(f"ERR bad-request MEASURE needs a count in 1..{MAX_BATCH}\n")
            return
        rows = []
        bad = None
        for i in range(k):
            parts = readline().split()
            try:
                row = [float(x) for x in parts]
                if len(row) != 4 or not np.all(np.isfinite(row)):
                    raise ValueError
                rows.append(row)
            except ValueError:
                bad = bad or f"pair {i + 1}: expected 4 finite numbers (degrees)"
        if bad:
            send(f"ERR bad-request {bad}\n")
            return
        self.requests += 1
        try:
            r = self.device.measure(np.asarray(rows))
        except DeviceTimeout as e:
            send(f"ERR timeout {e}\n")
            return
        except DeviceDisconnected:
            # a dropped connection: close without an answer, ready for the next client
            self.device.open()
            raise _Closed("simulated drop") from None
        out = [f"OK {k}"] + [f"{int(s)} " + " ".join(fmt_float(x) for x in v)
                             for s, v in zip(r.status, r.values)]
        send("\n".join(out) + "\n")


def run_emulator(device: SimulatedDevice, port: int, idle_timeout: float, max_seconds: float,
                 on_ready=None) -> Emulator:
    """Bind, report, serve until SIGTERM/SIGINT (host side of ``slicejax device-emulator``)."""
    emu = Emulator(device, port, idle_timeout, max_seconds)
    emu.bind()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda s, f: emu.stop.set())
    if on_ready:
        on_ready(emu)
    emu.serve()
    return emu
