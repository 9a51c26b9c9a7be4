"""The travel model of a device profile (:mod:`slicejax.io.device_profile`): where the axes
go, how long a move takes, what a sequence of direction pairs costs.

The vectorised model here serves the planner (ordering and estimates). The simulated
device keeps its clock with its own scalar implementation of the same physical model
(:mod:`slicejax.runner.devices`), so the estimate is checked against code it does not share.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slicejax.io.device_profile import AXES, DeviceProfile

__all__ = ["Travel", "axis_positions", "move_seconds", "travel"]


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
