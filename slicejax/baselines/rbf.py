"""RBF interpolation of uniformly sampled direction pairs (paper Sec. 7.1, Ref. [5]).

Embedding, kernel and reciprocity:

* A direction is its unit vector x in R^3 (no azimuth singularity at the pole); a pair
  (omega_i, omega_v) is the point (x_i, x_v) in R^6.
* The pair kernel is the reciprocity-symmetrised tensor product of a radial kernel g on the
  chordal distance between directions,

      k((x_i, x_v), (a, b)) = 1/2 [ g(|x_i - a|) g(|x_v - b|) + g(|x_i - b|) g(|x_v - a|) ],

  so every interpolant is reciprocal by construction: s(omega_i, omega_v) = s(omega_v,
  omega_i). Kernels g (``KERNELS``; each positive definite on R^3, hence on the sphere):
  Gaussian exp(-(eps r)^2), inverse multiquadric (1 + (eps r)^2)^-1/2, and Matern 3/2
  (1 + sqrt(3) eps r) exp(-sqrt(3) eps r), the default. For the Gaussian each product is
  the Gaussian RBF exp(-eps^2 |(x_i, x_v) - (a, b)|^2) in R^6, radial in the pair embedding
  and the same interpolant as scipy's ``RBFInterpolator(kernel="gaussian")`` given both
  orientations of every sample (tested); the others are tensor products of radial kernels,
  not radial in R^6 (tested against a dense solve over the pairs instead).
* A constant term beta (degree-0 polynomial with the usual side condition sum c = 0) makes
  the interpolant exact for a constant BRDF.

Values: by default the RBF interpolates log(f + delta) (delta = 1e-3 of the channel's mean
sample value, so measured zeros stay finite) and returns max(exp(s) - delta, 0): positive,
and its errors are relative, which is what the MRE scores. ``transform="none"``
interpolates the values themselves; on narrow highlights its overshoot next to a peak is
many times the dark values there (mean MRE 70-700 % on the Kurt library, see below).

Shape parameter: eps = shape / h, h the mean nearest-neighbour chordal distance of the
scheme's directions, so one dimensionless ``shape`` serves every scheme.

Choice by measurement (``python -m slicejax.baselines.tune_rbf``; the 12 simulated Kurt
library materials, schemes 8, 14 and 19, grid theta step 4 deg / phi step 6 deg; never the
measured RGL files, which are held out for the comparison). Score = mean over (material,
scheme) of MRE / best MRE of any candidate (the paper's Eq. 3 normalisation):

    transform kernel   shape  score  mean MRE % at schemes 8 / 14 / 19
    log       matern32 0.1    1.056  11.6 / 6.08 / 3.99
    log       matern32 0.3    1.091  11.5 / 6.07 / 3.99   <- default
    log       matern32 0.5    1.188  11.4 / 6.08 / 4.03
    log       imq      0.5    1.168  12.6 / 6.63 / 4.23
    log       gaussian 0.5    1.531  16.2 / 9.27 / 6.02
    none      imq      1.5    11.2   97.4 / 125 / 68.7    (best without the log transform)
    barycentric (values, for scale)  65.3 / 69.7 / 33.1

Below shape 0.3 the score is flat (1.056-1.091) but cond(A) grows like shape^-3 and the
float32 evaluation of K C K^T loses the MRE (purple satin, scheme 14: 2.21 % in float64,
173 % in float32 at shape 0.1); 0.3 is the smallest shape whose float32 and float64 MREs
agree to 1e-3 relative at schemes 14 and 30. ``RBF.on_grid`` switches to float64 by itself
when cond(A) > FLOAT32_MAX_COND.

Solve: because a scheme samples *every* pair of its H directions, the N x N interpolation
system (N = H (H + 1) / 2) is a Kronecker system. With A[a, b] = g(|x_a - x_b|) (H x H) and
F the symmetric sample matrix, the conditions s(a, b) = F[a, b] read A C A + beta 1 1^T = F
with C symmetric (C[a, b] = c_ab / 2 off the diagonal, c_aa on it), and the side condition
reads 1^T C 1 = 0. Hence, with u = A^-1 1,

    beta = u^T F u / (1^T u)^2,        C = A^-1 (F - beta 1 1^T) A^-1,

exactly the solution of the dense N x N system (unique: the kernel is positive definite on
reciprocal functions), at O(H^3) instead of O(N^3) = O(H^6) cost and O(H^2) memory instead
of O(N^2). It covers all 30 schemes (H <= 841: one 841 x 841 Cholesky factorisation), where
a dense N x N solve would stop near scheme 19 (18,721^2 float64 = 2.8 GB, ~10^12 flop) and
scheme 30 (354,061^2 = 1 TB) would need an iterative or local method. Evaluation is
separable the same way: on the grid, K C K^T + beta with K the (G N, H) kernel matrix.

Angles in degrees; values in 1/sr.
"""

from __future__ import annotations

import equinox as eqx
import numpy as np
import scipy.linalg as sla

from slicejax.baselines import (
    RBF_DEFAULT_KERNEL,
    RBF_DEFAULT_SHAPE,
    RBF_DEFAULT_TRANSFORM,
    RBF_KERNELS,
    RBF_TRANSFORMS,
    _separable,
)
from slicejax.baselines.barycentric import unit_vectors
from slicejax.baselines.schemes import Scheme, sample_matrix
from slicejax.grid import Grid
from slicejax.method import Reconstruction
from slicejax.metrics import Score, grid_score

__all__ = ["KERNELS", "DEFAULT_KERNEL", "DEFAULT_SHAPE", "TRANSFORMS", "DEFAULT_TRANSFORM", "LOG_DELTA",
           "FLOAT32_MAX_COND", "kernel_matrix", "spacing", "RBF", "fit"]

KERNELS = RBF_KERNELS
DEFAULT_KERNEL = RBF_DEFAULT_KERNEL
DEFAULT_SHAPE = RBF_DEFAULT_SHAPE
TRANSFORMS = RBF_TRANSFORMS
DEFAULT_TRANSFORM = RBF_DEFAULT_TRANSFORM
LOG_DELTA = 1e-3
"""Offset of the log transform relative to the channel's mean sample value."""
FLOAT32_MAX_COND = 1e4
"""Above this cond(A), grid evaluation runs in float64 (measured: see the module docstring)."""


def _g(r: np.ndarray, kernel: str, eps: float) -> np.ndarray:
    """Radial kernel of the chordal distance r (unit sphere, 0 <= r <= 2)."""
    er = eps * r
    if kernel == "gaussian":
        return np.exp(-er * er)
    if kernel == "imq":
        return 1.0 / np.sqrt(1.0 + er * er)
    if kernel == "matern32":
        s = np.sqrt(3.0) * er
        return (1.0 + s) * np.exp(-s)
    raise ValueError(f"kernel {kernel!r} is not one of {', '.join(KERNELS)}")


def kernel_matrix(X: np.ndarray, Y: np.ndarray, kernel: str, eps: float) -> np.ndarray:
    """(len(X), len(Y)) matrix g(|x - y|) of unit vectors X (M, 3) and Y (L, 3)."""
    # |x - y|^2 = 2 - 2 x.y on the unit sphere; clamp the rounding below 0.
    r2 = np.maximum(2.0 - 2.0 * (X @ Y.T), 0.0)
    return _g(np.sqrt(r2), kernel, eps)


def spacing(X: np.ndarray) -> float:
    """Mean nearest-neighbour chordal distance of unit vectors X (H, 3)."""
    r2 = np.maximum(2.0 - 2.0 * (X @ X.T), 0.0)
    np.fill_diagonal(r2, np.inf)
    return float(np.sqrt(r2.min(axis=1)).mean())


class RBF(Reconstruction):
    """An RBF interpolant of one scheme's samples.

    Attributes:
        centres: (H, 3) unit vectors of the scheme's directions.
        kernel: one of ``KERNELS``.
        eps: shape parameter in 1 / (chordal distance).
        C: (H, H, C) symmetric coefficient matrix.
        beta: (C,) constant term, 1/sr.
        cond: condition number of the H x H kernel matrix A (the N x N system's is cond^2).
        transform: "none" (interpolate the values) or "log" (interpolate log(f + delta)).
        delta: (C,) offset of the log transform, 1/sr (zeros for "none").
    """

    centres: np.ndarray
    kernel: str = eqx.field(static=True)
    eps: float
    C: np.ndarray
    beta: np.ndarray
    cond: float
    transform: str = eqx.field(static=True, default="none")
    delta: np.ndarray | None = None

    def _post(self):
        """The inverse value transform, in place, or None."""
        if self.transform == "none":
            return None
        d = np.asarray(self.delta)

        def inverse(s: np.ndarray) -> None:
            np.exp(s, out=s)
            s -= d.astype(s.dtype)
            np.maximum(s, 0, out=s)  # a BRDF is >= 0; exp(.) - delta can dip below by rounding

        return inverse

    def _map(self, directions: np.ndarray) -> np.ndarray:
        return kernel_matrix(unit_vectors(directions), self.centres, self.kernel, self.eps)

    def __call__(self, pairs: np.ndarray) -> np.ndarray:
        """Values (P, C) at (P, 4) direction pairs (theta_i, phi_i, theta_v, phi_v), degrees."""
        pairs = np.asarray(pairs, np.float64).reshape(-1, 4)
        return _separable.evaluate_pairs(self._map(pairs[:, :2]), self._map(pairs[:, 2:]), self.C, self.beta,
                                         post=self._post())

    def _dtype(self, dtype):
        if dtype is not None:
            return dtype
        return np.float32 if self.cond <= FLOAT32_MAX_COND else np.float64

    def on_grid(self, grid: Grid, dtype=None, out: np.ndarray | None = None) -> np.ndarray:
        """The interpolant on the whole grid, (G, G, N, N, C) [theta_i, theta_v, phi_i, phi_v, c].

        Args:
            dtype: of the products; None: float32 when cond(A) <= FLOAT32_MAX_COND, else
                float64 (the cancellation in K C K^T grows with cond(A)).
            out: optional buffer to fill (see ``_separable.evaluate_grid``).
        """
        K = self._map(_separable.grid_directions(grid))
        return _separable.evaluate_grid(K, self.C, grid, self.beta, dtype=self._dtype(dtype), out=out,
                                        post=self._post())

    def score(self, reference: np.ndarray, grid: Grid, *, mre_only: bool = False, dtype=None) -> Score:
        """MRE and log-RMSE against ``reference`` on ``grid``; with ``mre_only`` slab by
        slab, the grid never held whole."""
        if mre_only:
            K = self._map(_separable.grid_directions(grid))
            return _separable.grid_mre(K, self.C, reference, grid, self.beta, dtype=self._dtype(dtype),
                                       post=self._post())
        return grid_score(reference, self.on_grid(grid, dtype), grid.theta)


def fit(scheme: Scheme, values: np.ndarray, kernel: str = DEFAULT_KERNEL, shape: float = DEFAULT_SHAPE,
        eps: float | None = None, transform: str = DEFAULT_TRANSFORM, log_delta: float = LOG_DELTA) -> RBF:
    """The RBF interpolant of ``values`` (n, C) measured at ``scheme.pairs()``.

    Args:
        scheme: the sampling scheme.
        values: (H (H + 1) / 2, C) sample values, 1/sr.
        kernel: one of ``KERNELS``.
        shape: dimensionless shape; eps = shape / spacing(directions).
        eps: the shape parameter itself (1 / chordal distance), overriding ``shape``.
        transform: "log" interpolates log(f + delta), delta = log_delta * (mean sample value
            of the channel), and returns max(exp(s) - delta, 0); "none" interpolates f.
        log_delta: the log transform's offset relative to the channel's mean sample value.

    Raises:
        ValueError: unknown kernel, non-positive shape, or a kernel matrix too ill-conditioned
            to factor (shape too small for this H).
    """
    if kernel not in KERNELS:
        raise ValueError(f"kernel {kernel!r} is not one of {', '.join(KERNELS)}")
    if transform not in TRANSFORMS:
        raise ValueError(f"transform {transform!r} is not one of {', '.join(TRANSFORMS)}")
    if not (np.isfinite(log_delta) and log_delta > 0):
        raise ValueError(f"log_delta = {log_delta!r} must be a finite number > 0")
    X = unit_vectors(scheme.directions)
    if eps is None:
        if not shape > 0:
            raise ValueError(f"shape = {shape:g} must be > 0")
        eps = shape / spacing(X)
    values = np.asarray(values, np.float64)
    delta = np.zeros(values.shape[1])
    if transform == "log":
        # The offset keeps log finite where a measured file has zeros (RGL clamps negative
        # values to 0). The Kurt library's darkest values are >= 2e-2 of the channel mean,
        # so delta shifts them by <= 5 % before the log (and exactly back afterwards).
        delta = log_delta * np.maximum(values.mean(axis=0), np.finfo(float).tiny)
        values = np.log(np.maximum(values, 0.0) + delta)
    F = sample_matrix(values, scheme.H)
    H, _, nc = F.shape
    A = kernel_matrix(X, X, kernel, eps)
    try:
        cho = sla.cho_factor(A, lower=True)
    except np.linalg.LinAlgError:
        raise ValueError(f"kernel matrix not positive definite in float64 (kernel {kernel}, "
                         f"eps {eps:g}, H {H}): use a larger shape") from None
    lam = np.linalg.eigvalsh(A)
    cond = float(lam[-1] / lam[0])
    u = sla.cho_solve(cho, np.ones(H))
    su = u.sum()
    beta = np.einsum("a,abc,b->c", u, F, u) / su**2
    G = F - beta[None, None, :]
    # C = A^-1 G A^-1 per channel; A symmetric, so the right solve is a left solve of G^T.
    X1 = sla.cho_solve(cho, G.reshape(H, H * nc)).reshape(H, H, nc)
    C = sla.cho_solve(cho, X1.transpose(1, 0, 2).reshape(H, H * nc)).reshape(H, H, nc).transpose(1, 0, 2)
    C = 0.5 * (C + C.transpose(1, 0, 2))  # symmetric in exact arithmetic; remove the rounding
    return RBF(X, kernel, float(eps), C, beta, cond, transform, delta)
