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

from dataclasses import dataclass

import numpy as np

from service.body.prior import Prior
from service.body.reduced import ReducedMeasurements

TOLERANCE = {"cm": 0.2, "kg": 0.1}  # a target is "met" within 2 mm (0.1 kg for weight)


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
    names = list(targets)
    prior = plausible.prior
    t = np.array([targets[n] for n in names])
    tol = np.array([TOLERANCE[reduced.ms[n].unit] for n in names])
    u = prior.whiten(start.astype(np.float64))
    m, jac = reduced.evaluate(prior.colour(u), names) if max_iter else (None, None)
    it = 0
    for it in range(1, max_iter + 1):
        r = t - m
        if np.all(np.abs(r) < tol * 1e-3):
            break
        js, rs = prior.colour_rows(jac) / tol[:, None], r / tol  # equalise cm and kg rows
        gram = js @ js.T
        mu = 1e-9 * np.trace(gram) / len(gram)
        u_new = js.T @ np.linalg.solve(gram + mu * np.eye(len(gram)), rs + js @ u)
        norm = np.linalg.norm(u_new)
        if norm > plausible.radius:
            u_new *= plausible.radius / norm
        done = np.max(np.abs(u_new - u)) < 1e-9
        u = u_new
        if done:
            break
        # Converged steps end on a check, not a step: the values alone (no gradient) decide it.
        m = reduced.evaluate_values(prior.colour(u), names)
        if np.all(np.abs(t - m) < tol * 1e-3):
            break
        m, jac = reduced.evaluate(prior.colour(u), names)
    w = prior.colour(u)
    achieved = reduced.values(w)
    residuals = {n: achieved[n] - targets[n] for n in names}
    unmet = {n: r for (n, r), tl in zip(residuals.items(), tol) if abs(r) > tl}
    norm = float(np.linalg.norm(u))
    return Solution(w, achieved, residuals, norm, unmet, it, prior.name,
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


__all__ = ["Solution", "Plausible", "refine", "TOLERANCE"]
