"""Exact bodies from any subset of measurements: damped Gauss-Newton in PCA weight space.

The weights are taken in the whitened coordinates of the request's prior, w = mu + L u (the pooled
prior is mu = 0, L = I: weights are in SD units). Each step takes the minimum-norm update in u
that meets the linearised targets:
    u' = (J L)^T (J L (J L)^T + mu I)^-1 (t - m(w) + J L u)
i.e. the most plausible body under that prior among those meeting the targets to first order.
Unspecified dimensions therefore stay near the prior's mean, and the prior never trades accuracy
on the specified measurements: it only picks among exact solutions. When the solution would leave
the plausible ball (||u|| <= radius), the step is projected back onto it and the measurements it
could not meet are reported as moved, by how much, under which prior.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_triangular
from scipy.linalg.lapack import dgesv

from service.body.prior import Prior
from service.body.reduced import ReducedMeasurements

TOLERANCE = {"cm": 0.2, "kg": 0.1}  # a target is "met" within 2 mm (0.1 kg for weight)
CHEAP_GRADIENTS = ("vertical", "mass")  # measurement kinds whose Jacobian rows cost about what their values do


@dataclass(frozen=True)
class Solution:
    weights: np.ndarray  # [K] SD units
    achieved: dict[str, float]
    residuals: dict[str, float]  # achieved - requested
    mahalanobis: float  # ||u|| under `prior`
    unmet: dict[str, float]  # measurement -> residual beyond tolerance
    iterations: int
    prior: str
    warnings: list[str]

    def report(self, requested: dict[str, float]) -> dict:
        """The solution as the API and `bodies make` print it (rounded to what a tape resolves)."""
        return {
            "requested": requested,
            "achieved": {k: round(v, 4) for k, v in self.achieved.items()},
            "residuals": {k: round(v, 5) for k, v in self.residuals.items()},
            "plausibility": {"mahalanobis": round(self.mahalanobis, 4), "prior": self.prior},
            "warnings": list(self.warnings),
        }


@dataclass(frozen=True)
class Plausible:
    """The prior of a request and its two radii (Mahalanobis norms): bodies are projected onto
    `radius`; beyond `far` (the population's 99th percentile) a met body is still flagged."""

    prior: Prior
    radius: float
    far: float


def refine(reduced: ReducedMeasurements, targets: dict[str, float], start: np.ndarray, plausible: Plausible,
           max_iter: int = 12) -> Solution:
    """Weights meeting `targets` (names -> cm/kg) from `start`, in the reduced (weight-space) form."""
    return refine_batch(reduced, [targets], start[None], plausible, max_iter=max_iter)[0]


def refine_batch(reduced: ReducedMeasurements, targets: list[dict[str, float]], starts: np.ndarray,
                 plausible: Plausible, means: np.ndarray | None = None, max_iter: int = 12) -> list[Solution]:
    """`refine` for n requests of the same measurements at once: targets (n dicts, same keys),
    starts [n, K], one prior (its covariance; `means` [n, K] replaces its mean per request, as an
    age-conditioned prior's does). Each request stops on its own test; the batch runs until all do."""
    names = list(targets[0])
    prior = plausible.prior
    means = np.broadcast_to(prior.mean, starts.shape) if means is None else means
    t = np.array([[request[n] for n in names] for request in targets]).reshape(len(targets), len(names))
    tol = np.array([TOLERANCE[reduced.ms[n].unit] for n in names])
    u = _whiten(prior, starts.astype(np.float64) - means)
    iterations = np.zeros(len(t), dtype=int)
    last = None
    if max_iter and len(t) == 1:  # a served body
        iterations[0], last = _iterate_one(reduced, names, t[0], tol, u[0], means[0], plausible, max_iter)
    elif max_iter:
        _iterate(reduced, names, t, tol, u, means, plausible, max_iter, iterations)
    w = means + _colour(prior, u)
    if last is not None:
        w[0] = last[0]  # the weights refinement evaluated last (the same, up to rounding of the colouring)
    if len(t) == 1:
        achieved = reduced.values_one(w[0], None if last is None else last[1])[None]
    else:
        achieved = reduced.values_batch(w)
    return [_solution(reduced, names, targets[i], w[i], achieved[i], u[i], iterations[i], plausible, tol)
            for i in range(len(t))]


def _iterate(reduced: ReducedMeasurements, names: list[str], t: np.ndarray, tol: np.ndarray, u: np.ndarray,
             means: np.ndarray, plausible: Plausible, max_iter: int, iterations: np.ndarray) -> None:
    """Gauss-Newton steps on the rows of u [n, K] in place until each request's residuals are below
    tol / 1000 or its step vanishes. A served body is one row and each step a few dozen small array
    operations, so the rows still active (`active`, and their targets, means and u) are subset
    only when one stopped, and reductions are array methods (np.all's and np.max's Python
    wrappers cost as much as the reductions at this size)."""
    prior = plausible.prior
    active = np.arange(len(u))
    cheap = all(reduced.ms[n].kind in CHEAP_GRADIENTS for n in names)
    done, damping, tol_rows = tol * 1e-3, np.eye(len(names)), tol[:, None]
    ua, ta, ma = u.copy(), t, means
    m, jac = reduced.evaluate_batch(ma + _colour(prior, ua), names)
    r = ta - m
    for _ in range(max_iter):
        left = ~(np.abs(r) < done).all(axis=1)
        if not left.all():
            active, r, jac, ua, ta, ma = active[left], r[left], jac[left], ua[left], ta[left], ma[left]
            if not len(active):
                return
        iterations[active] += 1
        js, rs = _colour_rows(prior, jac) / tol_rows, r / tol  # equalise cm and kg rows
        jst = js.transpose(0, 2, 1)
        gram = js @ jst
        mu = gram.trace(axis1=1, axis2=2) * (1e-9 / gram.shape[1])
        rhs = rs[..., None] + js @ ua[..., None]  # [n, M, 1]
        lam = np.linalg.solve(gram + mu[:, None, None] * damping, rhs)
        u_new = (jst @ lam)[..., 0]
        norm = np.sqrt(np.einsum("nk,nk->n", u_new, u_new))
        u_new *= np.minimum(1.0, plausible.radius / np.maximum(norm, 1e-300))[:, None]
        moving = np.abs(u_new - ua).max(axis=1) >= 1e-9
        u[active] = ua = u_new
        if not moving.all():
            active, ua, ta, ma = active[moving], ua[moving], ta[moving], ma[moving]
            if not len(active):
                return
        # Converged steps end on a check, not a step: the values alone decide it. Where gradients
        # cost about what values do (heights and mass: no hull), the check evaluates both at once
        # and the next step reuses them (one evaluation per step instead of two; same values).
        w = ma + _colour(prior, ua)
        m, jac = reduced.evaluate_batch(w, names, grad=cheap)
        r = ta - m
        left = ~(np.abs(r) < done).all(axis=1)
        if not left.all():
            active, ua, ta, ma, w, r = active[left], ua[left], ta[left], ma[left], w[left], r[left]
            if not len(active):
                return
            jac = jac[left] if cheap else None
        if not cheap:
            m, jac = reduced.evaluate_batch(w, names)
            r = ta - m


def _iterate_one(reduced: ReducedMeasurements, names: list[str], t: np.ndarray, tol: np.ndarray, u: np.ndarray,
                 mean: np.ndarray, plausible: Plausible, max_iter: int) -> tuple[int, tuple | None]:
    """`_iterate` for one request (the served path), u [K] in place; returns the steps taken and
    the last evaluation (weights, `OneBody`) when it is of the final u (else None).
    The same steps on 1-D arrays: `dot` products, LAPACK's LU solve called directly (np.linalg.solve's
    wrapper costs 6x the solve at this size) and no active-row bookkeeping: 0.3-0.5x the batched
    loop's time for a height and weight request (measured)."""
    chol = None if plausible.prior.identity else plausible.prior.chol
    cheap = all(reduced.ms[n].kind in CHEAP_GRADIENTS for n in names)
    done, tol_rows, diagonal = tol * 1e-3, tol[:, None], slice(None, None, len(names) + 1)
    w = mean + _colour_one(chol, u)
    last = reduced.evaluate_one(w, names)
    r, jac = t - last.values, last.jac
    for step in range(max_iter):
        if (np.abs(r) < done).all():
            return step, (w, last)
        js = (jac if chol is None else jac.dot(chol)) / tol_rows  # equalise cm and kg rows
        gram = js.dot(js.T)
        gram.flat[diagonal] += gram.trace() * (1e-9 / len(names))
        lam, info = dgesv(gram, r / tol + js.dot(u), overwrite_a=True, overwrite_b=True)[2:]
        if info:
            raise np.linalg.LinAlgError("singular Gauss-Newton system")
        u_new = lam.dot(js)
        norm = np.sqrt(u_new.dot(u_new))
        if norm > plausible.radius:
            u_new *= plausible.radius / norm
        moving = np.abs(u_new - u).max() >= 1e-9
        u[:] = u_new
        if not moving:
            return step + 1, None
        w = mean + _colour_one(chol, u)
        last = reduced.evaluate_one(w, names, grad=cheap)  # as in `_iterate`: cheap rows reused
        r, jac = t - last.values, last.jac
        if not cheap and not (np.abs(r) < done).all():
            last = reduced.evaluate_one(w, names)
            r, jac = t - last.values, last.jac
    return max_iter, (w, last)


def _colour_one(chol: np.ndarray | None, u: np.ndarray) -> np.ndarray:
    return u if chol is None else chol.dot(u)


def _whiten(prior: Prior, centred: np.ndarray) -> np.ndarray:
    return centred.copy() if prior.identity else solve_triangular(prior.chol, centred.T, lower=True).T


def _colour(prior: Prior, u: np.ndarray) -> np.ndarray:
    return u.copy() if prior.identity else u @ prior.chol.T


def _colour_rows(prior: Prior, jac: np.ndarray) -> np.ndarray:
    return jac if prior.identity else jac @ prior.chol


def _solution(reduced: ReducedMeasurements, names: list[str], targets: dict[str, float], w: np.ndarray,
              achieved_row: np.ndarray, u: np.ndarray, iterations: int, plausible: Plausible,
              tol: np.ndarray) -> Solution:
    achieved = dict(zip(reduced.ms.names, achieved_row.tolist()))
    residuals = {n: achieved[n] - targets[n] for n in names}
    unmet = {n: r for (n, r), tl in zip(residuals.items(), tol) if abs(r) > tl}
    norm = math.sqrt(u.dot(u))  # what np.linalg.norm computes, without its wrapper
    return Solution(w, achieved, residuals, norm, unmet, int(iterations), plausible.prior.name,
                    _warnings(reduced, unmet, norm, plausible))


def _warnings(reduced: ReducedMeasurements, unmet: dict[str, float], norm: float, plausible: Plausible) -> list[str]:
    """What was moved and why; each unmet warning starts with the measurement's name."""
    where = f"Mahalanobis {norm:.2f} of radius {plausible.radius:.2f} under the {plausible.prior.name} prior"
    if unmet:
        why = "to stay a plausible body" if norm >= plausible.radius * (1 - 1e-6) else "(not reached)"
        return [f"{n} moved by {r:+.2f} {reduced.ms[n].unit} {why} ({where})" for n, r in unmet.items()]
    if norm > plausible.far:
        return [f"far from the population: {where}, beyond its 99th percentile {plausible.far:.2f}; "
                "the body may look exaggerated"]
    return []


__all__ = ["Solution", "Plausible", "refine", "refine_batch", "TOLERANCE"]
