"""Instrument drivers: the runner's device protocol over serial/VISA line transports.

* :mod:`~slicejax.runner.drivers.transport`: :class:`Transport` and its serial (pyserial),
  VISA (pyvisa) and fake (in-process, scripted, with injectable faults) implementations;
* :mod:`~slicejax.runner.drivers.base`: :class:`InstrumentDriver`, the class a lab
  subclasses (``identify``, ``home``, ``move_to``, ``read_rgb``);
* :mod:`~slicejax.runner.drivers.example`: a worked driver for a made-up goniometer and
  a software model of it.

A driver is named on the command line as ``driver:MODULE.CLASS[?params]``
(:func:`driver_from_uri`); docs/driver.md is the step-by-step guide.
"""

from __future__ import annotations

import importlib
import re
from urllib.parse import parse_qsl

from slicejax.runner.device_types import DeviceURIError
from slicejax.runner.drivers.base import GarbledReply, InstrumentDriver, InstrumentError
from slicejax.runner.drivers.transport import (
    FAKE_FAULTS,
    FakeTransport,
    MissingTransport,
    SerialTransport,
    Transport,
    TransportClosed,
    TransportTimeout,
    VisaTransport,
)

__all__ = ["FAKE_FAULTS", "FakeTransport", "GarbledReply", "InstrumentDriver", "InstrumentError",
           "MissingTransport", "SerialTransport", "Transport", "TransportClosed", "TransportTimeout",
           "VisaTransport", "driver_from_uri"]

_DOTTED = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)+")


def driver_from_uri(uri: str) -> InstrumentDriver:
    """The driver ``driver:MODULE.CLASS[?key=value&...]`` names (not yet opened): imports
    MODULE, checks that CLASS subclasses :class:`InstrumentDriver` and calls its
    ``from_params`` with the parameters.

    Raises:
        DeviceURIError: a malformed name, a module that does not import, a class that is
            not a driver, an unknown or repeated parameter, a missing transport package
            (one line each).
    """
    uri = str(uri).strip()
    name, _, query = uri[len("driver:"):].partition("?")
    if not _DOTTED.fullmatch(name):
        raise DeviceURIError(f"device {uri!r}: expected driver:MODULE.CLASS[?key=value&...] "
                             "(a dotted Python name)")
    mod_name, _, cls_name = name.rpartition(".")
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as e:
        raise DeviceURIError(f"device {uri!r}: cannot import {mod_name!r} ({e})") from None
    cls = getattr(mod, cls_name, None)
    if not (isinstance(cls, type) and issubclass(cls, InstrumentDriver)):
        raise DeviceURIError(f"device {uri!r}: {name!r} is not an InstrumentDriver subclass")
    allowed = {**InstrumentDriver.BASE_PARAMS, **cls.params}
    params: dict[str, str] = {}
    for k, v in parse_qsl(query, keep_blank_values=True):
        if k not in allowed:
            raise DeviceURIError(f"device {uri!r}: unknown parameter {k!r}; allowed: {', '.join(allowed)}")
        if k in params:
            raise DeviceURIError(f"device {uri!r}: parameter {k!r} given twice")
        params[k] = v
    try:
        return cls.from_params(params)
    except (MissingTransport, ValueError) as e:  # DeviceURIError is a ValueError
        raise DeviceURIError(f"device {uri!r}: {e}") from None
