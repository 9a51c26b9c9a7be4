"""Device profile files: the mechanics of a gonioreflectometer that travel and time are
estimated from (``slicejax/data/devices/*.toml``, linked from ``configs/devices``; the shipped
``generic-4axis.toml`` states its assumptions).

A profile has one axis per angle of a direction pair (theta_i, phi_i, theta_v, phi_v, all
degrees), each with a top speed (degrees/s), an acceleration (degrees/s^2) and whether it
rotates without limit (azimuths: the shorter way round), plus a settle time after every
move and a time per sample (exposure + readout), both in seconds. Plans and journals keep
a copy (:meth:`DeviceProfile.to_dict`, read back by :func:`profile_from_dict`); the travel
model that prices a profile's moves is :mod:`slicejax.runner.profile`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slicejax import data
from slicejax.errors import ConfigError
from slicejax.io import schema

__all__ = [
    "AXES",
    "ProfileError",
    "Axis",
    "DeviceProfile",
    "default_profile_path",
    "load_profile",
    "profile_from_dict",
]

AXES = ("theta_i", "phi_i", "theta_v", "phi_v")
DEFAULT_PROFILE = data.path("devices", "generic-4axis.toml")

_TOP_KEYS = {
    "name": "a non-empty string",
    "description": "a string",
    "settle_s": "seconds >= 0 after each move",
    "sample_s": "seconds >= 0 per sample",
    "home": "four axis positions in degrees",
    "axes": f"a table per axis: {', '.join(AXES)}",
}
_AXIS_KEYS = {
    "speed_deg_s": "top speed > 0, degrees/s",
    "accel_deg_s2": "acceleration > 0, degrees/s^2",
    "continuous": "true if the axis rotates without limit (takes the shorter way round)",
}


class ProfileError(ConfigError):
    """A device profile is unreadable or invalid; the message is one line."""


@dataclass(frozen=True)
class Axis:
    """One motor axis.

    Attributes:
        name: one of :data:`AXES`.
        speed_deg_s: top speed, degrees/s.
        accel_deg_s2: acceleration and deceleration, degrees/s^2.
        continuous: rotates without limit, so a move takes the shorter way round 360 degrees.
    """

    name: str
    speed_deg_s: float
    accel_deg_s2: float
    continuous: bool


@dataclass(frozen=True)
class DeviceProfile:
    """Mechanics of a device.

    Attributes:
        name: profile name.
        description: what device it describes.
        axes: the four axes in the order of :data:`AXES`.
        settle_s: settling time after a move, seconds.
        sample_s: exposure + readout per sample, seconds.
        home: (4,) axis positions at the start of an acquisition, degrees.
        path: the file it came from ("" when built in code).
    """

    name: str
    description: str
    axes: tuple[Axis, Axis, Axis, Axis]
    settle_s: float
    sample_s: float
    home: tuple[float, float, float, float]
    path: str = ""

    def to_dict(self) -> dict:
        """Plain-JSON form (as stored in plans and journals)."""
        return {
            "name": self.name,
            "description": self.description,
            "settle_s": self.settle_s,
            "sample_s": self.sample_s,
            "home": list(self.home),
            "axes": {a.name: {"speed_deg_s": a.speed_deg_s, "accel_deg_s2": a.accel_deg_s2,
                              "continuous": a.continuous} for a in self.axes},
            "path": self.path,
        }

    @property
    def speeds(self) -> np.ndarray:
        return np.array([a.speed_deg_s for a in self.axes])

    @property
    def accels(self) -> np.ndarray:
        return np.array([a.accel_deg_s2 for a in self.axes])

    @property
    def continuous(self) -> np.ndarray:
        return np.array([a.continuous for a in self.axes])


def default_profile_path() -> Path:
    return DEFAULT_PROFILE


def _number(where: str, key: str, v, lo: float, strict: bool) -> float:
    return schema.number(where, key, v, lo=lo, lo_open=strict, error=ProfileError)


def _unknown(where: str, got, allowed: dict) -> None:
    schema.unknown_keys(where, got, allowed, error=ProfileError)


def profile_from_dict(d, where: str = "device profile") -> DeviceProfile:
    """Validate a profile given as a dict (a parsed TOML file or a plan's copy).

    Raises:
        ProfileError: naming the bad key or value and what is allowed.
    """
    if not isinstance(d, dict):
        raise ProfileError(f"{where}: expected a table, got {type(d).__name__}")
    d = {k: v for k, v in d.items() if k != "path"}
    _unknown(where, d, _TOP_KEYS)
    missing = [k for k in _TOP_KEYS if k not in d and k not in ("description", "home")]
    if missing:
        raise ProfileError(f"{where}: missing {missing[0]!r} ({_TOP_KEYS[missing[0]]})")
    name = d["name"]
    if not isinstance(name, str) or not name:
        raise ProfileError(f"{where}: name = {name!r} must be a non-empty string")
    home = d.get("home", [0.0, 0.0, 0.0, 0.0])
    if not isinstance(home, list) or len(home) != 4:
        raise ProfileError(f"{where}: home = {home!r} must be four numbers (degrees)")
    home = tuple(_number(where, f"home[{i}]", h, -math.inf, False) for i, h in enumerate(home))
    axes_d = d["axes"]
    if not isinstance(axes_d, dict):
        raise ProfileError(f"{where}: axes must be a table per axis ({', '.join(AXES)})")
    _unknown(f"{where}: axes", axes_d, dict.fromkeys(AXES))
    axes = []
    for a in AXES:
        if a not in axes_d:
            raise ProfileError(f"{where}: missing axes.{a}")
        ad = axes_d[a]
        if not isinstance(ad, dict):
            raise ProfileError(f"{where}: axes.{a} must be a table")
        _unknown(f"{where}: axes.{a}", ad, _AXIS_KEYS)
        for k in ("speed_deg_s", "accel_deg_s2"):
            if k not in ad:
                raise ProfileError(f"{where}: missing axes.{a}.{k} ({_AXIS_KEYS[k]})")
        cont = ad.get("continuous", a.startswith("phi"))
        if not isinstance(cont, bool):
            raise ProfileError(f"{where}: axes.{a}.continuous = {cont!r} must be true or false")
        axes.append(Axis(a, _number(where, f"axes.{a}.speed_deg_s", ad["speed_deg_s"], 0, True),
                         _number(where, f"axes.{a}.accel_deg_s2", ad["accel_deg_s2"], 0, True),
                         cont))
    desc = d.get("description", "")
    if not isinstance(desc, str):
        raise ProfileError(f"{where}: description must be a string")
    return DeviceProfile(
        name=name, description=desc, axes=tuple(axes),
        settle_s=_number(where, "settle_s", d["settle_s"], 0, False),
        sample_s=_number(where, "sample_s", d["sample_s"], 0, False),
        home=home,
    )


def load_profile(path=None) -> DeviceProfile:
    """Read a device profile TOML (default: the shipped generic 4-axis profile)."""
    p = Path(path) if path else DEFAULT_PROFILE
    if not p.exists():
        raise ProfileError(f"{p}: no such file")
    d = schema.read_toml(p, "a device profile TOML file", error=ProfileError)
    prof = profile_from_dict(d, str(p))
    return DeviceProfile(**{**prof.__dict__, "path": str(p)})
