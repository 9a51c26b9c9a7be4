"""The 30 uniform sampling schemes of the baselines (paper Sec. 7.1; docs/decisions.md decision 6).

A scheme is a set of H near-uniform hemisphere directions over theta <= theta_max = 80 deg;
its samples are all H (H + 1) / 2 unordered pairs of them, self-pairs included (one
measurement serves (a, b) and (b, a) by Helmholtz reciprocity, docs/decisions.md decision 1).

How the schemes are chosen (the paper's ESM table of angular steps is not available):

* **Sizes.** Four sizes are fixed by the paper's sample counts (docs/decisions.md decision 6): scheme 1 has
  H = 29 (435 samples), 14 has H = 133 (8911), 19 has H = 193 (18,721) and 30 has H = 841
  (354,061). Between two anchors (k0, H0) and (k1, H1), H is interpolated geometrically,
  ``H_k = round(H0 * (H1 / H0) ** ((k - k0) / (k1 - k0)))``, so the sample counts grow by a
  roughly constant factor per scheme, as the paper's 435 ... 354,061 range suggests.
* **Directions: a ring rule with exact apportionment.** The pole (theta = 0) plus R rings at
  theta_j = j * theta_max / R, j = 1..R; the last ring lies ON the theta_max boundary, so the
  triangulation of the directions covers every direction of the evaluation grid. Equal
  spacing along a ring and between rings asks for about 2 pi sin(theta_j) / dtheta
  directions on ring j; R is the ring count whose natural total 1 + sum_j round(2 pi
  sin theta_j / dtheta) is nearest to H, and the H - 1 non-polar directions are then
  apportioned to the rings in proportion to sin(theta_j) by largest remainders, so the
  total is exactly H. Ring j starts at phi = 0 when j is even and half an azimuthal step
  further when j is odd, so that neighbouring rings interleave (well-shaped triangles)
  instead of forming aligned meridians.

For H = 193 this gives rings every 10 deg with 6, 13, 18, 24, 28, 32, 35, 36 azimuths: the
same spacing as the ring rule of docs/decisions.md decision 6 (ceil(36 sin theta) per ring), with one
direction moved between rings by the apportionment.

Angles are in degrees throughout.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np

__all__ = [
    "N_SCHEMES",
    "THETA_MAX",
    "ANCHORS",
    "Scheme",
    "scheme_sizes",
    "scheme",
    "nearest_scheme",
    "ring_directions",
    "pair_indices",
    "sample_matrix",
]

N_SCHEMES = 30
THETA_MAX = 80.0
ANCHORS: tuple[tuple[int, int], ...] = ((1, 29), (14, 133), (19, 193), (30, 841))
"""(scheme number, H) fixed by the paper's sample counts (435, 8911, 18,721, 354,061)."""


@cache
def scheme_sizes() -> tuple[int, ...]:
    """H (directions) of schemes 1..30: geometric interpolation between the anchors."""
    sizes = []
    for (k0, h0), (k1, h1) in zip(ANCHORS[:-1], ANCHORS[1:]):
        for k in range(k0, k1):
            sizes.append(round(h0 * (h1 / h0) ** ((k - k0) / (k1 - k0))))
    sizes.append(ANCHORS[-1][1])
    assert len(sizes) == N_SCHEMES and all(a < b for a, b in zip(sizes, sizes[1:]))
    return tuple(sizes)


def _apportion(total: int, shares: np.ndarray) -> np.ndarray:
    """Integers summing to ``total`` in proportion to ``shares`` (largest remainders)."""
    q = total * shares / shares.sum()
    n = np.floor(q).astype(int)
    rest = total - n.sum()
    # Largest remainder first; ties go to the outer ring (it has the most room).
    order = np.lexsort((-np.arange(len(q)), -(q - n)))
    n[order[:rest]] += 1
    return n


def ring_directions(H: int, theta_max: float = THETA_MAX) -> np.ndarray:
    """H near-uniform directions over theta <= theta_max by the ring rule above.

    Args:
        H: number of directions, >= 4.
        theta_max: elevation of the boundary ring, degrees (0 < theta_max <= 90).

    Returns:
        (H, 2) float64 array of (theta, phi) in degrees, the pole first, then ring by ring
        with phi increasing in [0, 360).
    """
    if H < 4:
        raise ValueError(f"H = {H}: a ring scheme needs at least 4 directions")
    if not 0 < theta_max <= 90:
        raise ValueError(f"theta_max = {theta_max:g} must be in (0, 90] degrees")

    def natural(R: int) -> tuple[np.ndarray, int]:
        th = np.arange(1, R + 1) * theta_max / R
        ideal = 2 * np.pi * np.sin(np.deg2rad(th)) / np.deg2rad(theta_max / R)
        return th, 1 + int(np.round(ideal).sum())

    # The natural total grows like R^2: scan until it passes H and keep the nearest.
    best, R = None, 1
    while True:
        _, tot = natural(R)
        if best is None or abs(tot - H) < abs(best[1] - H):
            best = (R, tot)
        if tot > H or R > 4 * H:
            break
        R += 1
    R = best[0]
    th, _ = natural(R)
    counts = _apportion(H - 1, np.sin(np.deg2rad(th)))
    # A ring needs >= 3 azimuths to close around the pole; schemes here are far above that,
    # but a tiny H could starve the inner ring, so move directions outward-in if needed.
    while counts.min() < 3 and R > 1:
        R -= 1
        th, _ = natural(R)
        counts = _apportion(H - 1, np.sin(np.deg2rad(th)))
    dirs = [np.zeros((1, 2))]
    for j, (t, m) in enumerate(zip(th, counts), start=1):
        phi = (np.arange(m) + 0.5 * (j % 2)) * 360.0 / m
        dirs.append(np.stack([np.full(m, t), phi], axis=1))
    out = np.concatenate(dirs)
    out[-counts[-1]:, 0] = theta_max  # exactly on the boundary, free of rounding in j*t/R
    return out


def pair_indices(H: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (a, b), a <= b, of the H (H + 1) / 2 reciprocal pairs, row-major."""
    a, b = np.triu_indices(H)
    return a, b


@dataclass(frozen=True, eq=False)
class Scheme:
    """One uniform sampling scheme.

    Attributes:
        index: scheme number, 1..30 (0 for a custom set of directions).
        directions: (H, 2) float64 (theta, phi) in degrees.
        theta_max: elevation of the boundary ring, degrees.
    """

    index: int
    directions: np.ndarray
    theta_max: float = THETA_MAX

    @property
    def H(self) -> int:
        """Number of hemisphere directions."""
        return int(self.directions.shape[0])

    @property
    def n(self) -> int:
        """Number of samples (distinct reciprocal pairs), H (H + 1) / 2."""
        return self.H * (self.H + 1) // 2

    def pairs(self) -> np.ndarray:
        """(n, 4) direction pairs (theta_i, phi_i, theta_v, phi_v) in degrees, a <= b."""
        a, b = pair_indices(self.H)
        d = self.directions
        return np.concatenate([d[a], d[b]], axis=1)

    def to_dict(self) -> dict:
        return {"scheme": self.index, "H": self.H, "n": self.n, "theta_max": self.theta_max}


def scheme(k: int) -> Scheme:
    """Scheme ``k`` (1..30).

    Raises:
        ValueError: k outside 1..30.
    """
    if not 1 <= int(k) <= N_SCHEMES or int(k) != k:
        raise ValueError(f"scheme {k} does not exist: schemes are numbered 1..{N_SCHEMES}")
    k = int(k)
    return Scheme(k, ring_directions(scheme_sizes()[k - 1], THETA_MAX), THETA_MAX)


def nearest_scheme(n: int) -> int:
    """The scheme whose sample count H (H + 1) / 2 is nearest to ``n`` (ties: the smaller).

    Raises:
        ValueError: n <= 0.
    """
    if n <= 0:
        raise ValueError(f"n = {n}: the budget must be a positive number of samples")
    counts = np.array([h * (h + 1) // 2 for h in scheme_sizes()])
    return int(np.argmin(np.abs(counts - n))) + 1


def sample_matrix(values: np.ndarray, H: int) -> np.ndarray:
    """The symmetric (H, H, C) matrix F[a, b] = F[b, a] = value of pair {a, b}.

    Args:
        values: (H (H + 1) / 2, C) values at ``Scheme.pairs()`` order (1/sr).
        H: number of directions.
    """
    values = np.asarray(values)
    a, b = pair_indices(H)
    if values.shape[0] != len(a):
        raise ValueError(f"{values.shape[0]} values for H = {H}: expected {len(a)}")
    F = np.empty((H, H) + values.shape[1:], values.dtype)
    F[a, b] = values
    F[b, a] = values
    return F
