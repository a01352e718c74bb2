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

from service.body.measure import MeasurementSet

TOLERANCE = {"cm": 0.2, "kg": 0.1}  # a target is "met" within 2 mm (0.1 kg for weight)


@dataclass(frozen=True)
class Solution:
    weights: np.ndarray  # [K] SD units
    achieved: dict[str, float]
    residuals: dict[str, float]  # achieved - requested
    mahalanobis: float
    unmet: dict[str, float]  # measurement -> residual beyond tolerance
    iterations: int


def measurement_jacobian(ms: MeasurementSet, vertices: np.ndarray, basis: np.ndarray, names: list[str]) -> np.ndarray:
    """d measurements / d weights [M, K], chaining the sparse vertex Jacobian through the basis [K, V, 3]."""
    rows = []
    for idx, g in ms.jacobian(vertices, names):
        rows.append(np.einsum("nc,knc->k", g, basis[:, idx, :]))
    return np.stack(rows)


def refine(ms: MeasurementSet, decode, basis: np.ndarray, targets: dict[str, float], start: np.ndarray,
           radius: float, max_iter: int = 12) -> Solution:
    """Weights meeting `targets` (names -> cm/kg) from `start`; `decode(w) -> [V, 3]`."""
    names = list(targets)
    t = np.array([targets[n] for n in names])
    units = [ms[n].unit for n in names]
    tol = np.array([TOLERANCE[u] for u in units])
    w = start.astype(np.float64).copy()
    it = 0
    for it in range(1, max_iter + 1):
        v = decode(w)
        m = ms.evaluate(v, names)
        r = t - m
        if np.all(np.abs(r) < tol * 1e-3):
            break
        jac = measurement_jacobian(ms, v, basis, names)
        scale = 1.0 / tol  # equalise cm and kg rows
        js, rs = jac * scale[:, None], r * scale
        gram = js @ js.T
        mu = 1e-9 * np.trace(gram) / len(gram)
        w_new = js.T @ np.linalg.solve(gram + mu * np.eye(len(gram)), rs + js @ w)
        norm = np.linalg.norm(w_new)
        if norm > radius:
            w_new *= radius / norm
        if np.max(np.abs(w_new - w)) < 1e-9:
            w = w_new
            break
        w = w_new
    v = decode(w)
    achieved_all = ms.evaluate_dict(v)
    residuals = {n: achieved_all[n] - targets[n] for n in names}
    unmet = {n: r for n, r, tl in zip(names, residuals.values(), tol) if abs(r) > tl}
    return Solution(w, achieved_all, residuals, float(np.linalg.norm(w)), unmet, it)
