"""Posteriors of fitted BRDF parameters with emcee's affine-invariant ensemble sampler.

Noise model and priors
----------------------
The fit's weighted log residuals (`slicejax.fit._fit`),

    r_k = w_k · ( log(ε + f_model) − log(ε + f_data) ),   k = 1..m  (m = 3 N),

are taken as independent N(0, σ²): the data scatter multiplicatively around the model,
log-normally, by σ/w at each sample (more at grazing angles, where w is small). σ is
unknown and gets the Jeffreys prior p(σ) ∝ 1/σ; integrating it out gives

    p(x | data) ∝ prior(x) · (Σ r_k²)^(−m/2),

so the sampler needs no noise parameter and the result does not depend on a guessed σ.
Priors: uniform in each physical parameter over its `param_bounds` range; a free γ is
uniform over one period (180°) centred on the fitted value. The walkers move in the fit's
unconstrained coordinates z, so the log-density carries log |dx/dz| of the sigmoid
transforms (a flat prior in x is not flat in z).

Caveat for real data: model error, not noise, dominates the residuals of an analytic fit
to a measured BRDF, and neighbouring samples' errors are correlated; the posterior then
measures how well the data pin the parameters *given the model*, and is narrower than an
honest uncertainty (treat it as a lower bound).

The log-probability is one pure JAX function of one parameter vector, vmapped over the
walkers and jitted; emcee calls it with `vectorize=True` (one call per ensemble half-step).
This module imports neither h5py nor matplotlib at import time: chains are written by
`slicejax.io.fit_file.write_chains`; `slicejax.plotting.corner_figure` draws them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import emcee
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._fit import (
    FitData,
    FitResult,
    Layout,
    linearised_covariance,
    log_abs_det_jacobian,
    residuals,
    to_physical,
    to_unconstrained,
)

__all__ = ["Posterior", "log_posterior", "run_ensemble", "sample_posterior", "summarize"]

PROGRESS_EVERY = 50
"""Ensemble steps between two calls of a progress callback."""


def log_posterior(layout: Layout, z: Float[Array, " p"], data: FitData, gamma_center_deg=0.0) -> Float[Array, ""]:
    """Log posterior density (up to a constant) in unconstrained coordinates z.

    Args:
        layout: the fit's parameter layout.
        z: unconstrained parameters (γ in radians).
        data: the prepared samples.
        gamma_center_deg: centre of the free γ's one-period prior, DEGREES.

    Returns:
        −(m/2) log Σr² + log |dx/dz|, or −inf outside the γ prior (module docstring).
    """
    r = residuals(layout, z, data)
    m = r.size
    lp = -0.5 * m * jnp.log(jnp.sum(r * r)) + log_abs_det_jacobian(layout, z)
    if layout.free_gamma:
        dg = z[-1] - jnp.deg2rad(gamma_center_deg)
        lp = jnp.where(jnp.abs(dg) < 0.5 * jnp.pi, lp, -jnp.inf)
    return jnp.where(jnp.isnan(lp), -jnp.inf, lp)


def run_ensemble(
    log_prob: Callable[[np.ndarray], np.ndarray],
    p0: np.ndarray,
    nsteps: int,
    seed: int = 0,
    progress: bool | Callable[[int, int], None] = False,
) -> emcee.EnsembleSampler:
    """Run emcee's stretch-move ensemble from given walker positions.

    Args:
        log_prob: vectorised log-density: (W, D) positions → (W,) values.
        p0: (W, D) initial positions (W ≥ 2 D, all distinct).
        nsteps: number of ensemble steps.
        seed: seeds emcee's random state, so a run is reproducible.
        progress: emcee's progress bar (on stderr; needs tqdm), or a function called with
            (steps done, nsteps) every `PROGRESS_EVERY` steps and at the end.

    Returns:
        The sampler, its in-memory backend holding the chain.
    """
    p0 = np.asarray(p0, np.float64)
    nwalkers, ndim = p0.shape
    sampler = emcee.EnsembleSampler(nwalkers, ndim, log_prob, vectorize=True)
    sampler.random_state = np.random.RandomState(seed).get_state()
    if not callable(progress):
        sampler.run_mcmc(p0, int(nsteps), progress=progress)
        return sampler
    n = int(nsteps)
    # what run_mcmc does, with a look at the count between steps
    for i, _ in enumerate(sampler.sample(p0, iterations=n), 1):
        if i % PROGRESS_EVERY == 0 or i == n:
            progress(i, n)
    return sampler


def summarize(samples: np.ndarray, names) -> dict[str, dict[str, float]]:
    """Median and central 68 % interval (16th, 84th percentiles) of each column.

    Args:
        samples: (n, D) posterior draws in physical units.
        names: the D parameter names.

    Returns:
        `{name: {"median", "lo", "hi", "half_width"}}` (half_width = (hi − lo)/2, the
        analogue of one standard deviation).
    """
    q = np.percentile(np.asarray(samples, np.float64), [16.0, 50.0, 84.0], axis=0)
    return {
        n: {"median": float(q[1, j]), "lo": float(q[0, j]), "hi": float(q[2, j]),
            "half_width": float(0.5 * (q[2, j] - q[0, j]))}
        for j, n in enumerate(names)
    }


@dataclass(frozen=True)
class Posterior:
    """Posterior samples of a fit.

    Attributes:
        names: parameter names (the fit's `layout.names`).
        chain_z: (steps, walkers, P) positions in the unconstrained space emcee moved in.
        chain_x: (steps, walkers, P) the same in physical units (γ in DEGREES).
        log_prob: (steps, walkers) log posterior of every position.
        accepted: (walkers,) accepted moves per walker.
        burn: steps discarded from the start for the summaries.
        seed: emcee's seed.
        summary: `summarize` of the kept physical samples.
        acceptance: mean acceptance fraction.
        autocorr: integrated autocorrelation time of each parameter in steps (emcee's
            estimate; unreliable, and flagged by emcee, when the chain is < 50 τ long).
    """

    names: tuple[str, ...]
    chain_z: np.ndarray
    chain_x: np.ndarray
    log_prob: np.ndarray
    accepted: np.ndarray
    burn: int
    seed: int
    summary: dict
    acceptance: float
    autocorr: np.ndarray

    @property
    def samples(self) -> np.ndarray:
        """Kept physical samples, flattened over walkers: (n, P)."""
        return self.chain_x[self.burn :].reshape(-1, self.chain_x.shape[-1])

    def to_dict(self) -> dict:
        return {
            "nwalkers": int(self.chain_x.shape[1]),
            "nsteps": int(self.chain_x.shape[0]),
            "burn": self.burn,
            "seed": self.seed,
            "acceptance": self.acceptance,
            "autocorr_steps": {n: float(t) for n, t in zip(self.names, self.autocorr)},
            "summary": self.summary,
        }


def sample_posterior(
    result: FitResult,
    data: FitData,
    *,
    nwalkers: int | None = None,
    nsteps: int = 2000,
    burn: int | None = None,
    seed: int = 0,
    progress: bool | Callable[[int, int], None] = False,
) -> Posterior:
    """emcee posterior of a fit's parameters (noise model and priors: module docstring).

    Walkers start in a small Gaussian ball around the optimum (0.1 × the linearised
    standard errors, in unconstrained coordinates), which is where the posterior mass is
    for well-determined fits; the burn-in lets them spread.

    Args:
        result: the least-squares fit (its optimum and layout).
        data: the samples it was fitted to (`prepare_data` of the same points).
        nwalkers: ensemble size (default max(32, 2P + 2), rounded up to even).
        nsteps: ensemble steps.
        burn: steps discarded for the summaries (default nsteps // 2).
        seed: seeds the initial ball and emcee.
        progress: emcee's progress bar on stderr, or a (done, total) callback
            (`run_ensemble`).

    Returns:
        The `Posterior` (chains, summaries, acceptance, autocorrelation times).
    """
    layout = result.layout
    p = layout.size
    nwalkers = int(nwalkers or max(32, 2 * p + 2))
    nwalkers += nwalkers % 2
    burn = nsteps // 2 if burn is None else int(burn)
    if not 0 <= burn < nsteps:
        raise ValueError(f"burn = {burn} must be in [0, nsteps = {nsteps})")
    dtype = data.values.dtype
    x_opt = jnp.asarray(result.x, dtype)
    z_opt = np.asarray(to_unconstrained(layout, x_opt), np.float64)
    # standard errors in z: se_x / (dx/dz), dx/dz = span·s(1−s) (γ: 180/π per radian)
    cov, _ = linearised_covariance(layout, result.x, data)
    with np.errstate(invalid="ignore"):
        se_x = np.sqrt(np.diag(cov))
    lo, hi, bounded = np.asarray(layout.lo), np.asarray(layout.hi), layout.bounded
    s = 1.0 / (1.0 + np.exp(-z_opt))
    dxdz = np.where(bounded, np.where(bounded, hi - lo, 1.0) * s * (1.0 - s), 180.0 / math.pi)
    se_z = se_x / np.maximum(dxdz, 1e-300)
    se_z = np.where(np.isfinite(se_z) & (se_z > 0), np.minimum(se_z, 1.0), 1e-3)
    rng = np.random.default_rng(seed)
    p0 = z_opt + 0.1 * se_z * rng.standard_normal((nwalkers, p))

    gamma_center = result.gamma_deg if layout.free_gamma else 0.0
    batch = jax.jit(jax.vmap(lambda z: log_posterior(layout, z, data, gamma_center)))

    def log_prob(zs: np.ndarray) -> np.ndarray:
        return np.asarray(batch(jnp.asarray(zs, dtype)), np.float64)

    sampler = run_ensemble(log_prob, p0, nsteps, seed=seed, progress=progress)
    chain_z = sampler.get_chain()
    to_x = jax.jit(jax.vmap(lambda z: to_physical(layout, z)))
    chain_x = np.asarray(to_x(jnp.asarray(chain_z.reshape(-1, p), dtype)), np.float64).reshape(chain_z.shape)
    kept = chain_x[burn:].reshape(-1, p)
    tau = emcee.autocorr.integrated_time(chain_z[burn:], quiet=True) if nsteps - burn > 1 else np.full(p, np.nan)
    return Posterior(
        names=layout.names,
        chain_z=chain_z,
        chain_x=chain_x,
        log_prob=sampler.get_log_prob(),
        accepted=np.asarray(sampler.backend.accepted),
        burn=burn,
        seed=int(seed),
        summary=summarize(kept, layout.names),
        acceptance=float(np.mean(sampler.acceptance_fraction)),
        autocorr=np.asarray(tau, np.float64),
    )
