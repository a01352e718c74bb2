"""Solve MakeHuman sliders for measurement targets: batched, damped Gauss-Newton over bodies.

A body is base + w @ dense, with w multilinear in the macro sliders and linear in each local
target's amount (its "incr" target above 0, its "decr" target below). The unknowns per body are a
few macro sliders (the population's: height, weight and muscle) and every local amount. Local
derivatives are analytic: the measurements' vertex-space gradients (`MeasurementSet.jacobian`)
contracted with the targets' dense deltas; the macro sliders' body derivatives come from one-sided
finite differences of the blend (probes step towards the interior, so a clamped slider still has a
slope).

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

STEPS = 16
PRIOR = 0.05  # cm^2 of residual worth one prior SD of slider movement: almost exact, then nearest the draw
MACRO_PROBE = 0.02
MAX_STEP = 0.35  # per slider and step: keeps the linearisation honest where hull points switch
DAMPING = 1.0  # initial Levenberg-Marquardt damping (cm^2 per slider unit^2)
DONE = 0.2  # cm (kg): a body this close to every target is finished


@dataclass(frozen=True)
class Unknowns:
    """Box and prior of the unknowns x = [`macro` macro sliders..., local amounts...]."""

    macro: int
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


def solve(bodies: Callable[[np.ndarray, np.ndarray], np.ndarray], gradient: LocalGradient, targets: np.ndarray,
          x0: np.ndarray, unknowns: Unknowns, steps: int = STEPS) -> tuple[np.ndarray, np.ndarray]:
    """(x [N, E + P], measured [N, M]) meeting `targets` [N, M] as closely as the sliders allow.

    `bodies(x, rows)` -> [R, V, 3] builds the bodies of unknowns x [R, E + P] for rows `rows` of the
    batch; x0 is each body's draw (the start). A step that raises a body's cost is undone and that
    body's damping raised (Levenberg-Marquardt): hull points switching and clipped sliders make the
    linear model wrong now and then. A body within DONE of every target takes no further steps:
    most are there after a few, and the rest get the time."""
    ms, names = gradient.ms, gradient.names
    prior = PRIOR / unknowns.sd**2
    x = np.clip(x0, unknowns.lo, unknowns.hi)
    vertices = bodies(x, np.arange(len(x)))
    f = ms.evaluate(vertices, names)
    cost = _cost(targets - f, x - x0, prior)
    damping = np.full(len(x), DAMPING)
    for _ in range(steps):
        rows = np.flatnonzero(np.abs(targets - f).max(axis=1) > DONE)
        if not len(rows):
            break
        xr, residual = x[rows], targets[rows] - f[rows]
        jac = gradient(vertices[rows], xr[:, unknowns.macro:], _macro_deltas(bodies, vertices[rows], xr, rows, unknowns))
        gram = np.einsum("nmi,nmj->nij", jac, jac)
        lhs = gram + np.eye(x.shape[1]) * prior + damping[rows, None, None] * np.eye(x.shape[1])
        rhs = np.einsum("nmi,nm->ni", jac, residual) - prior * (xr - x0[rows])
        dx = np.linalg.solve(lhs, rhs[..., None])[..., 0]
        trial = np.clip(xr + np.clip(dx, -MAX_STEP, MAX_STEP), unknowns.lo, unknowns.hi)
        trial_vertices = bodies(trial, rows)
        trial_f = ms.evaluate(trial_vertices, names)
        trial_cost = _cost(targets[rows] - trial_f, trial - x0[rows], prior)
        better = trial_cost < cost[rows]
        won = rows[better]
        x[won], f[won], cost[won], vertices[won] = trial[better], trial_f[better], trial_cost[better], trial_vertices[better]
        damping[rows] = np.where(better, damping[rows] / 3, damping[rows] * 4)
    return x, f


def _cost(residual: np.ndarray, offset: np.ndarray, prior: np.ndarray) -> np.ndarray:
    return np.einsum("nm,nm->n", residual, residual) + np.einsum("ni,ni,i->n", offset, offset, prior)


def _macro_deltas(bodies, vertices: np.ndarray, x: np.ndarray, rows: np.ndarray, unknowns: Unknowns) -> np.ndarray:
    """[N, E, V*3] finite-difference body derivatives of the macro sliders (cheap: a blend each,
    the measurements' gradients do the rest)."""
    out = np.zeros((len(x), unknowns.macro, vertices[0].size), dtype=np.float32)
    for j in range(unknowns.macro):
        step = np.where(x[:, j] > (unknowns.lo[j] + unknowns.hi[j]) / 2, -MACRO_PROBE, MACRO_PROBE)
        probe = x.copy()
        probe[:, j] += step
        out[:, j] = ((bodies(probe, rows) - vertices) / step[:, None, None]).reshape(len(x), -1)
    return out
