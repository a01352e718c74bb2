"""Exact bodies from any subset of measurements: damped Gauss-Newton in PCA weight space.

Each step takes the minimum-Mahalanobis-norm update that meets the linearised targets:
    w' = J^T (J J^T + mu I)^-1 (t - m(w) + J w)
i.e. the most plausible body (weights are in SD units, so the prior is ||w||) among those meeting
the targets to first order. Unspecified dimensions therefore stay near the mean, and the prior never
trades accuracy on the specified measurements: it only picks among exact solutions. When the
solution would leave the plausible ball (||w|| <= radius), the step is projected back onto it and
the request is reported as not met.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.body.reduced import ReducedMeasurements

TOLERANCE = {"cm": 0.2, "kg": 0.1}  # a target is "met" within 2 mm (0.1 kg for weight)


@dataclass(frozen=True)
class Solution:
    weights: np.ndarray  # [K] SD units
    achieved: dict[str, float]
    residuals: dict[str, float]  # achieved - requested
    mahalanobis: float
    unmet: dict[str, float]  # measurement -> residual beyond tolerance
    iterations: int

    def report(self, requested: dict[str, float]) -> dict:
        """The solution as the API and `bodies make` print it (rounded to what a tape resolves)."""
        return {
            "requested": requested,
            "achieved": {k: round(v, 4) for k, v in self.achieved.items()},
            "residuals": {k: round(v, 5) for k, v in self.residuals.items()},
            "plausibility": {"mahalanobis": round(self.mahalanobis, 4)},
            "warnings": [f"{k} not met by {v:+.2f}" for k, v in self.unmet.items()],
        }


def refine(reduced: ReducedMeasurements, targets: dict[str, float], start: np.ndarray, radius: float,
           max_iter: int = 12) -> Solution:
    """Weights meeting `targets` (names -> cm/kg) from `start`, in the reduced (weight-space) form."""
    names = list(targets)
    t = np.array([targets[n] for n in names])
    tol = np.array([TOLERANCE[reduced.ms[n].unit] for n in names])
    w = start.astype(np.float64).copy()
    it = 0
    for it in range(1, max_iter + 1):
        m, jac = reduced.evaluate(w, names)
        r = t - m
        if np.all(np.abs(r) < tol * 1e-3):
            break
        js, rs = jac / tol[:, None], r / tol  # equalise cm and kg rows
        gram = js @ js.T
        mu = 1e-9 * np.trace(gram) / len(gram)
        w_new = js.T @ np.linalg.solve(gram + mu * np.eye(len(gram)), rs + js @ w)
        norm = np.linalg.norm(w_new)
        if norm > radius:
            w_new *= radius / norm
        done = np.max(np.abs(w_new - w)) < 1e-9
        w = w_new
        if done:
            break
    achieved = reduced.values(w)
    residuals = {n: achieved[n] - targets[n] for n in names}
    unmet = {n: r for (n, r), tl in zip(residuals.items(), tol) if abs(r) > tl}
    return Solution(w, achieved, residuals, float(np.linalg.norm(w)), unmet, it)
