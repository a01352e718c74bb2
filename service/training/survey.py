"""ANSUR II survey statistics (packaged) and the distributions the population and report draw from.

`surveys/ansur_ii.json` holds, per sex, n, mean, SD, Pearson correlations, percentiles (0.1, 1, 50, 99,
99.9), min and max of 11 measurements of the 2012 US Army anthropometric survey (Gordon et al. 2014,
NATICK/TR-15/007, public), mapped to our measurement names (the survey's waist, at the navel, is our
`waist_girth_navel`). Individual records are not shipped; everything here works from those numbers.

- `SexStats.quantile`: each marginal's quantile function as a cubic Hermite expansion in the normal
  score, fitted to the percentiles with the survey's mean held exactly, so skewed marginals (mass,
  waist) keep their long upper tail. Beyond the 0.1/99.9 percentiles it continues linearly.
- `sample_people`: a Gaussian copula (normal scores correlated as the survey's measurements are,
  moment-matched so a sample of a few hundred has the survey's correlations, not ones 0.1 off)
  pushed through those marginals, optionally widened beyond the Army's screening (see `Widening`).
- `SexStats.conditional_mean`: E[others | given] under the survey's mean and covariance: the
  survey's own linear predictor, the yardstick for partial requests.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.stats import norm

SURVEY_FILE = Path(__file__).resolve().parent / "surveys" / "ansur_ii.json"
SEXES = ("male", "female")
MATCHED_MIN = 50  # fewer draws than this are left independent (their sample covariance is too rough to whiten)


@dataclass(frozen=True)
class Widening:
    """How far the drawn population reaches beyond the Army's screening (fitness and weight rules):
    a share of people whose normal scores are stretched, kept to the general adult BMI range."""

    tail_share: float = 0.08
    tail_scale: float = 1.7
    bmi: tuple[float, float] = (16.0, 50.0)
    stature: tuple[float, float] = (140.0, 205.0)


NO_WIDENING = Widening(tail_share=0.0, tail_scale=1.0, bmi=(0.0, 1e9), stature=(0.0, 1e9))


@dataclass(frozen=True, eq=False)
class SexStats:
    """One sex's summary statistics, arrays ordered as `names`."""

    sex: str
    n: int
    names: tuple[str, ...]
    mean: np.ndarray
    sd: np.ndarray
    corr: np.ndarray
    percentile_levels: np.ndarray  # [P] in percent
    percentiles: np.ndarray  # [P, M]
    minimum: np.ndarray
    maximum: np.ndarray
    marginal: np.ndarray  # [3, M] Hermite coefficients of each quantile function

    @property
    def cov(self) -> np.ndarray:
        return self.corr * np.outer(self.sd, self.sd)

    def index(self, names: list[str]) -> list[int]:
        return [self.names.index(n) for n in names]

    def quantile(self, z: np.ndarray) -> np.ndarray:
        """Values [..., M] at normal scores z [..., M] (z = 0 -> about the median)."""
        coef = self.marginal
        edge = norm.ppf(self.percentile_levels[-1] / 100)
        zc = np.clip(z, -edge, edge)
        value = self.mean + coef[0] * zc + coef[1] * (zc**2 - 1) + coef[2] * (zc**3 - 3 * zc)
        slope = coef[0] + 2 * coef[1] * zc + coef[2] * (3 * zc**2 - 3)
        return value + slope * (z - zc)

    def conditional_mean(self, given: dict[str, float]) -> dict[str, float]:
        """E[every other measurement | given values] under the survey's multivariate normal."""
        a = self.index(list(given))
        b = [i for i in range(len(self.names)) if i not in a]
        cov = self.cov
        delta = np.array(list(given.values())) - self.mean[a]
        pred = self.mean[b] + cov[np.ix_(b, a)] @ np.linalg.solve(cov[np.ix_(a, a)], delta)
        return {self.names[i]: float(v) for i, v in zip(b, pred)}

    def conditional_sd(self, given: list[str]) -> dict[str, float]:
        """SD of each other measurement around that conditional mean (the linear predictor's RMSE)."""
        a = self.index(given)
        b = [i for i in range(len(self.names)) if i not in a]
        cov = self.cov
        rest = cov[np.ix_(b, b)] - cov[np.ix_(b, a)] @ np.linalg.solve(cov[np.ix_(a, a)], cov[np.ix_(a, b)])
        return {self.names[i]: float(np.sqrt(rest[k, k])) for k, i in enumerate(b)}


@dataclass(frozen=True)
class Survey:
    source: str
    citation: str
    definitions: dict[str, str]
    by_sex: dict[str, SexStats]

    @property
    def names(self) -> tuple[str, ...]:
        return self.by_sex["male"].names


@lru_cache(maxsize=1)
def load_survey(path: Path = SURVEY_FILE) -> Survey:
    raw = json.loads(Path(path).read_text())
    names = tuple(raw["measurements"])
    by_sex = {}
    for sex in SEXES:
        s = raw["by_sex"][sex]
        keys = sorted(s["percentiles"], key=float)
        levels, pct = np.array([float(p) for p in keys]), np.array([s["percentiles"][p] for p in keys])
        mean, sd = np.array(s["mean"]), np.array(s["sd"])
        by_sex[sex] = SexStats(sex, int(s["n"]), names, mean, sd, _nearest_correlation(np.array(s["correlation"])),
                               levels, pct, np.array(s["min"]), np.array(s["max"]),
                               _hermite_coefficients(levels, pct, mean, sd))
    return Survey(raw["source"], raw["citation"], raw["definitions"], by_sex)


def _nearest_correlation(corr: np.ndarray) -> np.ndarray:
    """The published (rounded) matrix made positive definite, so its Cholesky factor exists."""
    vals, vecs = np.linalg.eigh((corr + corr.T) / 2)
    fixed = vecs @ np.diag(np.maximum(vals, 1e-4)) @ vecs.T
    d = np.sqrt(np.diag(fixed))
    return fixed / np.outer(d, d)


def _hermite_coefficients(levels: np.ndarray, percentiles: np.ndarray, mean: np.ndarray, sd: np.ndarray) -> np.ndarray:
    """[3, M] coefficients (a, b, c) of x = mean + a z + b (z^2 - 1) + c (z^3 - 3 z).

    The probabilists' Hermite polynomials are orthogonal under the normal, so the mean stays the
    survey's and the variance is a^2 + 2 b^2 + 6 c^2; a, b, c are fitted by least squares to the
    percentiles and to the SD (as one more row, a linearisation around the normal a = SD)."""
    z = norm.ppf(levels / 100)
    rows = np.vstack([np.stack([z, z**2 - 1, z**3 - 3 * z], axis=1), [[1.0, 0.0, 0.0]]])  # [P + 1, 3]
    out = np.zeros((3, len(mean)))
    for j in range(len(mean)):
        rhs = np.concatenate([percentiles[:, j] - mean[j], [sd[j]]])
        out[:, j] = np.linalg.lstsq(rows, rhs, rcond=None)[0]
    return out


def sample_people(stats: SexStats, rng: np.random.Generator, n: int, widening: Widening = Widening()) -> np.ndarray:
    """[n, M] measurement vectors of people drawn from the survey's joint distribution, widened."""
    chol = np.linalg.cholesky(stats.corr)
    h, w = stats.index(["height", "weight"])
    out = np.zeros((0, len(stats.names)))
    while len(out) < n:
        z = _normal_scores(rng, n, len(stats.names)) @ chol.T
        z[rng.random(n) < widening.tail_share] *= widening.tail_scale
        x = stats.quantile(z)
        bmi = x[:, w] / (x[:, h] / 100) ** 2
        ok = ((bmi >= widening.bmi[0]) & (bmi <= widening.bmi[1])
              & (x[:, h] >= widening.stature[0]) & (x[:, h] <= widening.stature[1]))
        out = np.concatenate([out, x[ok]])
    return out[:n]


def _normal_scores(rng: np.random.Generator, n: int, m: int) -> np.ndarray:
    """[n, m] standard normal scores, moment-matched (sample mean 0, sample covariance exactly the
    identity) when n >= MATCHED_MIN: a few hundred independent draws miss the survey's correlations
    by up to 0.1 by chance alone (the largest of 55 errors), matched ones only where the screening
    drops people."""
    z = rng.standard_normal((n, m))
    if n < MATCHED_MIN:
        return z
    z -= z.mean(axis=0)
    return z @ np.linalg.inv(np.linalg.cholesky(np.cov(z.T, bias=True))).T
