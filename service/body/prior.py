"""The plausibility prior in PCA weight space: pooled, or per sex and conditioned on age.

Weights are in SD units of the pooled population, so the pooled prior is N(0, I) and its
Mahalanobis norm is ||w||. Per sex the population is not centred there (sex is one of its largest
modes of variation): each sex has its own Gaussian over (weights, age in years), fitted from the
population's encoded bodies. A request with `sex` uses that Gaussian, conditioned on `age` when
given; one with only `age` the pooled joint Gaussian conditioned on it. The refinement works in the
whitened coordinates u = L^-1 (w - mu), so ||u|| is the Mahalanobis norm under the prior it used.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.linalg import solve_triangular

SEXES = ("female", "male")
AGE_RANGE = (18.0, 90.0)  # years: the adult ages the population spans (the API documents this range)
POOLED = "pooled"
# A sex's covariance is estimated from its share of the population only; it is shrunk towards the
# pooled covariance by this many pseudo-observations beyond the dimension, so it stays positive
# definite for the small populations tests train on (and moves it by ~5 % for 500 bodies per sex).
SHRINK_EXTRA = 2
JITTER = 1e-9
RIDGE = 1e-6


@dataclass(frozen=True)
class Prior:
    """N(mean, chol chol^T) over the weights [K] (SD units); `name` says which population it is."""

    name: str
    mean: np.ndarray  # [K]
    chol: np.ndarray  # [K, K] lower-triangular
    identity: bool = False  # mean 0, chol I (the pooled prior): whitening is a no-op, skipped

    def whiten(self, w: np.ndarray) -> np.ndarray:
        return w.copy() if self.identity else solve_triangular(self.chol, w - self.mean, lower=True)

    def colour(self, u: np.ndarray) -> np.ndarray:
        """Weights [K] of whitened coordinates u [K]: a draw u ~ N(0, I) is a draw of the prior."""
        return u.copy() if self.identity else self.mean + self.chol @ u

    def mahalanobis(self, w: np.ndarray) -> float:
        return float(np.linalg.norm(self.whiten(w)))


@lru_cache(maxsize=8)
def pooled_prior(k: int) -> Prior:
    """The prior of a request without sex or age: N(0, I), the shape space itself. Made once per
    dimension (most requests use it; its arrays are read-only, as they are shared)."""
    mean, chol = np.zeros(k), np.eye(k)
    mean.setflags(write=False)
    chol.setflags(write=False)
    return Prior(POOLED, mean, chol, identity=True)


@dataclass(frozen=True)
class JointGaussian:
    """A Gaussian over (weights [K], age years): `mean` [K + 1], `cov` [K + 1, K + 1]."""

    mean: np.ndarray
    cov: np.ndarray

    @property
    def k(self) -> int:
        return len(self.mean) - 1

    @property
    def mean_age(self) -> float:
        return float(self.mean[-1])

    def conditional_means(self, ages: list[float | None]) -> np.ndarray:
        """The weights' mean [n, K] given each age (all given, or all None: the marginal mean)."""
        k = self.k
        if ages[0] is None:
            return np.tile(self.mean[:k], (len(ages), 1))
        return self.mean[:k] + np.outer(np.asarray(ages, dtype=float) - self.mean[k], self.cov[:k, k] / self.cov[k, k])

    def prior(self, name: str, age: float | None) -> Prior:
        """The weights' Gaussian, conditioned on `age` when given (else marginal)."""
        k = self.k
        mu, cov = self.mean[:k], self.cov[:k, :k]
        if age is not None:
            s_wa, s_aa = self.cov[:k, k], self.cov[k, k]
            mu = mu + s_wa * (age - self.mean[k]) / s_aa
            cov = cov - np.outer(s_wa, s_wa) / s_aa
        return Prior(name, mu, np.linalg.cholesky(cov + JITTER * np.eye(k)))


def fit_gaussians(weights: np.ndarray, sex: np.ndarray, age: np.ndarray) -> dict[str, JointGaussian]:
    """The pooled and per-sex Gaussians over (weights, age) of a population ([N, K], [N], [N])."""
    x = np.concatenate([weights, age[:, None]], axis=1)
    pooled_cov = np.cov(x, rowvar=False)
    pooled_cov += RIDGE * np.diag(np.diag(pooled_cov))  # positive definite when N <= K + 1 (test models)
    out = {POOLED: JointGaussian(x.mean(axis=0), pooled_cov)}
    tau = x.shape[1] + SHRINK_EXTRA
    for s in SEXES:
        part = x[sex == s]
        if len(part) < 2:
            continue
        scatter = np.cov(part, rowvar=False) * (len(part) - 1)
        out[s] = JointGaussian(part.mean(axis=0), (scatter + tau * pooled_cov) / (len(part) - 1 + tau))
    return out


def save_gaussians(path: Path, gaussians: dict[str, JointGaussian]) -> None:
    np.savez(path, **{f"{n}_{f}": getattr(g, f) for n, g in gaussians.items() for f in ("mean", "cov")})


def load_gaussians(path: Path) -> dict[str, JointGaussian]:
    """The model's Gaussians; empty for a model trained on scans without sex and age."""
    if not path.exists():
        return {}
    with np.load(path) as z:
        names = {key.rsplit("_", 1)[0] for key in z.files}
        return {n: JointGaussian(z[f"{n}_mean"], z[f"{n}_cov"]) for n in names}


__all__ = ["Prior", "JointGaussian", "pooled_prior", "fit_gaussians", "save_gaussians", "load_gaussians",
           "SEXES", "AGE_RANGE", "POOLED"]
