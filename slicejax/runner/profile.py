"""Device profiles: the mechanics of a gonioreflectometer that travel and time are
estimated from (``slicejax/data/devices/*.toml``, linked from ``configs/devices``; the shipped
``generic-4axis.toml`` states its assumptions).

A profile has one axis per angle of a direction pair (theta_i, phi_i, theta_v, phi_v, all
degrees), each with a top speed (degrees/s), an acceleration (degrees/s^2) and whether it
rotates without limit (azimuths: the shorter way round), plus a settle time after every
move and a time per sample (exposure + readout), both in seconds.

The vectorised travel model here serves the planner (ordering and estimates). The simulated
device keeps its clock with its own scalar implementation of the same physical model
(:mod:`slicejax.runner.devices`), so the estimate is checked against code it does not share.
"""

from __future__ import annotations

import math
import tomllib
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
    "Travel",
    "default_profile_path",
    "load_profile",
    "profile_from_dict",
    "axis_positions",
    "move_seconds",
    "travel",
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
    if not p.is_file():
        raise ProfileError(f"{p}: no such file")
    try:
        d = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ProfileError(f"{p}: not a TOML file ({' '.join(str(e).split())})") from None
    prof = profile_from_dict(d, str(p))
    return DeviceProfile(**{**prof.__dict__, "path": str(p)})


# --------------------------------------------------------------------------- travel model


def axis_positions(start, path) -> np.ndarray:
    """Axis positions (N, 4) in degrees that a device occupies to measure ``path``.

    At theta = 0 the azimuth of that direction is meaningless, so its axis stays where it
    was (the last position it was sent to, or ``start``).

    Args:
        start: (4,) positions before the first move, degrees.
        path: (N, 4) direction pairs theta_i, phi_i, theta_v, phi_v, degrees.
    """
    path = np.asarray(path, np.float64).reshape(-1, 4)
    pos = path.copy()
    n = len(path)
    idx = np.arange(n)
    for th, ph in ((0, 1), (2, 3)):
        moved = path[:, th] != 0
        last = np.maximum.accumulate(np.where(moved, idx, -1)) if n else idx
        pos[:, ph] = np.where(last >= 0, path[np.clip(last, 0, None), ph], start[ph])
    return pos


def _axis_distance(profile: DeviceProfile, a, b) -> np.ndarray:
    d = np.abs(np.asarray(b, np.float64) - np.asarray(a, np.float64))
    wrap = np.mod(d, 360.0)
    return np.where(profile.continuous, np.minimum(wrap, 360.0 - wrap), d)


def move_seconds(profile: DeviceProfile, dist) -> np.ndarray:
    """Duration (seconds) of simultaneous moves by ``dist`` (..., 4) degrees per axis: the
    slowest axis of each trapezoidal (or, for short moves, triangular) velocity profile."""
    d = np.asarray(dist, np.float64)
    v, a = profile.speeds, profile.accels
    full = d >= v * v / a  # long enough to reach top speed
    t = np.where(full, d / v + v / a, 2.0 * np.sqrt(np.maximum(d, 0.0) / a))
    return np.max(np.where(d > 0, t, 0.0), axis=-1)


@dataclass(frozen=True)
class Travel:
    """Cost of measuring a sequence of direction pairs.

    Attributes:
        axis_deg: (4,) total travel of each axis, degrees.
        move_s: time spent moving, seconds.
        settle_s: time spent settling, seconds.
        sample_s: time spent exposing and reading out, seconds.
        end: (4,) axis positions after the last sample, degrees.
        samples: number of samples.
    """

    axis_deg: np.ndarray
    move_s: float
    settle_s: float
    sample_s: float
    end: np.ndarray
    samples: int

    @property
    def seconds(self) -> float:
        return self.move_s + self.settle_s + self.sample_s

    @property
    def travel_deg(self) -> float:
        return float(np.sum(self.axis_deg))

    def __add__(self, other: "Travel") -> "Travel":
        return Travel(self.axis_deg + other.axis_deg, self.move_s + other.move_s,
                      self.settle_s + other.settle_s, self.sample_s + other.sample_s,
                      other.end, self.samples + other.samples)

    def to_dict(self) -> dict:
        return {"samples": self.samples, "travel_deg": self.travel_deg,
                "axis_travel_deg": dict(zip(AXES, map(float, self.axis_deg))),
                "move_s": self.move_s, "settle_s": self.settle_s, "sample_s": self.sample_s,
                "seconds": self.seconds, "hours": self.seconds / 3600.0}


def travel(profile: DeviceProfile, start, path) -> Travel:
    """Travel and time to measure ``path`` (N, 4) degrees in order, starting at ``start``
    (4,) axis positions, degrees."""
    start = np.asarray(start, np.float64).reshape(4)
    pos = axis_positions(start, path)
    if len(pos) == 0:
        return Travel(np.zeros(4), 0.0, 0.0, 0.0, start, 0)
    prev = np.concatenate([start[None], pos[:-1]], axis=0)
    dist = _axis_distance(profile, prev, pos)
    moved = np.any(dist > 0, axis=1)
    return Travel(
        axis_deg=dist.sum(axis=0),
        move_s=float(move_seconds(profile, dist).sum()),
        settle_s=float(profile.settle_s * moved.sum()),
        sample_s=float(profile.sample_s * len(pos)),
        end=pos[-1].copy(),
        samples=len(pos),
    )
