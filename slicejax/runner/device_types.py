"""The runner's device vocabulary: the errors a device raises and what it returns. Below both
the built-in devices (:mod:`slicejax.runner.devices`) and lab drivers
(:mod:`slicejax.runner.drivers`), so neither imports the other's module for them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slicejax.errors import DeviceError, SlicejaxError, UsageError

__all__ = ["DeviceError", "DeviceTimeout", "DeviceDisconnected", "DeviceProtocolError", "DeviceURIError",
           "Reading"]


class DeviceTimeout(DeviceError):
    """The device did not answer in time."""


class DeviceDisconnected(DeviceError):
    """The connection to the device is gone."""


class DeviceProtocolError(SlicejaxError):
    """The peer does not speak this protocol (version); retrying will not help."""


class DeviceURIError(UsageError):
    """A device URI that names no known device or has bad parameters (one line)."""


@dataclass(frozen=True)
class Reading:
    """What a device returns for a batch.

    Attributes:
        values: (B, 3) RGB in 1/sr, float64.
        status: (B,) int, 0 where the device considers the reading good.
    """

    values: np.ndarray
    status: np.ndarray
