"""The evaluation grid (paper Sec. 6.3 and 7.1; docs/decisions.md decision 5).

theta_i, theta_v in {0, 2, ..., 80} deg and phi_i, phi_v in {0, 2, ..., 358} deg: 41 x 41 x
180 x 180 direction pairs, 3 channels, 163,393,200 values. Arrays on the grid are laid out
[theta_i, theta_v, phi_i, phi_v, channel] (the BRDF.h5 layout). Reduced grids (coarser
steps) serve tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slicejax.errors import check_memory

__all__ = ["Grid", "FULL_GRID", "subset_points"]


@dataclass(frozen=True)
class Grid:
    """A regular grid. Angles in degrees; 360 / phi_step and theta_max / theta_step must be
    integers."""

    theta_step: float = 2.0
    phi_step: float = 2.0
    theta_max: float = 80.0

    def __post_init__(self):
        for name in ("theta_step", "phi_step", "theta_max"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ValueError(f"{name} = {v!r} is not a number of degrees")
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} = {v!r} must be a finite number of degrees > 0")
        if self.theta_max > 90:
            raise ValueError(f"theta_max = {self.theta_max:g} must be at most 90 degrees")
        nt = self.theta_max / self.theta_step
        nphi = 360.0 / self.phi_step
        if self.theta_step <= 0 or nt < 1 - 1e-9 or abs(nt - round(nt)) > 1e-9:
            raise ValueError(f"theta_step = {self.theta_step:g} must divide theta_max = {self.theta_max:g}")
        if self.phi_step <= 0 or nphi < 1 - 1e-9 or abs(nphi - round(nphi)) > 1e-9:
            raise ValueError(f"phi_step = {self.phi_step:g} must divide 360")
        # the table, its reference and a working copy, float32: refused before any allocation
        n_values = (nt + 1.0) * (nt + 1.0) * nphi * nphi * 3.0  # float products overflow to inf, not an error
        check_memory(3 * 4 * n_values, f"the {self.theta_step:g} x {self.phi_step:g} degree grid "
                     f"({n_values:.3g} values)", "choose larger theta and phi steps")

    @property
    def theta(self) -> np.ndarray:
        return np.arange(round(self.theta_max / self.theta_step) + 1) * self.theta_step

    @property
    def phi(self) -> np.ndarray:
        return np.arange(round(360.0 / self.phi_step)) * self.phi_step

    @property
    def shape(self) -> tuple[int, int, int, int, int]:
        nt, nphi = len(self.theta), len(self.phi)
        return (nt, nt, nphi, nphi, 3)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def dirs_block(self, ti_index: int) -> np.ndarray:
        """Direction pairs (theta_i, phi_i, theta_v, phi_v) in degrees of one theta_i slab,
        in grid order [theta_v, phi_i, phi_v]: shape (n_theta * n_phi**2, 4)."""
        th, ph = self.theta, self.phi
        tv, pi, pv = np.meshgrid(th, ph, ph, indexing="ij")
        ti = np.full_like(tv, th[ti_index])
        return np.stack([ti, pi, tv, pv], axis=-1).reshape(-1, 4)

    def to_dict(self) -> dict:
        return {"theta_step": self.theta_step, "phi_step": self.phi_step, "theta_max": self.theta_max}


FULL_GRID = Grid()


def subset_points(grid, n_points: int, seed: int) -> np.ndarray:
    """A seeded random subset of ``n_points`` distinct grid points, (Q, 4) degrees
    (theta_i, phi_i, theta_v, phi_v), in grid order [theta_i, theta_v, phi_i, phi_v]."""
    th, ph = grid.theta, grid.phi
    shape = (len(th), len(th), len(ph), len(ph))
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(int(np.prod(shape)), size=n_points, replace=False))
    ti, tv, pi, pv = np.unravel_index(idx, shape)
    return np.stack([th[ti], ph[pi], th[tv], ph[pv]], axis=1)
