"""A worked example driver: the made-up "ACME GONIO-4", a four-axis gonioreflectometer
with an RGB radiometer that speaks a line protocol over a serial port (docs/driver.md
walks through this file).

The instrument's (invented) manual:

=================================  ==============================================
request                            answer
=================================  ==============================================
``*IDN?``                          ``ACME,GONIO-4,<serial number>,<firmware>``
``HOME``                           ``OK HOMED`` once every axis found its switch
``MOVE <ti> <pi> <tv> <pv>``       ``OK AT <ti> <pi> <tv> <pv>`` (where it settled),
                                   or ``ERR RANGE <text>`` / ``ERR LIMIT <text>``
``READ?``                          ``RGB <r> <g> <b> <flag>`` (1/sr; flag 0 good,
                                   1 saturated, 2 lamp unstable)
=================================  ==============================================

Lines end in ``\\n``; numbers are decimal; theta in [0, 90], phi in [0, 360).

:class:`ExampleGoniometerSim` is that instrument in software (a responder for
:class:`~slicejax.runner.drivers.transport.FakeTransport`) whose readings are a library
material's values, so a plan can be acquired through the driver without hardware:
``--device "driver:slicejax.runner.drivers.example.ExampleGoniometer?fake=kurt-red-velvet"``.
"""

from __future__ import annotations

import math

import numpy as np

from slicejax.runner.device_types import DeviceDisconnected, DeviceProtocolError, DeviceURIError
from slicejax.runner.drivers.base import InstrumentDriver
from slicejax.runner.drivers.transport import FakeTransport

__all__ = ["ExampleGoniometer", "ExampleGoniometerSim"]


def _num(x: float) -> str:
    return repr(float(x))  # shortest round-trip: the instrument sees the planned angle exactly


class ExampleGoniometer(InstrumentDriver):
    """Driver of the ACME GONIO-4 (see the module's docstring for its protocol)."""

    timeout = 5.0  # the radiometer answers READ? within a second or two
    move_timeout = 120.0  # a full azimuth turn with settling
    tolerance_deg = 0.01  # an axis that settles farther off lost steps
    params = {"fake": "simulate the instrument with this material (no hardware)"}

    def identify(self) -> dict:
        def parse(line: str) -> dict:
            vendor, model, serial, firmware = line.split(",")  # ValueError: garbled, retried
            return {"vendor": vendor, "model": model, "serial": serial, "firmware": firmware}

        info = self.query("*IDN?", parse)
        if (info["vendor"], info["model"]) != ("ACME", "GONIO-4"):
            raise DeviceProtocolError(f"not an ACME GONIO-4: {info['vendor']} {info['model']}")
        return info

    def home(self) -> None:
        self.query("HOME", self.expect("OK HOMED"), timeout=self.move_timeout)

    def move_to(self, theta_i: float, phi_i: float, theta_v: float, phi_v: float) -> None:
        target = (theta_i, phi_i % 360.0, theta_v, phi_v % 360.0)
        cmd = "MOVE " + " ".join(_num(x) for x in target)
        at = self.query(cmd, self._parse_at, timeout=self.move_timeout)
        off = [abs(a - t) for a, t in zip(at, target)]
        off[1], off[3] = (min(o % 360.0, 360.0 - o % 360.0) for o in (off[1], off[3]))
        if max(off) > self.tolerance_deg:
            # lost steps: reopening homes the axes again, then the runner repeats the request
            raise DeviceDisconnected(f"{self.name}: settled at {at} instead of {target}")

    def read_rgb(self) -> tuple[tuple[float, float, float], int]:
        def parse(line: str):
            tag, r, g, b, flag = line.split()
            if tag != "RGB":
                raise ValueError(line)
            return (float(r), float(g), float(b)), int(flag)

        return self.query("READ?", parse)

    def _parse_at(self, line: str) -> tuple[float, ...]:
        self.refused(line)
        ok, at, *xs = line.split()
        if (ok, at) != ("OK", "AT") or len(xs) != 4:
            raise ValueError(line)
        return tuple(float(x) for x in xs)

    @classmethod
    def from_params(cls, params: dict[str, str]) -> ExampleGoniometer:
        if "fake" in params:
            if "port" in params or "resource" in params:
                raise DeviceURIError(f"{cls.__name__}: fake= replaces port=/resource=; give one")
            return cls(FakeTransport(ExampleGoniometerSim(params["fake"])), **cls.options_from_params(params))
        return super().from_params(params)


class ExampleGoniometerSim:
    """The ACME GONIO-4 in software: answers its protocol with a library material's
    noise-free values (the same as ``sim:MATERIAL``), one reading per position.

    Args:
        material: a library material name (or .toml / .bsdf), as for ``sim:``.
        serial: the serial number it reports.
    """

    def __init__(self, material: str, serial: str = "SIM-0001"):
        from slicejax.runner.devices import SimulatedDevice

        self._dev = SimulatedDevice(material)
        self.serial = serial
        self.position: tuple[float, ...] | None = None  # unknown until homed
        self.flags: dict[int, int] = {}  # reading number -> flag to report (fault tests)
        self.readings = 0

    def __call__(self, line: str) -> list[str]:
        cmd, *args = line.split()
        if cmd == "*IDN?":
            return [f"ACME,GONIO-4,{self.serial},1.0"]
        if cmd == "HOME":
            self.position = (0.0, 0.0, 0.0, 0.0)
            return ["OK HOMED"]
        if cmd == "MOVE":
            if self.position is None:
                return ["ERR LIMIT not homed"]
            try:
                x = tuple(float(a) for a in args)
            except ValueError:
                return ["ERR RANGE not a number"]
            if len(x) != 4 or not all(math.isfinite(v) for v in x):
                return ["ERR RANGE need four finite angles"]
            if not (0 <= x[0] <= 90 and 0 <= x[2] <= 90):
                return ["ERR RANGE theta outside [0, 90]"]
            self.position = x
            return ["OK AT " + " ".join(_num(v) for v in x)]
        if cmd == "READ?":
            if self.position is None:
                return ["ERR LIMIT not homed"]
            rgb = self._dev.clean_values(np.asarray([self.position]))[0]
            flag = self.flags.get(self.readings, 0)
            self.readings += 1
            return ["RGB " + " ".join(_num(v) for v in rgb) + f" {flag}"]
        return [f"ERR SYNTAX unknown command {cmd[:20]}"]
