"""The base class of instrument drivers: the device protocol of the runner
(``open``/``measure``/``close``, docs/device-protocol.md) on top of four instrument
methods a lab writes for its gonioreflectometer (docs/driver.md).

A driver subclasses :class:`InstrumentDriver` and implements

* :meth:`~InstrumentDriver.identify` -> dict: ask the instrument who it is; raise
  :class:`~slicejax.runner.devices.DeviceProtocolError` when it is not the expected one;
* :meth:`~InstrumentDriver.home`: reference the axes (called on every open unless
  ``home_on_open`` is False);
* :meth:`~InstrumentDriver.move_to` ``(theta_i, phi_i, theta_v, phi_v)``: go there, degrees,
  return when the axes have settled;
* :meth:`~InstrumentDriver.read_rgb` -> ``((r, g, b), status)``: one reading in 1/sr, status 0
  when the instrument considers it good;

using :meth:`~InstrumentDriver.query` to talk: it writes a command, reads the answer
line, parses it, and retries a lost or garbled answer a few times before giving up with the
runner's error (the runner then closes, waits, reopens and repeats the whole request).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TypeVar

import numpy as np

from slicejax.runner.device_types import (
    DeviceError,
    DeviceProtocolError,
    DeviceTimeout,
    DeviceURIError,
    Reading,
)
from slicejax.runner.drivers.transport import SerialTransport, Transport, VisaTransport

__all__ = ["InstrumentDriver", "GarbledReply", "InstrumentError"]

T = TypeVar("T")


class GarbledReply(DeviceError):
    """An answer line that does not parse (line noise); retried, then the runner reopens."""


class InstrumentError(DeviceProtocolError):
    """The instrument refused a command (limit switch, bad argument): retrying will not
    help, the run stops."""


class InstrumentDriver:
    """Device-protocol adapter for a line-based instrument. Subclass it (docs/driver.md).

    Args:
        transport: the link (:class:`~slicejax.runner.drivers.transport.SerialTransport`,
            :class:`~slicejax.runner.drivers.transport.VisaTransport`, or
            :class:`~slicejax.runner.drivers.transport.FakeTransport` in tests).
        timeout: seconds to wait for an answer line (:attr:`move_timeout` for moves).
        retries: how many times :meth:`query` repeats a command whose answer was lost or
            garbled before raising (the runner's own retries, with reopening, come on top).
        home_on_open: home the axes on every :meth:`open` (after a reconnect too).

    Class attributes a subclass may set: :attr:`timeout`, :attr:`move_timeout`,
    :attr:`retries`, :attr:`home_on_open` (defaults), :attr:`params` (extra URI parameters
    its :meth:`from_params` accepts, name -> help).
    """

    timeout: float = 10.0
    move_timeout: float = 120.0
    retries: int = 2
    home_on_open: bool = True
    params: dict[str, str] = {}

    def __init__(self, transport: Transport, *, timeout: float | None = None, retries: int | None = None,
                 home_on_open: bool | None = None):
        if not isinstance(transport, Transport):
            raise TypeError(f"transport must be a Transport, got {type(transport).__name__}")
        self.transport = transport
        if timeout is not None:
            t = float(timeout)
            if not (math.isfinite(t) and t > 0):
                raise ValueError(f"timeout={timeout!r} must be finite seconds > 0")
            self.timeout = t
        if retries is not None:
            if int(retries) < 0:
                raise ValueError(f"retries={retries!r} must be >= 0")
            self.retries = int(retries)
        if home_on_open is not None:
            self.home_on_open = bool(home_on_open)
        self.info: dict = {}
        self.counters = {"requests": 0, "moves": 0, "readings": 0, "timeouts": 0, "garbled": 0}

    # -- what a lab implements
    def identify(self) -> dict:
        """Ask the instrument who it is; return a description (it goes into the journal's
        ``device_info``). Raise DeviceProtocolError for an unexpected instrument."""
        raise NotImplementedError

    def home(self) -> None:
        """Reference the axes. The default does nothing (an instrument that needs no homing)."""

    def move_to(self, theta_i: float, phi_i: float, theta_v: float, phi_v: float) -> None:
        """Move to the direction pair (degrees) and return when settled."""
        raise NotImplementedError

    def read_rgb(self) -> tuple[tuple[float, float, float], int]:
        """One reading at the current position: ((r, g, b) in 1/sr, status; 0 = good)."""
        raise NotImplementedError

    # -- talking to the instrument
    def query(self, command: str, parse: Callable[[str], T] = str, *, timeout: float | None = None) -> T:
        """Write ``command``, read one answer line and return ``parse(line)``.

        ``parse`` raises ValueError for a line it does not understand (a garbled answer),
        or :class:`InstrumentError` for a refusal. A lost (timed-out) or garbled answer is
        retried :attr:`retries` times, after discarding stale input; then the last
        :class:`~slicejax.runner.devices.DeviceTimeout` or :class:`GarbledReply` is raised.
        A dropped link (DeviceDisconnected) is raised at once. Commands must therefore be
        idempotent (absolute moves, readings), as the runner repeats requests too.
        """
        wait = self.timeout if timeout is None else timeout
        last: DeviceError | None = None
        for attempt in range(self.retries + 1):
            if attempt:
                self.transport.reset_input()
            self.transport.write_line(command)
            try:
                line = self.transport.read_line(wait)
            except DeviceTimeout as e:
                self.counters["timeouts"] += 1
                last = DeviceTimeout(f"{self.name}: no answer to {command!r} within {wait:g} s ({e})")
                continue
            try:
                return parse(line)
            except (ValueError, IndexError):
                self.counters["garbled"] += 1
                last = GarbledReply(f"{self.name}: garbled answer to {command!r}: {line[:60]!r}")
        raise last

    # -- ready-made answer parsers
    @staticmethod
    def refused(line: str, prefix: str = "ERR") -> None:
        """Raise :class:`InstrumentError` when ``line`` is a refusal (starts with ``prefix``)."""
        if line.startswith(prefix):
            raise InstrumentError(f"the instrument refused: {line[:120]}")

    @classmethod
    def expect(cls, want: str) -> Callable[[str], str]:
        """A parser accepting exactly ``want`` (a refusal raises InstrumentError)."""
        def parse(line: str) -> str:
            cls.refused(line)
            if line != want:
                raise ValueError(line)
            return line
        return parse

    @classmethod
    def expect_prefix(cls, prefix: str) -> Callable[[str], str]:
        """A parser accepting a line starting with ``prefix``; returns the rest."""
        def parse(line: str) -> str:
            cls.refused(line)
            if not line.startswith(prefix):
                raise ValueError(line)
            return line[len(prefix):]
        return parse

    @property
    def name(self) -> str:
        return type(self).__name__

    # -- the device protocol the runner calls
    def open(self) -> dict:
        self.transport.open()
        try:
            self.info = dict(self.identify())
            if self.home_on_open:
                self.home()
        except BaseException:
            self.transport.close()
            raise
        cls = type(self)
        return {**self.info, "device": "driver", "driver": f"{cls.__module__}.{cls.__qualname__}",
                "transport": self.transport.name}

    def measure(self, directions) -> Reading:
        d = np.asarray(directions, np.float64).reshape(-1, 4)
        self.counters["requests"] += 1
        values = np.empty((len(d), 3))
        status = np.zeros(len(d), np.int64)
        for k, (ti, pi, tv, pv) in enumerate(d):
            self.move_to(float(ti), float(pi), float(tv), float(pv))
            self.counters["moves"] += 1
            rgb, st = self.read_rgb()
            self.counters["readings"] += 1
            values[k] = np.asarray(rgb, np.float64).reshape(3)
            status[k] = int(st)
        return Reading(values, status)

    def close(self) -> None:
        self.transport.close()

    def clock(self) -> float | None:
        return None

    def stats(self) -> dict:
        return dict(self.counters)

    # -- construction from a URI: driver:MODULE.CLASS?params
    @classmethod
    def from_params(cls, params: dict[str, str]) -> InstrumentDriver:
        """The driver a ``driver:`` URI's parameters describe. The transport is one of
        ``port=`` (serial; with ``baud=``) or ``resource=`` (VISA; with ``backend=``);
        ``timeout=`` and ``retries=`` override the class defaults, ``home=0`` skips homing.
        A subclass with its own parameters (listed in :attr:`params`) overrides this and
        calls :meth:`transport_from_params` and :meth:`options_from_params`."""
        return cls(cls.transport_from_params(params), **cls.options_from_params(params))

    BASE_PARAMS = {"port": "serial port (pyserial)", "baud": "serial baud rate (default 9600)",
                   "resource": "VISA resource name (pyvisa)", "backend": "pyvisa backend, e.g. @py",
                   "timeout": "seconds per answer line", "retries": "retries of a lost or garbled answer",
                   "home": "1 (default) to home on every open, 0 not to"}

    @classmethod
    def transport_from_params(cls, params: dict[str, str]) -> Transport:
        if ("port" in params) == ("resource" in params):
            raise DeviceURIError(f"{cls.__name__}: give exactly one of port= (serial) or resource= (VISA)")
        if "port" in params:
            try:
                baud = int(params.get("baud", "9600"))
            except ValueError:
                raise DeviceURIError(f"{cls.__name__}: baud={params['baud']!r} is not an integer") from None
            return SerialTransport(params["port"], baud)
        return VisaTransport(params["resource"], backend=params.get("backend", ""))

    @classmethod
    def options_from_params(cls, params: dict[str, str]) -> dict:
        out = {}
        try:
            if "timeout" in params:
                out["timeout"] = float(params["timeout"])
            if "retries" in params:
                out["retries"] = int(params["retries"])
        except ValueError as e:
            raise DeviceURIError(f"{cls.__name__}: {e}") from None
        if "home" in params:
            if params["home"] not in ("0", "1"):
                raise DeviceURIError(f"{cls.__name__}: home={params['home']!r}; use 0 or 1")
            out["home_on_open"] = params["home"] == "1"
        return out
