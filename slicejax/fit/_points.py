"""Where a fit samples a dense or continuous BRDF (host-side NumPy; no files).

A dense BRDF (163 M grid values) or a measured file (a continuous function) is fitted on a
seeded subset of direction pairs: the fit's cost grows with the number of points and its
parameters stop changing long before 163 M. The subset mixes two draws:

* `1 − specular_fraction` of the points uniform over the evaluation domain θ ∈ [0, θmax],
  φ ∈ [0°, 360°) for both directions (on the grid for dense data): the same weighting as
  the grid MRE the project scores with (docs/decisions.md decision 5);
* `specular_fraction` (default 1/4) near the mirror configuration: the half vector within
  `h_max_deg` (15°) of the normal, uniformly on that cap's disc in (θh cos φh, θh sin φh),
  light uniform as above, view = the light reflected about the half vector. Uniform points
  alone put ~1 % of the samples into the highlight of a glossy material, and a
  least-squares fit then barely sees the lobe it is meant to fit.

The held-out check uses uniform points only (`specular_fraction=0`), so it estimates the
grid MRE.
"""

from __future__ import annotations

import numpy as np

from slicejax.grid import Grid

__all__ = ["continuous_points", "grid_directions", "grid_points"]


def _vec(theta_deg, phi_deg):
    t, p = np.deg2rad(theta_deg), np.deg2rad(phi_deg)
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)


def _angles(v):
    theta = np.rad2deg(np.arccos(np.clip(v[..., 2], -1.0, 1.0)))
    phi = np.mod(np.rad2deg(np.arctan2(v[..., 1], v[..., 0])), 360.0)
    return theta, phi


def _specular(rng, n: int, theta_max: float, h_max_deg: float) -> np.ndarray:
    out = np.empty((0, 4))
    while len(out) < n:
        m = 2 * (n - len(out)) + 16
        ti = rng.uniform(0.0, theta_max, m)
        pi = rng.uniform(0.0, 360.0, m)
        # uniform on the disc of radius h_max in the (θh cos φh, θh sin φh) plane
        th = h_max_deg * np.sqrt(rng.uniform(0.0, 1.0, m))
        ph = rng.uniform(0.0, 360.0, m)
        wi, h = _vec(ti, pi), _vec(th, ph)
        wv = 2.0 * np.sum(wi * h, axis=-1, keepdims=True) * h - wi
        tv, pv = _angles(wv)
        ok = tv <= theta_max
        out = np.concatenate([out, np.stack([ti, pi, tv, pv], axis=-1)[ok]])
    return out[:n]


def continuous_points(n: int, seed: int = 0, theta_max: float = 80.0, specular_fraction: float = 0.25,
                      h_max_deg: float = 15.0) -> np.ndarray:
    """Seeded direction pairs for fitting a continuous BRDF (module docstring).

    Args:
        n: number of pairs.
        seed: NumPy seed.
        theta_max: largest elevation, DEGREES.
        specular_fraction: share of the near-mirror draw, in [0, 1].
        h_max_deg: largest half-vector elevation of that draw, DEGREES.

    Returns:
        (n, 4) θi, φi, θv, φv in DEGREES, the uniform draw first.
    """
    rng = np.random.default_rng(seed)
    n_spec = int(round(n * specular_fraction))
    n_uni = n - n_spec
    uni = np.stack([rng.uniform(0.0, theta_max, n_uni), rng.uniform(0.0, 360.0, n_uni),
                    rng.uniform(0.0, theta_max, n_uni), rng.uniform(0.0, 360.0, n_uni)], axis=-1)
    return np.concatenate([uni, _specular(rng, n_spec, theta_max, h_max_deg)])


def grid_points(grid: Grid, n: int, seed: int = 0, specular_fraction: float = 0.25,
                h_max_deg: float = 15.0) -> np.ndarray:
    """Seeded distinct grid indices for fitting a dense BRDF (module docstring).

    Args:
        grid: the dense BRDF's grid.
        n: number of points (at most the grid's number of direction pairs).
        seed: NumPy seed.
        specular_fraction: share of the near-mirror draw (snapped to the nearest grid node).
        h_max_deg: largest half-vector elevation of that draw, DEGREES.

    Returns:
        (n, 4) distinct integer indices (iθi, iθv, iφi, iφv) into the [θi, θv, φi, φv]
        layout (snapped duplicates are replaced by uniform draws), sorted by (iθi, iθv).
    """
    nt, nphi = len(grid.theta), len(grid.phi)
    total = nt * nt * nphi * nphi
    n = min(int(n), total)
    rng = np.random.default_rng(seed)
    n_spec = int(round(n * specular_fraction))
    flat_uni = rng.choice(total, size=n - n_spec, replace=False)
    uni = np.stack(np.unravel_index(flat_uni, (nt, nt, nphi, nphi)), axis=-1)
    spec = _specular(rng, n_spec, grid.theta_max, h_max_deg)
    it = np.clip(np.rint(spec[:, [0, 2]] / grid.theta_step), 0, nt - 1).astype(int)
    ip = np.rint(spec[:, [1, 3]] / grid.phi_step).astype(int) % nphi
    spec_idx = np.stack([it[:, 0], it[:, 1], ip[:, 0], ip[:, 1]], axis=-1)
    idx = np.unique(np.concatenate([uni, spec_idx]), axis=0)
    # top up with uniform draws so exactly n distinct points come back (a fixed n keeps the
    # fit's compiled shapes the same from one file to the next)
    flat = np.ravel_multi_index(tuple(idx.T), (nt, nt, nphi, nphi))
    while len(flat) < n:
        flat = np.union1d(flat, rng.choice(total, size=n - len(flat), replace=False))
    flat = np.sort(flat)  # (iθi, iθv)-major: a reader meets each stored chunk once
    return np.stack(np.unravel_index(flat, (nt, nt, nphi, nphi)), axis=-1)


def grid_directions(grid: Grid, idx: np.ndarray) -> np.ndarray:
    """Direction pairs (θi, φi, θv, φv) in DEGREES of grid indices from `grid_points`."""
    idx = np.asarray(idx)
    return np.stack([grid.theta[idx[:, 0]], grid.phi[idx[:, 2]], grid.theta[idx[:, 1]], grid.phi[idx[:, 3]]], axis=-1)
