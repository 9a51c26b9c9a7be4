"""Devices: what the runner measures with.

The protocol (any object with these methods; see docs/device-protocol.md):

* ``open() -> dict``: connect and return a description of the device;
* ``measure(directions) -> Reading``: measure a batch of direction pairs (B, 4)
  theta_i, phi_i, theta_v, phi_v in degrees; returns RGB values (B, 3) in 1/sr and a status
  per pair (0 = good; anything else = the device says the reading is bad);
* ``close()``;
* optionally ``clock() -> float | None`` (seconds on a virtual clock) and ``stats() -> dict``
  (counters such as injected faults).

Failures raise :class:`DeviceTimeout` or :class:`DeviceDisconnected` (both
:class:`DeviceError`; the runner retries them with backoff, reopening the device), or
:class:`DeviceProtocolError` (not retryable: the peer speaks something else).

Implementations: :class:`SimulatedDevice` (a library material or measured file, noise,
latency, injectable faults, optional clock kept by a device profile) and :class:`TcpDevice`
(the line protocol; ``slicejax device-emulator`` serves it). :func:`from_uri` builds either
from ``sim:MATERIAL[?noise=σ&seed=s&...]`` or ``tcp://HOST:PORT[?timeout=S]``, or an
instrument driver from ``driver:MODULE.CLASS[?params]`` (:mod:`slicejax.runner.drivers`).
"""

from __future__ import annotations

import json
import math
import os
import socket
import time
from urllib.parse import parse_qsl

import numpy as np

from slicejax.errors import DeviceError
from slicejax.io.device_profile import DeviceProfile
from slicejax.runner.device_types import (  # re-exported: the runner's device vocabulary
    DeviceDisconnected,
    DeviceProtocolError,
    DeviceTimeout,
    DeviceURIError,
    Reading,
)

__all__ = [
    "PROTOCOL_VERSION",
    "FAULT_KINDS",
    "DeviceError",
    "DeviceTimeout",
    "DeviceDisconnected",
    "DeviceProtocolError",
    "DeviceURIError",
    "Reading",
    "canonical_pairs",
    "SimulatedDevice",
    "TcpDevice",
    "parse_faults",
    "from_uri",
]

PROTOCOL_VERSION = 1
GREETING = "SLICEJAX-DEVICE"
FAULT_KINDS = {
    "timeout": "the request times out (nothing measured)",
    "drop": "the connection drops (nothing measured; the device must be reopened)",
    "nan": "a reading is NaN",
    "negative": "a reading is negative",
    "inf": "a reading is +inf",
    "huge": "a reading is finite but beyond float32 range (1e300)",
    "status": "the device marks a reading bad (status 1; the value itself is fine)",
}
MAX_LINE = 1 << 16  # bytes; a protocol line is far shorter
MAX_BATCH = 100_000  # pairs per MEASURE request
EVAL_BLOCK = 64  # pairs per BRDF evaluation (a multiple of any SIMD width)


# --------------------------------------------------------------------------- simulation


def canonical_pairs(directions) -> np.ndarray:
    """The physical sample of each direction pair (B, 4), degrees: phi = 0 where theta = 0,
    phi in [0, 360), then the lexicographically smaller of the pair and its reciprocal image
    (docs/decisions.md decision 1; the same choice as the slice structure's canonical ids)."""
    d = np.asarray(directions, np.float64).reshape(-1, 4).copy()
    d[:, 1] = np.where(d[:, 0] == 0, 0.0, np.mod(d[:, 1], 360.0))
    d[:, 3] = np.where(d[:, 2] == 0, 0.0, np.mod(d[:, 3], 360.0))
    r = d[:, [2, 3, 0, 1]]
    swap = np.zeros(len(d), bool)
    undecided = np.ones(len(d), bool)
    for k in range(4):
        lt, gt = r[:, k] < d[:, k], r[:, k] > d[:, k]
        swap |= undecided & lt
        undecided &= ~(lt | gt)
    return np.where(swap[:, None], r, d)


_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _splitmix(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser (uint64 -> uint64), a counter-based hash: noise depends only on
    its inputs, never on how many draws came before."""
    with np.errstate(over="ignore"):
        x = (x + np.uint64(0x9E3779B97F4A7C15)) & _M64
        x = ((x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _M64
        x = ((x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _M64
        return x ^ (x >> np.uint64(31))


def _uniform(h: np.ndarray) -> np.ndarray:
    """(0, 1) doubles from the top 53 bits of uint64 hashes."""
    return ((h >> np.uint64(11)).astype(np.float64) + 0.5) / float(1 << 53)


def _pair_hash(h0: np.ndarray, canon: np.ndarray) -> np.ndarray:
    """(B,) uint64: ``h0`` hashed with each sample, its canonical pair quantised to 1e-6
    degrees."""
    q = np.rint(np.asarray(canon, np.float64) * 1e6).astype(np.int64).view(np.uint64)
    with np.errstate(over="ignore"):
        h = _splitmix(np.broadcast_to(h0, (len(q),)).astype(np.uint64))
        for k in range(4):
            h = _splitmix(h ^ q[:, k])
    return h


def noise_normals(seed: int, canon: np.ndarray) -> np.ndarray:
    """Standard normals (B, 3), a deterministic function of (seed, sample): the sample is
    its canonical pair quantised to 1e-6 degrees (Box-Muller on splitmix64 hashes)."""
    h = _pair_hash(np.uint64(seed & 0xFFFFFFFFFFFFFFFF), canon)
    out = np.empty((len(h), 3))
    with np.errstate(over="ignore"):
        for c in range(3):
            u1 = _uniform(_splitmix(h + np.uint64(2 * c + 1)))
            u2 = _uniform(_splitmix(h + np.uint64(2 * c + 2)))
            out[:, c] = np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)
    return out


_FAULT_DOMAIN = np.uint64(0xFA017FA017FA017F)  # fault draws never coincide with noise draws


def fault_hashes(fault_seed: int, canon: np.ndarray, attempts: np.ndarray, kind: str) -> np.ndarray:
    """(B,) uint64 hashes of (fault seed, sample, attempt, fault kind): a fault depends on
    which sample is measured for the how-many-th time, never on the requests before it."""
    h0 = np.uint64(fault_seed & 0xFFFFFFFFFFFFFFFF) ^ _FAULT_DOMAIN
    h = _pair_hash(h0, canon)
    with np.errstate(over="ignore"):
        salt = np.uint64(list(FAULT_KINDS).index(kind) + 1) * np.uint64(0x9E3779B97F4A7C15)
        h = _splitmix(h ^ salt)
        return _splitmix(h + np.asarray(attempts, np.uint64))


def parse_faults(spec: str) -> dict[str, float]:
    """``"timeout:0.05,drop:0.02,nan:0.01,negative:0.01"`` -> {kind: probability}."""
    out: dict[str, float] = {}
    for part in filter(None, (s.strip() for s in spec.split(","))):
        kind, _, p = part.partition(":")
        if kind not in FAULT_KINDS:
            raise DeviceURIError(f"fault kind {kind!r} is unknown; allowed: {', '.join(FAULT_KINDS)}")
        try:
            prob = float(p)
        except ValueError:
            raise DeviceURIError(f"fault {part!r}: probability {p!r} is not a number") from None
        if not 0.0 <= prob <= 1.0:
            raise DeviceURIError(f"fault {part!r}: probability must be in [0, 1]")
        out[kind] = prob
    return out


class SimulatedDevice:
    """A device whose measurement is the evaluation of a BRDF.

    Args:
        material: a library material name, a material .toml or a measured .bsdf file.
        noise: relative noise σ: each channel is multiplied by (1 + σ z), z standard
            normal, a deterministic function of (seed, physical sample), then clipped at 0
            (a radiometer reports no negative radiance; negative readings are a fault).
        seed: noise seed.
        latency: seconds each request takes (really slept).
        faults: {kind: probability per request (timeout, drop) or per reading (nan,
            negative, inf, huge, status)}; kinds in :data:`FAULT_KINDS`.
        fault_seed: seed of the fault draws. Each draw is a function of (fault seed, sample,
            attempt: how many times this device measured that sample before, kind), so
            retries of a sample draw independent faults and a run's faults do not depend on
            where a session began. Without a seed every instance draws its own (a resumed
            run meets new faults, and a fault that beat every retry cannot recur forever);
            with one, the same seed gives the same faults for the same attempts.
        dead_after: after this many answered requests every request times out (an outage
            that outlasts the runner's retries).
        profile: if given, the device keeps a virtual clock by this profile (seconds of
            moves, settling and exposure), read with :meth:`clock`.
    """

    def __init__(self, material: str, noise: float = 0.0, seed: int = 0, latency: float = 0.0,
                 faults: dict[str, float] | None = None, fault_seed: int | None = None,
                 dead_after: int | None = None, profile: DeviceProfile | None = None):
        from slicejax.io.sources import resolve

        src = resolve(bsdf=material) if str(material).endswith(".bsdf") else resolve(material=material)
        self.material = src.name
        self._brdf = src.brdf
        self.noise = float(noise)
        self.seed = int(seed)
        self.latency = float(latency)
        self.faults = dict(faults or {})
        self.dead_after = dead_after
        self.profile = profile
        self.fault_seed = int.from_bytes(os.urandom(8), "little") if fault_seed is None else int(fault_seed)
        self._attempts: dict[bytes, int] = {}  # sample (quantised canonical pair) -> measurements
        self._open = False
        self._answered = 0
        self._injected = dict.fromkeys(FAULT_KINDS, 0)
        self._injected["outage"] = 0
        self._clock = 0.0
        self._pos = list(profile.home) if profile else [0.0] * 4

    def open(self) -> dict:
        self._open = True
        return {"device": "simulated", "material": self.material, "noise": self.noise,
                "seed": self.seed, "protocol": PROTOCOL_VERSION}

    def close(self) -> None:
        self._open = False

    def clock(self) -> float | None:
        """Seconds on the virtual clock (None without a profile)."""
        return self._clock if self.profile else None

    def stats(self) -> dict:
        """Faults injected so far, by kind, and requests answered."""
        return {"faults_injected": dict(self._injected), "requests_answered": self._answered}

    def clean_values(self, directions) -> np.ndarray:
        """Noise-free values (B, 3) at the physical samples of ``directions``, 1/sr.

        Always evaluated in padded blocks of :data:`EVAL_BLOCK` pairs: XLA computes a lone
        pair and a pair inside a vector-width block with different instructions (the last
        bits differ), so a fixed block makes a sample's value independent of the requests it
        arrives in (one at a time, in batches, over TCP).
        """
        from slicejax.brdf import evaluate

        c = canonical_pairs(directions)
        b = len(c)
        size = -(-max(b, 1) // EVAL_BLOCK) * EVAL_BLOCK
        pad = np.concatenate([c, np.zeros((size - b, 4))]) if size > b else c
        return np.asarray(evaluate(self._brdf, pad, chunk=EVAL_BLOCK)[:b], np.float64)

    def _advance_clock(self, directions) -> None:
        # Independent scalar implementation of the profile's physics (the planner's is
        # vectorised in profile.py); tests compare the two.
        p = self.profile
        for d in directions:
            target = [float(x) for x in d]
            if target[0] == 0.0:
                target[1] = self._pos[1]  # azimuth meaningless at theta = 0: stay put
            if target[2] == 0.0:
                target[3] = self._pos[3]
            slowest = 0.0
            moved = False
            for k, ax in enumerate(p.axes):
                dist = abs(target[k] - self._pos[k])
                if ax.continuous:
                    dist = math.fmod(dist, 360.0)
                    dist = min(dist, 360.0 - dist)
                if dist > 0.0:
                    moved = True
                    ramp = ax.speed_deg_s / ax.accel_deg_s2  # seconds to reach top speed
                    ramp_deg = ax.accel_deg_s2 * ramp * ramp  # degrees to ramp up and down
                    if dist >= ramp_deg:
                        t = 2.0 * ramp + (dist - ramp_deg) / ax.speed_deg_s
                    else:
                        t = 2.0 * math.sqrt(dist / ax.accel_deg_s2)
                    slowest = max(slowest, t)
            self._clock += slowest + (p.settle_s if moved else 0.0) + p.sample_s
            self._pos = target

    def _count_attempts(self, canon: np.ndarray) -> np.ndarray:
        """(B,) how many times each sample was measured before (then counts this one)."""
        q = np.rint(canon * 1e6).astype(np.int64)
        out = np.empty(len(q), np.int64)
        for i, row in enumerate(q):
            key = row.tobytes()
            out[i] = self._attempts.get(key, 0)
            self._attempts[key] = out[i] + 1
        return out

    def measure(self, directions) -> Reading:
        if not self._open:
            raise DeviceDisconnected("simulated device is not open")
        d = np.asarray(directions, np.float64).reshape(-1, 4)
        if self.latency > 0:
            time.sleep(self.latency)
        if self.dead_after is not None and self._answered >= self.dead_after:
            self._injected["outage"] += 1
            raise DeviceTimeout(f"simulated outage after {self.dead_after} requests")
        f = self.faults
        canon = canonical_pairs(d)
        attempts = self._count_attempts(canon)

        def hit(kind: str) -> np.ndarray:
            u = _uniform(fault_hashes(self.fault_seed, canon, attempts, kind))
            return u < f[kind]

        for kind in ("timeout", "drop"):
            # per request: the request fails when any of its pairs draws the fault, with the
            # per-pair probability chosen so that a request fails with probability p
            if f.get(kind, 0):
                p_pair = 1.0 - (1.0 - f[kind]) ** (1.0 / len(d))
                u = _uniform(fault_hashes(self.fault_seed, canon, attempts, kind))
                if np.any(u < p_pair):
                    self._injected[kind] += 1
                    if kind == "timeout":
                        raise DeviceTimeout("simulated timeout")
                    self._open = False
                    raise DeviceDisconnected("simulated dropped connection")
        v = self.clean_values(d)
        if self.noise > 0:
            v = np.maximum(v * (1.0 + self.noise * noise_normals(self.seed, canon)), 0.0)
        status = np.zeros(len(d), np.int64)
        for kind in ("nan", "negative", "inf", "huge", "status"):
            if f.get(kind, 0):
                m = hit(kind)
                self._injected[kind] += int(m.sum())
                if kind == "nan":
                    v[m] = np.nan
                elif kind == "negative":
                    v[m] = -(np.abs(v[m]) + 1e-3)
                elif kind == "inf":
                    v[m] = np.inf
                elif kind == "huge":
                    v[m] = 1e300
                else:
                    status[m] = 1
        if self.profile is not None:
            self._advance_clock(d)
        self._answered += 1
        return Reading(v, status)


# --------------------------------------------------------------------------- TCP client


def fmt_float(x: float) -> str:
    """Shortest text that reads back as the same double ('nan', 'inf' included)."""
    return repr(float(x))


MAX_TIMEOUT_S = 1e9  # larger socket timeouts overflow the platform's time_t


def check_seconds(name: str, value, strict: bool = True) -> float:
    """``value`` as seconds: finite, > 0 (>= 0 unless ``strict``) and at most
    :data:`MAX_TIMEOUT_S`; ValueError naming ``name`` otherwise."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}={value!r} is not a number (seconds)") from None
    if not (math.isfinite(x) and (x > 0 if strict else x >= 0) and x <= MAX_TIMEOUT_S):
        raise ValueError(f"{name}={value!r} must be {'>' if strict else '>='} 0 and at most "
                         f"{MAX_TIMEOUT_S:g} (finite seconds)")
    return x


class TcpDevice:
    """Client of the slicejax line protocol (docs/device-protocol.md).

    Args:
        host, port: where the device server listens (port 1..65535).
        timeout: read timeout: seconds to wait for the whole answer to one request (or
            for the device to take the request) before giving up on the connection (the
            runner then reconnects and retries).
        connect_timeout: seconds to wait for the connection and then for the greeting.

    Raises (from the methods): :class:`DeviceTimeout` (a timeout expired; the message
    names which one and its value), :class:`DeviceDisconnected` (connection refused,
    closed or reset, or the device is busy with another client) and
    :class:`DeviceProtocolError` (the peer's answer breaks the protocol).
    """

    def __init__(self, host: str, port: int, timeout: float = 60.0, connect_timeout: float = 5.0):
        if not host:
            raise ValueError("TcpDevice needs a host")
        if not 1 <= int(port) <= 65535:
            raise ValueError(f"port {port!r} is outside 1..65535")
        self.host, self.port = str(host), int(port)
        self.timeout = check_seconds("timeout", timeout)
        self.connect_timeout = check_seconds("connect_timeout", connect_timeout)
        self._sock: socket.socket | None = None
        self._buf = bytearray()
        self.info: dict = {}

    @property
    def address(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"tcp://{host}:{self.port}"

    # -- plumbing
    def _drop(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
        self._sock, self._buf = None, bytearray()

    def _expired(self, what: str, connect: bool) -> DeviceTimeout:
        self._drop()
        if connect:
            return DeviceTimeout(f"{self.address}: connect timeout: no {what} within connect_timeout="
                                 f"{self.connect_timeout:g} s (is the device serving another client?)")
        return DeviceTimeout(f"{self.address}: read timeout: no {what} within timeout={self.timeout:g} s")

    def _readline(self, deadline: float, what: str, connect: bool = False) -> str:
        # bounded: at most MAX_LINE bytes, until the deadline
        while True:
            i = self._buf.find(b"\n")
            if i >= 0:
                line = bytes(self._buf[:i])
                del self._buf[: i + 1]
                return line.decode("utf-8", "replace").strip()
            if len(self._buf) > MAX_LINE:
                self._drop()
                raise DeviceProtocolError(f"{self.address}: the device sent a line longer than {MAX_LINE} bytes")
            left = deadline - time.monotonic()
            if left <= 0:
                raise self._expired(what, connect)
            try:
                self._sock.settimeout(left)
                chunk = self._sock.recv(65536)
            except TimeoutError:
                raise self._expired(what, connect) from None
            except OSError as e:
                self._drop()
                raise DeviceDisconnected(f"{self.address}: {e.strerror or e}") from None
            if not chunk:
                self._drop()
                raise DeviceDisconnected(f"{self.address}: connection closed by the device (waiting for {what})")
            self._buf += chunk

    def _send(self, text: str, what: str) -> None:
        if self._sock is None:
            raise DeviceDisconnected(f"{self.address}: not connected")
        if self._buf:
            # bytes before any request: the device answered more than was asked; the
            # next answer could not be matched to its request
            n = len(self._buf)
            self._drop()
            raise DeviceProtocolError(f"{self.address}: the device sent {n} bytes nobody asked for")
        try:
            self._sock.settimeout(self.timeout)
            self._sock.sendall(text.encode())
        except TimeoutError:
            raise self._expired(f"room to send {what} (the device does not read)", False) from None
        except OSError as e:
            self._drop()
            raise DeviceDisconnected(f"{self.address}: {e.strerror or e}") from None

    def _check_err(self, line: str) -> None:
        if line.startswith("ERR"):
            parts = line.split(None, 2)
            code = parts[1] if len(parts) > 1 else "unknown"
            msg = parts[2][:200] if len(parts) > 2 else ""
            if code == "timeout":
                raise DeviceTimeout(f"{self.address}: the device timed out: {msg or 'timeout'}")
            if code in ("version", "bad-request"):
                raise DeviceProtocolError(f"device refused the request: {code[:40]} {msg}")
            raise DeviceError(f"{self.address}: device error {code[:40]}: {msg}")

    # -- protocol
    def open(self) -> dict:
        self._drop()
        try:
            self._sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout)
        except TimeoutError:
            raise DeviceTimeout(f"{self.address}: connect timeout: no connection within connect_timeout="
                                f"{self.connect_timeout:g} s") from None
        except OSError as e:
            raise DeviceDisconnected(f"{self.address}: cannot connect ({e.strerror or e})") from None
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        greet = self._readline(time.monotonic() + self.connect_timeout, "greeting", connect=True)
        parts = greet.split(None, 2)
        if parts[:2] == ["ERR", "busy"]:
            self._drop()
            raise DeviceDisconnected(f"{self.address}: device busy ({parts[2][:100] if len(parts) > 2 else ''})")
        if len(parts) < 2 or parts[0] != GREETING:
            self._drop()
            raise DeviceProtocolError(f"{self.address}: not a slicejax device (greeting {greet[:60]!r})")
        if parts[1] != str(PROTOCOL_VERSION):
            self._drop()
            raise DeviceProtocolError(f"{self.address}: protocol version {parts[1][:20]!r}, "
                                      f"this client speaks {PROTOCOL_VERSION}")
        try:
            info = json.loads(parts[2]) if len(parts) > 2 else {}
        except json.JSONDecodeError:
            info = None
        self.info = info if isinstance(info, dict) else {"greeting": parts[2]}
        return {**self.info, "device": "tcp", "host": self.host, "port": self.port}

    def measure(self, directions) -> Reading:
        d = np.asarray(directions, np.float64).reshape(-1, 4)
        if not 0 < len(d) <= MAX_BATCH:
            raise ValueError(f"a request holds 1..{MAX_BATCH} pairs, got {len(d)}")
        lines = [f"MEASURE {len(d)}"] + [" ".join(fmt_float(x) for x in row) for row in d]
        self._send("\n".join(lines) + "\n", f"MEASURE {len(d)}")
        deadline = time.monotonic() + self.timeout
        what = f"answer to MEASURE {len(d)}"
        head = self._readline(deadline, what)
        self._check_err(head)
        parts = head.split()
        if len(parts) != 2 or parts[0] != "OK" or parts[1] != str(len(d)):
            self._drop()
            raise DeviceProtocolError(f"{self.address}: expected 'OK {len(d)}', got {head[:60]!r}")
        vals = np.empty((len(d), 3))
        status = np.empty(len(d), np.int64)
        for i in range(len(d)):
            f = self._readline(deadline, what).split()
            try:
                if len(f) != 4:
                    raise ValueError
                status[i] = int(f[0])
                vals[i] = [float(x) for x in f[1:]]
            except (ValueError, OverflowError):
                self._drop()
                raise DeviceProtocolError(
                    f"{self.address}: bad value line {i + 1} {' '.join(f)[:60]!r} "
                    "(expected: status r g b)") from None
        return Reading(vals, status)

    def _query(self, cmd: str) -> str:
        self._send(f"{cmd}\n", cmd)
        line = self._readline(time.monotonic() + self.timeout, f"answer to {cmd}")
        self._check_err(line)
        return line.split(None, 1)[1]

    def clock(self) -> float | None:
        """The device's virtual clock (seconds), None when it keeps none (or is not there)."""
        try:
            v = float(self._query("CLOCK"))
        except (DeviceError, DeviceProtocolError, IndexError, ValueError):
            return None
        return None if math.isnan(v) else v

    def stats(self) -> dict:
        try:
            out = json.loads(self._query("STATS"))
        except (DeviceError, DeviceProtocolError, IndexError, ValueError):
            return {}
        return out if isinstance(out, dict) else {}

    def close(self) -> None:
        if self._sock is not None:
            try:
                self._sock.settimeout(min(1.0, self.timeout))
                self._sock.sendall(b"QUIT\n")
            except OSError:
                pass
        self._drop()


# --------------------------------------------------------------------------- URIs

_SIM_PARAMS = {
    "noise": "relative noise sigma >= 0",
    "seed": "noise seed (integer)",
    "latency": "seconds per request >= 0",
    "faults": f"kind:probability,... with kinds {', '.join(FAULT_KINDS)}",
    "fault_seed": "seed of the fault draws (integer)",
    "dead_after": "requests answered before an outage (integer)",
    "profile": "device profile TOML: keep a virtual clock by it",
}
_TCP_PARAMS = {"timeout": f"read timeout, seconds in (0, {MAX_TIMEOUT_S:g}]",
               "connect_timeout": f"seconds in (0, {MAX_TIMEOUT_S:g}]"}
URI_FORMS = ("sim:MATERIAL[?noise=σ&seed=s&latency=S&faults=...] or "
             "tcp://HOST:PORT[?timeout=S&connect_timeout=S] or driver:MODULE.CLASS[?params]")


def _params(uri: str, query: str, allowed: dict) -> dict:
    out = {}
    for k, v in parse_qsl(query, keep_blank_values=True, strict_parsing=False):
        if k not in allowed:
            raise DeviceURIError(f"device {uri!r}: unknown parameter {k!r}; allowed: {', '.join(allowed)}")
        if k in out:
            raise DeviceURIError(f"device {uri!r}: parameter {k!r} given twice")
        out[k] = v
    return out


def _num(uri, k, v, typ=float, lo=0.0, strict=False):
    try:
        x = typ(v)
    except (ValueError, OverflowError):
        raise DeviceURIError(f"device {uri!r}: {k}={v!r} is not {'an integer' if typ is int else 'a number'}") from None
    if typ is float and not math.isfinite(x):
        raise DeviceURIError(f"device {uri!r}: {k}={v!r} is not finite")
    if lo is not None and ((x <= lo) if strict else (x < lo)):
        raise DeviceURIError(f"device {uri!r}: {k}={v!r} must be {'>' if strict else '>='} {lo:g}")
    return x


def _tcp_address(uri: str) -> tuple[str, int, str]:
    """(host, port, query) of ``tcp://HOST:PORT[?query]``; one-line DeviceURIError naming
    what is wrong otherwise."""
    expected = "expected tcp://HOST:PORT with a port in 1..65535"
    rest, _, query = uri[len("tcp://"):].partition("?")
    if "#" in rest or "#" in query:
        raise DeviceURIError(f"device {uri!r}: a fragment ('#...') is not allowed; {expected}")
    netloc, slash, path = rest.partition("/")
    if path:
        raise DeviceURIError(f"device {uri!r}: a path ({'/' + path!r}) is not allowed; {expected}")
    if "@" in netloc:
        raise DeviceURIError(f"device {uri!r}: user information ('...@') is not allowed; {expected}")
    if netloc.startswith("["):  # [IPv6]:port
        host, close, port = netloc[1:].partition("]")
        if not close or (port and not port.startswith(":")):
            raise DeviceURIError(f"device {uri!r}: bad [IPv6] host; {expected}")
        has_port, port = bool(port), port[1:]
    else:
        host, colon, port = netloc.rpartition(":")
        if not colon:
            host, has_port = netloc, False
        else:
            has_port = True
    if not host:
        raise DeviceURIError(f"device {uri!r}: no host; {expected}")
    if not all(c.isprintable() and not c.isspace() for c in host):
        raise DeviceURIError(f"device {uri!r}: the host has spaces or control characters; {expected}")
    if not has_port or not port:
        raise DeviceURIError(f"device {uri!r}: no port; {expected}")
    if not (port.isascii() and port.isdigit()):
        raise DeviceURIError(f"device {uri!r}: port {port[:20]!r} is not a number; {expected}")
    if not 1 <= int(port) <= 65535:
        raise DeviceURIError(f"device {uri!r}: port {int(port)} is outside 1..65535; {expected}")
    return host, int(port), query


def _seconds(uri: str, k: str, v: str) -> float:
    try:
        return check_seconds(k, v)
    except ValueError as e:
        raise DeviceURIError(f"device {uri!r}: {e}") from None


def from_uri(uri: str):
    """The device a URI names (not yet opened).

    Raises:
        DeviceURIError: unknown scheme, bad host/port or parameter (one line, listing what
            is allowed).
        slicejax.io.sources.SourceError: the material of a ``sim:`` URI is unknown.
    """
    uri = str(uri).strip()
    if uri.startswith("sim:"):
        rest = uri[4:]
        name, _, query = rest.partition("?")
        if not name:
            raise DeviceURIError(f"device {uri!r}: no material; expected {URI_FORMS}")
        p = _params(uri, query, _SIM_PARAMS)
        profile = None
        if "profile" in p:
            from slicejax.io.device_profile import ProfileError, load_profile

            try:
                profile = load_profile(p["profile"])
            except ProfileError as e:
                raise DeviceURIError(f"device {uri!r}: {e}") from None
        return SimulatedDevice(
            name,
            noise=_num(uri, "noise", p.get("noise", "0")),
            seed=_num(uri, "seed", p.get("seed", "0"), int, 0),
            latency=_num(uri, "latency", p.get("latency", "0")),
            faults=parse_faults(p.get("faults", "")),
            fault_seed=_num(uri, "fault_seed", p["fault_seed"], int, 0) if "fault_seed" in p else None,
            dead_after=_num(uri, "dead_after", p["dead_after"], int, 0) if "dead_after" in p else None,
            profile=profile,
        )
    if uri.startswith("tcp://"):
        host, port, query = _tcp_address(uri)
        p = _params(uri, query, _TCP_PARAMS)
        return TcpDevice(host, port, timeout=_seconds(uri, "timeout", p.get("timeout", "60")),
                         connect_timeout=_seconds(uri, "connect_timeout", p.get("connect_timeout", "5")))
    if uri.startswith("driver:"):
        from slicejax.runner.drivers import driver_from_uri  # lazy: only driver: URIs need it

        return driver_from_uri(uri)
    raise DeviceURIError(f"unknown device URI {uri!r}; expected {URI_FORMS}")
