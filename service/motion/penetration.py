"""Arms that go through the body: measured, and kept out by abducting the upper arm.

A thin performer's arm swing drives a heavy body's hand through its thigh or its forearm into its
belly. The torso and thigh bones are *solids*: the body vertices a bone dominates, described in the
bone's rest frame as a radial height map (for each slice along the bone and each angle around it,
the surface's distance from the bone's axis; the torso and a thigh are star-shaped about their
bones, so this is their surface). An arm vertex, skinned and moved into a solid bone's rest frame,
lies inside by `map - radius` when that is positive: its penetration depth (radial, so never less
than the distance to the surface).

Where an arm's deepest vertex would go deeper than `bound`, the upper arm is turned about the
shoulder so that vertex moves straight out of the solid it is in (out of a thigh or the hip's side
that is an abduction; out of a belly it also lifts the arm forwards), by its depth over its
distance from the shoulder; the turn is spread over neighbouring frames (a max filter, then
Gaussian smoothing) so the arm eases out and back, and a few passes settle it. A wider body thus
gets a proportionally larger correction, and a body the source fits gets none. Only frames where
an arm joint comes near a solid's envelope are skinned at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d, maximum_filter1d

from service.geometry import quat
from service.motion.anatomy import Anatomy
from service.motion.skeleton import children, subtree

__all__ = ["Solid", "solid_of", "depths", "limit_penetration"]

_SLICES, _ANGLES = 20, 36
_PASSES = 8
# The checked points (support points of forearm and hand) are kept this far outside: the vertices
# between them, not checked, then stay out too.
_CLEARANCE = 0.01
_EASE_S = 0.15  # the correction spreads over this many seconds either side of a penetration


@dataclass(frozen=True)
class Solid:
    """A bone's body part as a radial map: `radius[s, a]` (m) over slices `s` along `axis` between
    `extent` (m from `head`) and angles `a` around it in the (`basis[0]`, `basis[1]`) plane."""

    bone: int
    head: np.ndarray
    axis: np.ndarray
    basis: np.ndarray
    extent: tuple[float, float]
    radius: np.ndarray

    def _cells(self, local: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Slice index (-1 outside), angle index and radius of rest-frame points [..., 3]."""
        d = local - self.head
        along = d @ self.axis
        radial = d - along[..., None] * self.axis
        lo, hi = self.extent
        s = np.floor((along - lo) / max(hi - lo, 1e-9) * _SLICES).astype(np.int64)
        s = np.where((s >= 0) & (s < _SLICES), s, -1)
        angle = np.arctan2(radial @ self.basis[1], radial @ self.basis[0])
        a = np.floor((angle + np.pi) / (2 * np.pi) * _ANGLES).astype(np.int64) % _ANGLES
        return s, a, np.linalg.norm(radial, axis=-1)

    def depth(self, local: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Penetration depth (m, 0 outside) of rest-frame points [..., 3] into the solid grown by
        `margin` (m)."""
        d = local - self.head
        along = d @ self.axis
        r2 = np.einsum("...i,...i->...", d, d) - along * along
        lo, hi = self.extent
        reach = self.radius.max() + margin
        maybe = (along >= lo) & (along < hi) & (r2 < reach * reach)  # only these need a cell
        out = np.zeros(local.shape[:-1])
        if maybe.any():
            s, a, r = self._cells(local[maybe])
            surface = np.where(s >= 0, self.radius[np.maximum(s, 0), a] + margin, 0.0)
            out[maybe] = np.maximum(surface - r, 0.0)
        return out


def solid_of(bone: int, head: np.ndarray, tail: np.ndarray, vertices: np.ndarray) -> Solid:
    """The solid of `bone` (rest `head` -> `tail`) from the rest `vertices` [N, 3] it dominates."""
    axis = quat.unit(np.asarray(tail, float) - head)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    e1 = quat.unit(np.cross(axis, helper))
    basis = np.stack([e1, np.cross(axis, e1)])
    along = (vertices - head) @ axis
    empty = Solid(bone, np.asarray(head, float), axis, basis, (float(along.min()), float(along.max())),
                  np.zeros((_SLICES, _ANGLES)))
    s, a, r = empty._cells(vertices)
    radius = np.zeros((_SLICES, _ANGLES))
    np.maximum.at(radius, (s[s >= 0], a[s >= 0]), r[s >= 0])
    # A bin no vertex fell in takes its neighbours' radius around the slice (never inventing volume
    # where a slice has no surface at all).
    ring = np.maximum(np.roll(radius, 1, axis=1), np.roll(radius, -1, axis=1))
    radius = np.where(radius > 0, radius, ring)
    return Solid(empty.bone, empty.head, axis, basis, empty.extent, radius)


def depths(points: np.ndarray, world: np.ndarray, positions: np.ndarray, rest: np.ndarray,
           solids: list[Solid]) -> np.ndarray:
    """Deepest penetration [F, N] of world points [F, N, 3] into any solid at each frame."""
    return _deepest(points, world, positions, rest, solids)[0]


def _deepest(points: np.ndarray, world: np.ndarray, positions: np.ndarray, rest: np.ndarray,
             solids: list[Solid], margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Deepest penetration [F, N] and which solid it is in [F, N] (index into `solids`)."""
    depth = np.zeros(points.shape[:2])
    which = np.zeros(points.shape[:2], dtype=np.int64)
    for i, solid in enumerate(solids):
        b = solid.bone
        r = quat.to_matrix(world[:, b])  # local = R^T (p - pos) + rest, as row vectors (p - pos) R
        d = solid.depth(np.matmul(points - positions[:, b, None], r) + rest[b], margin)
        deeper = d > depth
        depth = np.where(deeper, d, depth)
        which = np.where(deeper, i, which)
    return depth, which


def _outward(point: np.ndarray, world: np.ndarray, positions: np.ndarray, rest: np.ndarray,
             solid: Solid) -> np.ndarray:
    """World direction [F, 3] straight out of `solid` (radially from its bone) at points [F, 3]."""
    r = quat.to_matrix(world[:, solid.bone])
    local = np.matmul((point - positions[:, solid.bone])[:, None], r)[:, 0] + rest[solid.bone] - solid.head
    radial = local - (local @ solid.axis)[:, None] * solid.axis
    return np.matmul(r, quat.unit(radial, eps=1e-9)[..., None])[..., 0]


def _near(points_rest: np.ndarray, weights: np.ndarray, world: np.ndarray, positions: np.ndarray,
          rest: np.ndarray, solids: list[Solid]) -> np.ndarray:
    """Frames [F] bool where some arm joint comes within its vertices' reach of a solid's envelope
    (a cheap test on joints that spares skinning the arm on the frames it is clear of the body)."""
    joints = np.flatnonzero(weights.any(axis=0))
    owner = joints[np.argmax(weights[:, joints], axis=1)]
    reach = np.array([np.linalg.norm(points_rest[owner == j] - rest[j], axis=1).max(initial=0.0) for j in joints])
    near = np.zeros(len(world), dtype=bool)
    for solid in solids:
        b = solid.bone
        r = quat.to_matrix(world[:, b])
        local = np.matmul(positions[:, joints] - positions[:, b, None], r) + rest[b] - solid.head
        along = local @ solid.axis
        radius = np.linalg.norm(local - along[..., None] * solid.axis, axis=-1)
        lo, hi = solid.extent
        # the widest slice within reach along the bone, per joint and frame
        cell = np.clip(((along + reach - lo) / max(hi - lo, 1e-9) * _SLICES).astype(np.int64), 0, _SLICES - 1)
        first = np.clip(((along - reach - lo) / max(hi - lo, 1e-9) * _SLICES).astype(np.int64), 0, _SLICES - 1)
        envelope = _window_max(solid.radius.max(axis=1), first, cell)
        inside = (along > lo - reach) & (along < hi + reach) & (radius < envelope + reach)
        near |= inside.any(axis=1)
    return near


def _window_max(values: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """max(values[lo:hi + 1]) elementwise for index arrays `lo` <= `hi` (a table over all pairs)."""
    n = len(values)
    table = np.full((n, n), -np.inf)
    for i in range(n):
        table[i, i:] = np.maximum.accumulate(values[i:])
    return table[lo, hi]


def _push(world: np.ndarray, positions: np.ndarray, joints: np.ndarray, shoulder: int, turn: np.ndarray) -> None:
    """Turn `joints` (an arm's subtree) about the shoulder joint by rotation vectors `turn` [F, 3]."""
    angle = np.linalg.norm(turn, axis=1)
    axis = np.where(angle[:, None] > 1e-12, turn / np.maximum(angle, 1e-12)[:, None], [1.0, 0.0, 0.0])
    q = quat.from_axis_angle(axis, angle)[:, None]
    pivot = positions[:, shoulder, None].copy()
    world[:, joints] = quat.multiply(q, world[:, joints])
    positions[:, joints] = pivot + quat.rotate(q, positions[:, joints] - pivot)


def limit_penetration(world: np.ndarray, positions: np.ndarray, rest: np.ndarray, parents: np.ndarray,
                      anatomy: Anatomy, arms: list[tuple[np.ndarray, np.ndarray]], solids: list[Solid],
                      fps: float, bound: float = 0.003) -> np.ndarray:
    """Turn the upper arms out of the torso and thighs where their points would go deeper than
    `bound` (m), in place. `arms` holds per side (left, right) the rest points of that arm [N, 3]
    with dense skin weights [N, J]. Returns the turn applied [2, F] (radians)."""
    from service.motion.contact import skin_points

    kids = children(parents)
    applied = np.zeros((2, len(world)))
    ease = max(1, int(round(_EASE_S * fps)))
    for side, (points, weights) in enumerate(arms):
        shoulder = anatomy.chains[("upperarm_l", "upperarm_r")[side]].joints[0]
        joints = np.array(subtree(kids, shoulder), dtype=np.int64)
        candidates = _near(points, weights, world, positions, rest, solids)
        for _ in range(_PASSES):
            frames = np.flatnonzero(candidates)
            if not len(frames):
                break
            w, p = world[frames], positions[frames]
            skinned = skin_points(points, weights, rest, w, p)
            depth, which = _deepest(skinned, w, p, rest, solids, _CLEARANCE)
            k = np.argmax(depth, axis=1)
            rows = np.arange(len(frames))
            worst = depth[rows, k]
            if worst.max() <= bound:
                break
            normal = np.zeros((len(frames), 3))
            for i in np.unique(which[rows, k]):
                sel = which[rows, k] == i
                normal[sel] = _outward(skinned[rows[sel], k[sel]], w[sel], p[sel], rest, solids[i])
            lever = skinned[rows, k] - p[:, shoulder]
            axis = quat.unit(np.cross(lever, normal), eps=1e-9)
            size = np.where(worst > bound, (worst + bound) / np.maximum(np.linalg.norm(lever, axis=1), 0.05), 0.0)
            turn = np.zeros((len(world), 3))
            turn[frames] = axis * size[:, None]
            magnitude = np.zeros(len(world))
            magnitude[frames] = size
            magnitude = gaussian_filter1d(maximum_filter1d(magnitude, 2 * ease + 1), ease / 2.0, mode="nearest")
            direction = quat.unit(gaussian_filter1d(turn, ease, axis=0, mode="nearest"), eps=1e-9)
            _push(world, positions, joints, shoulder, direction * magnitude[:, None])
            applied[side] += magnitude
            deep = np.zeros(len(world))
            deep[frames] = worst > bound
            candidates = maximum_filter1d(deep, 2 * ease + 1) > 0  # the next pass looks where it went in
    return applied
