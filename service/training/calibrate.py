"""Solve MakeHuman sliders for measurement targets: batched, damped Gauss-Newton over bodies.

A body is base + w @ dense, with w multilinear in the macro sliders and linear in each local
target's amount (its "incr" target above 0, its "decr" target below). The unknowns per body are the
height and weight macro sliders and every local amount. Local derivatives are analytic: the
measurements' vertex-space gradients (`MeasurementSet.jacobian`) contracted with the targets' dense
deltas; the two macro sliders' body derivatives come from one-sided finite differences of the
blend (probes step towards the interior, so a clamped slider still has a slope).

Each step minimises  |t - m(x) - J dx|^2 + PRIOR * |(x + dx - x0) / sd|^2  (Levenberg-Marquardt
with a pull towards the body's own random draw x0), then clips to the sliders' box. Among the many
slider settings that meet a target vector it therefore picks the one nearest the draw: the draw's
individuality survives, and no slider runs to an extreme when a milder combination meets the target.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from service.body.measure import MeasurementSet

STEPS = 10
PRIOR = 0.05  # cm^2 of residual worth one prior SD of slider movement: almost exact, then nearest the draw
MACRO_PROBE = 0.02
MAX_STEP = 0.35  # per slider and step: keeps the linearisation honest where hull points switch
DAMPING = 1.0  # initial Levenberg-Marquardt damping (cm^2 per slider unit^2)


@dataclass(frozen=True)
class Unknowns:
    """Box and prior of the unknowns x = [height slider, weight slider, local amounts...]."""

    lo: np.ndarray
    hi: np.ndarray
    sd: np.ndarray  # prior SD per unknown (slider units)


class LocalGradient:
    """d measurement / d local amount, from vertex gradients and fixed dense target deltas."""

    def __init__(self, ms: MeasurementSet, names: list[str], incr: np.ndarray, decr: np.ndarray, probe: np.ndarray):
        """`incr`/`decr`: [P, V*3] dense deltas of one unit of each local amount above / below 0
        (mirrored twins included); `probe`: one body [V, 3] to learn which vertices each measurement reads."""
        self.ms, self.names = ms, names
        p = len(incr)
        self.blocks = []
        for used, _ in ms.jacobian(probe[None], names):
            cols = (used[:, None] * 3 + np.arange(3)).ravel()
            self.blocks.append((cols, incr[:, cols].astype(np.float32), decr[:, cols].astype(np.float32)))
        self.count = p

    def __call__(self, vertices: np.ndarray, amounts: np.ndarray, macro: np.ndarray) -> np.ndarray:
        """[N, M, E + P] at bodies [N, V, 3] whose local amounts are `amounts` [N, P]: first the
        columns of the E macro sliders, whose body derivatives are `macro` [N, E, V*3], then the
        local amounts. In float32: this only steers the step, which is then checked in float64."""
        n = len(vertices)
        out = np.zeros((n, len(self.names), macro.shape[1] + self.count))
        jac = self.ms.jacobian(vertices.astype(np.float32), self.names)
        for m, ((_, g), (cols, incr, decr)) in enumerate(zip(jac, self.blocks)):
            flat = g.reshape(n, -1)
            out[:, m, : macro.shape[1]] = np.einsum("nk,nek->ne", flat, macro[:, :, cols])
            out[:, m, macro.shape[1]:] = np.where(amounts >= 0, flat @ incr.T, -(flat @ decr.T))
        return out


def solve(bodies: Callable[[np.ndarray], np.ndarray], gradient: LocalGradient, targets: np.ndarray,
          x0: np.ndarray, unknowns: Unknowns, steps: int = STEPS) -> tuple[np.ndarray, np.ndarray]:
    """(x [N, 2 + P], measured [N, M]) meeting `targets` [N, M] as closely as the sliders allow.

    `bodies(x)` -> [N, V, 3] builds the bodies of unknowns x; x0 is each body's draw (the start).
    A step that raises a body's cost is undone and that body's damping raised (Levenberg-Marquardt):
    hull points switching and clipped sliders make the linear model wrong now and then."""
    ms, names = gradient.ms, gradient.names
    prior = PRIOR / unknowns.sd**2
    x = np.clip(x0, unknowns.lo, unknowns.hi)
    vertices = bodies(x)
    f = ms.evaluate(vertices, names)
    cost = _cost(targets - f, x - x0, prior)
    damping = np.full(len(x), DAMPING)
    for step in range(steps):
        jac = gradient(vertices, x[:, 2:], _macro_deltas(bodies, vertices, x, unknowns))
        gram = np.einsum("nmi,nmj->nij", jac, jac)
        lhs = gram + np.eye(x.shape[1]) * prior + damping[:, None, None] * np.eye(x.shape[1])
        rhs = np.einsum("nmi,nm->ni", jac, targets - f) - prior * (x - x0)
        dx = np.linalg.solve(lhs, rhs[..., None])[..., 0]
        trial = np.clip(x + np.clip(dx, -MAX_STEP, MAX_STEP), unknowns.lo, unknowns.hi)
        trial_vertices = bodies(trial)
        trial_f = ms.evaluate(trial_vertices, names)
        trial_cost = _cost(targets - trial_f, trial - x0, prior)
        better = trial_cost < cost
        x[better], f[better], cost[better], vertices[better] = (trial[better], trial_f[better], trial_cost[better],
                                                              trial_vertices[better])
        damping = np.where(better, damping / 3, damping * 4)
    return x, f


def _cost(residual: np.ndarray, offset: np.ndarray, prior: np.ndarray) -> np.ndarray:
    return np.einsum("nm,nm->n", residual, residual) + np.einsum("ni,ni,i->n", offset, offset, prior)


def _macro_deltas(bodies, vertices: np.ndarray, x: np.ndarray, unknowns: Unknowns) -> np.ndarray:
    """[N, 2, V*3] finite-difference body derivatives of the height and weight sliders (cheap: a
    blend each, the measurements' gradients do the rest)."""
    out = np.zeros((len(x), 2, vertices[0].size), dtype=np.float32)
    for j in range(2):
        step = np.where(x[:, j] > (unknowns.lo[j] + unknowns.hi[j]) / 2, -MACRO_PROBE, MACRO_PROBE)
        probe = x.copy()
        probe[:, j] += step
        out[:, j] = ((bodies(probe) - vertices) / step[:, None, None]).reshape(len(x), -1)
    return out
