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
gets a proportionally larger correction, and a body the source fits gets none.

Speed (the check runs on every output frame, several passes per arm): the checked points are
grouped into small clusters (`ArmPoints`) whose points can never be farther from the cluster's
skinned centroid than a bound that holds in any pose; per frame only the centroids are placed in
each solid's frame, and only the clusters within reach of a solid's widest nearby slices are looked
at point by point, all frames and solids at once, in single precision (the depths it finds agree
with `depths`, the plain reference, to well under a micrometre).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d, maximum_filter1d

from service.geometry import quat
from service.motion.anatomy import Anatomy
from service.motion.skeleton import children, subtree
from service.motion.skinning import blend_of, skin_matrices, used_bones

__all__ = ["Solid", "solid_of", "depths", "ArmPoints", "arm_points", "limit_penetration"]

_SLICES, _ANGLES = 20, 36
_PASSES = 8
# The checked points (support points of forearm and hand) are kept this far outside: the vertices
# between them, not checked, then stay out too.
_CLEARANCE = 0.01
_EASE_S = 0.15  # the correction spreads over this many seconds either side of a penetration
_CLUSTER_SIZE = 4  # checked points per cluster, about
_WEIGHT_SCALE = 0.3  # m: clustering counts a whole skin weight of difference as this far apart
_SLACK = 1e-4  # m added to the float32 culling bounds, far above their rounding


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
    envelope: np.ndarray  # [s0, s1]: the largest radius over slices s0..s1 (s0 <= s1)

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
    e1 = quat.unit(quat.cross(axis, helper))
    basis = np.stack([e1, quat.cross(axis, e1)])
    along = (vertices - head) @ axis
    empty = Solid(bone, np.asarray(head, float), axis, basis, (float(along.min()), float(along.max())),
                  np.zeros((_SLICES, _ANGLES)), np.zeros((_SLICES, _SLICES)))
    s, a, r = empty._cells(vertices)
    radius = np.zeros((_SLICES, _ANGLES))
    np.maximum.at(radius, (s[s >= 0], a[s >= 0]), r[s >= 0])
    # A bin no vertex fell in takes its neighbours' radius around the slice (never inventing volume
    # where a slice has no surface at all).
    ring = np.maximum(np.roll(radius, 1, axis=1), np.roll(radius, -1, axis=1))
    radius = np.where(radius > 0, radius, ring)
    # envelope[i, j] = max(widest[i:j + 1]): a running maximum along each row from its diagonal
    # (radii are >= 0, so the zeros left of it change nothing).
    upper = np.triu(np.ones((_SLICES, _SLICES), dtype=bool))
    envelope = np.where(upper, np.maximum.accumulate(np.where(upper, radius.max(axis=1), 0.0), axis=1), 0.0)
    return Solid(empty.bone, empty.head, axis, basis, empty.extent, radius, envelope)


def depths(points: np.ndarray, world: np.ndarray, positions: np.ndarray, rest: np.ndarray,
           solids: list[Solid]) -> np.ndarray:
    """Deepest penetration [F, N] of world points [F, N, 3] into any solid at each frame (every
    point in every solid: the reference the culled `_probe` must agree with)."""
    depth = np.zeros(points.shape[:2])
    for solid in solids:
        r = quat.to_matrix(world[:, solid.bone])  # local = R^T (p - pos) + rest, as row vectors (p - pos) R
        depth = np.maximum(depth, solid.depth(np.matmul(points - positions[:, solid.bone, None], r) + rest[solid.bone]))
    return depth


@dataclass(frozen=True)
class ArmPoints:
    """An arm's checked points: rest positions [N, 3], dense skin weights [N, J], their skinning
    blend over the bones `used` (`service.motion.skinning`), and a grouping into clusters of nearby,
    similarly weighted points: cluster `k` is points `order[start[k]:start[k + 1]]`. `centres`
    [4B, K] skins each cluster's centroid; no point of cluster `k` can lie farther than `reach[k]`
    from it in any pose, so a cluster clear of every solid is never looked at point by point."""

    points: np.ndarray
    weights: np.ndarray
    used: np.ndarray
    blend: np.ndarray  # float32, as `centres`: the checks skin in single precision
    order: np.ndarray
    start: np.ndarray
    centres: np.ndarray
    reach: np.ndarray


def arm_points(points: np.ndarray, weights: np.ndarray, rest: np.ndarray, parents: np.ndarray) -> ArmPoints:
    """`ArmPoints` of rest `points` [N, 3] with dense `weights` [N, J] on the rig (`rest`, `parents`).

    The reach bound: a point's offset from its cluster's skinned centroid is
    `sum_b R_b (g_b - mean g_b) + sum_b (w_b - mean w_b) (pos_b - pos_r)` (g_b = w_b (p - rest_b), any
    joint r, as the weight differences sum to 0), and `|pos_b - pos_r|` never exceeds the bone
    lengths along the tree between them."""
    used = used_bones(weights)
    blend = blend_of(points, weights, rest, used)
    cluster = _clusters(np.concatenate([points, _WEIGHT_SCALE * weights[:, used]], axis=1),
                        max(1, int(np.ceil(len(points) / _CLUSTER_SIZE))))
    one_hot = np.eye(cluster.max() + 1 if len(cluster) else 0)[cluster]  # [N, K]
    centres = blend @ (one_hot / np.maximum(one_hot.sum(axis=0), 1))
    per_bone = (blend - centres[:, cluster]).reshape(len(used), 4, -1)  # [B, 4, N]
    spread = np.linalg.norm(per_bone[:, :3], axis=1).sum(axis=0)  # [N]
    tree = _tree_distances(rest, parents, used)  # [B, B]
    bound = spread[:, None] + np.abs(per_bone[:, 3]).T @ tree  # [N, r]: with each used joint as r
    order = np.argsort(cluster, kind="stable")
    start = np.r_[0, np.cumsum(np.bincount(cluster, minlength=one_hot.shape[1]))]
    reach = np.maximum.reduceat(bound[order], start[:-1], axis=0).min(axis=1) if len(order) else np.zeros(0)
    return ArmPoints(points, weights, used, blend.astype(np.float32), order, start, centres.astype(np.float32), reach)


def _clusters(features: np.ndarray, count: int, iterations: int = 10) -> np.ndarray:
    """Cluster of each row of `features` [N, D]: k-means from farthest-point seeds (deterministic)."""
    if not len(features):
        return np.zeros(0, dtype=np.int64)
    # Squared distances between all rows at once (a few hundred): the seeding loop is then only
    # a minimum and an argmax per seed.
    square = np.einsum("nd,nd->n", features, features)
    apart = np.maximum(square[:, None] + square[None] - 2 * features @ features.T, 0.0)
    seeds = [0]
    gap = apart[0].copy()
    for _ in range(1, min(count, len(features))):
        seeds.append(int(np.argmax(gap)))
        np.minimum(gap, apart[seeds[-1]], out=gap)
    centre = features[seeds]

    def nearest(centre: np.ndarray) -> np.ndarray:
        return np.argmin(np.sum(centre * centre, axis=1) - 2 * features @ centre.T, axis=1)

    for _ in range(iterations):
        label = nearest(centre)
        size = np.bincount(label, minlength=len(centre))[:, None]
        total = np.eye(len(centre))[label].T @ features
        centre = np.where(size > 0, total / np.maximum(size, 1), centre)
    return np.unique(nearest(centre), return_inverse=True)[1]  # no empty clusters


def _tree_distances(rest: np.ndarray, parents: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """Bone length along the tree between every two of `joints` [B] ([B, B], m)."""
    length = np.linalg.norm(rest[1:] - rest[parents[1:]], axis=1)
    depth = np.zeros(len(parents))
    above = np.eye(len(parents), dtype=bool)  # above[j, a]: a is j or one of its ancestors
    for j in range(1, len(parents)):
        depth[j] = depth[parents[j]] + length[j - 1]
        above[j] |= above[parents[j]]
    shared = above[joints][:, None] & above[joints][None]  # [B, B, J] common ancestors
    lowest = np.where(shared, depth, -np.inf).max(axis=2)  # the deepest one's depth
    return depth[joints][:, None] + depth[joints][None] - 2 * lowest


@dataclass(frozen=True)
class _Stack:
    """The solids' constants stacked for evaluating all of them at once (S solids)."""

    bones: np.ndarray  # [S]
    frame: np.ndarray  # [S, 3, 3] rows: axis, basis[0], basis[1] (rest frame)
    origin: np.ndarray  # [S, 3] head - rest of the bone: the head relative to the bone's joint
    lo: np.ndarray  # [S, 1]
    hi: np.ndarray  # [S, 1]
    scale: np.ndarray  # [S, 1] slices per metre
    radius: np.ndarray  # [S, SLICES, ANGLES]
    widest2: np.ndarray  # [S, SLICES] float32: (the widest radius over the angles + margin + slack)^2
    envelope: np.ndarray  # [S, SLICES, SLICES]
    lo32: np.ndarray  # lo and scale in float32, for the float32 tests
    scale32: np.ndarray

    @classmethod
    def of(cls, solids: list[Solid], rest: np.ndarray, margin: float) -> "_Stack":
        lo = np.array([[s.extent[0]] for s in solids])
        hi = np.array([[s.extent[1]] for s in solids])
        scale = _SLICES / np.maximum(hi - lo, 1e-9)
        widest = np.stack([s.radius.max(axis=1) for s in solids])
        return cls(np.array([s.bone for s in solids]), np.stack([np.vstack([s.axis, s.basis]) for s in solids]),
                   np.stack([s.head - rest[s.bone] for s in solids]), lo, hi, scale,
                   np.stack([s.radius for s in solids]), ((widest + margin + _SLACK) ** 2).astype(np.float32),
                   np.stack([s.envelope for s in solids]), lo.astype(np.float32), scale.astype(np.float32))


def _reach_table(arm: ArmPoints, stack: _Stack, margin: float) -> tuple[np.ndarray, int]:
    """Squared radius [S, K, L] within which cluster `k`'s centroid, in slice `c - offset` of solid
    `s` (clipped to the table), can have a point inside the solid grown by `margin` (-1: none can):
    the widest slice within the cluster's reach along the bone, plus margin and reach."""
    width = (stack.hi - stack.lo) / _SLICES  # [S, 1]
    steps = np.ceil(arm.reach[None] / width).astype(np.int64)  # [S, K] slices the reach spans
    offset = int(steps.max(initial=0)) + 1
    cell = np.arange(-offset, _SLICES + offset)[None, None]  # [1, 1, L]
    first, last = np.clip(cell - steps[..., None], 0, _SLICES - 1), np.clip(cell + steps[..., None], 0, _SLICES - 1)
    widest = stack.envelope[np.arange(len(stack.bones))[:, None, None], first, last]
    valid = (cell + steps[..., None] >= 0) & (cell - steps[..., None] < _SLICES)
    bound = (widest + margin + arm.reach[None, :, None] + _SLACK) ** 2
    return np.where(valid, bound, -1.0).astype(np.float32), offset


def _solid_frames(world: np.ndarray, positions: np.ndarray, stack: _Stack) -> tuple[np.ndarray, np.ndarray]:
    """Per frame and solid: the world rows of its frame (axis, basis) [F, S, 3, 3] and its head in
    that frame [F, S, 3, 1], float32. Turning an arm moves no solid, so once per clip serves both."""
    turn = quat.to_matrix(world[:, stack.bones])  # [F, S, 3, 3]
    axes = np.matmul(stack.frame, turn.transpose(0, 1, 3, 2))
    heads = positions[:, stack.bones] + np.einsum("fsij,sj->fsi", turn, stack.origin)  # [F, S, 3]
    return axes.astype(np.float32), np.einsum("fsij,fsj->fsi", axes, heads)[..., None].astype(np.float32)


def _probe(arm: ArmPoints, world: np.ndarray, positions: np.ndarray, axes: np.ndarray, shift: np.ndarray,
           stack: _Stack, table: tuple[np.ndarray, int],
           margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per frame where some point of `arm` comes near a solid grown by `margin` (`table`:
    `_reach_table` of the same margin): the frame (index), the deepest point's depth (m) and solid
    (index), its position [3] and the world direction straight out of that solid there. `world`
    [F, B, 4] and `positions` [F, B, 3] hold the arm's bones (`arm.used`), `axes` and `shift` the
    solids' frames (`_solid_frames`) on the same frames.

    Points are measured in each solid's frame (along its axis, and across it in its basis): first
    the clusters' centroids, keeping those within reach of a solid's widest slices nearby, then
    the points of those clusters, cell by cell as `Solid.depth` does."""
    count, solids = len(world), len(stack.bones)
    reach, offset = table
    matrices = skin_matrices(world, positions, np.arange(len(arm.used)), np.float32)  # [F*3, 4B]
    centres = (matrices @ arm.centres).reshape(count, 3, -1)  # [F, 3, K]
    # Coordinate-major ([F, 3, S, K]): each coordinate's [S, K] block is contiguous per frame.
    local = np.matmul(axes.transpose(0, 2, 1, 3).reshape(count, 3 * solids, 3), centres)
    local = local.reshape(count, 3, solids, -1) - shift.transpose(0, 2, 1, 3)
    along, across, up = local[:, 0], local[:, 1], local[:, 2]  # [F, S, K] each
    cell = np.clip((along - stack.lo32) * stack.scale32 + offset, 0, reach.shape[2] - 1)
    cell += (np.arange(solids * reach.shape[1], dtype=np.float32) * reach.shape[2]).reshape(solids, -1)
    kept = np.flatnonzero(across * across + up * up < np.take(reach, cell.astype(np.intp)))
    f, k = np.divmod(kept, solids * reach.shape[1])
    s, k = np.divmod(k, reach.shape[1])
    empty = np.zeros(0, dtype=np.int64)
    if not len(f):
        return empty, np.zeros(0), empty, np.zeros((0, 3)), np.zeros((0, 3))
    # The points of the clusters kept, one row per (frame, solid, point), frame by frame.
    size = arm.start[k + 1] - arm.start[k]
    row = np.repeat(np.arange(len(f)), size)
    point = arm.order[np.arange(len(row)) - np.repeat(np.cumsum(size) - size - arm.start[k], size)]
    step = np.r_[True, f[1:] != f[:-1]]  # f is sorted
    frames, slot = f[step], (np.cumsum(step) - 1)[row]
    f, s = f[row], s[row]
    skinned = matrices.reshape(count, -1)[frames].reshape(3 * len(frames), -1) @ arm.blend
    where = slot * len(arm.points) + point
    xyz = [np.take(plane, where) for plane in skinned.reshape(len(frames), 3, -1).transpose(1, 0, 2).reshape(3, -1)]
    pair = f * solids + s
    rows = np.ascontiguousarray(np.concatenate([axes.reshape(-1, 9), shift.reshape(-1, 3)], axis=1).T)
    along, across, up = _project(xyz, [np.take(row, pair) for row in rows])
    cell = np.floor((along - stack.lo32[s, 0]) * stack.scale32[s, 0]).astype(np.int64)
    radial2 = across * across + up * up
    ring = np.clip(cell, 0, _SLICES - 1)
    near = np.flatnonzero((cell >= 0) & (cell < _SLICES) & (radial2 < stack.widest2[s, ring]))
    angle = np.arctan2(up[near], across[near])
    angle = np.floor((angle + np.pi) / (2 * np.pi) * _ANGLES).astype(np.int64) % _ANGLES
    depth = np.zeros(len(f))
    depth[near] = np.maximum(stack.radius[s[near], ring[near], angle] + margin - np.sqrt(radial2[near]), 0.0)
    # Deepest per frame (the first of equals).
    starts = np.flatnonzero(np.r_[True, f[1:] != f[:-1]])
    top = np.maximum.reduceat(depth, starts)
    keep = np.flatnonzero(depth == np.repeat(top, np.diff(np.r_[starts, len(f)])))
    pick = keep[np.r_[True, f[keep][1:] != f[keep][:-1]]]
    out = axes[f[pick], s[pick], 1] * across[pick, None] + axes[f[pick], s[pick], 2] * up[pick, None]
    point = np.stack([x[pick] for x in xyz], axis=1).astype(float)
    return f[pick], depth[pick], s[pick], point, quat.unit(out.astype(float), eps=1e-9)


def _project(points: list[np.ndarray], frame: list[np.ndarray]) -> list[np.ndarray]:
    """Coordinates (along, across, up) in a solid's frame of world points given as x, y, z arrays
    [P]; `frame` holds per point the 9 entries of the frame's world rows, then the head's 3
    coordinates in that frame. Written out per component: far faster than a batch of small 3 x 3
    products."""
    x, y, z = points
    return [x * frame[3 * i] + y * frame[3 * i + 1] + z * frame[3 * i + 2] - frame[9 + i] for i in range(3)]


def _turned(q: np.ndarray, world: np.ndarray, positions: np.ndarray, pivot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World rotations [f, n, 4] and positions [f, n, 3] turned by `q` [f, 4] about `pivot` [f, 3]."""
    return quat.multiply(q[:, None], world), pivot[:, None] + quat.rotate(q[:, None], positions - pivot[:, None])


def limit_penetration(world: np.ndarray, positions: np.ndarray, rest: np.ndarray, parents: np.ndarray,
                      anatomy: Anatomy, arms: list[ArmPoints], solids: list[Solid], fps: float,
                      bound: float = 0.003) -> np.ndarray:
    """Turn the upper arms out of the torso and thighs where their points would go deeper than
    `bound` (m), in place. `arms` holds per side (left, right) the checked points of that arm.
    Returns the turn applied [2, F] (radians).

    Every pass turns the arm about the same point (the shoulder joint, which the turn leaves in
    place), so the passes' turns compose into one rotation per frame: the passes look at the arm's
    bones turned by the turn so far, and the whole arm is turned once at the end."""
    kids = children(parents)
    stack = _Stack.of(solids, rest, _CLEARANCE)
    axes, shift = _solid_frames(world, positions, stack)
    applied = np.zeros((2, len(world)))
    ease = max(1, int(round(_EASE_S * fps)))
    for side, arm in enumerate(arms):
        shoulder = anatomy.chains[("upperarm_l", "upperarm_r")[side]].joints[0]
        pivot = positions[:, shoulder].copy()
        total = quat.identity((len(world),))  # the turn so far
        candidates = np.arange(len(world)) if len(arm.points) else np.zeros(0, dtype=np.int64)
        table = _reach_table(arm, stack, _CLEARANCE)
        for _ in range(_PASSES):
            if not len(candidates):
                break
            w, p = _rows(world, candidates, arm.used), _rows(positions, candidates, arm.used)
            if applied[side].any():
                w, p = _turned(total[candidates], w, p, pivot[candidates])
            rows, worst, which, point, normal = _probe(arm, w, p, axes[candidates], shift[candidates], stack, table,
                                                       _CLEARANCE)
            if not len(rows) or worst.max() <= bound:
                break
            deep = worst > bound
            frames, worst, point, normal = candidates[rows[deep]], worst[deep], point[deep], normal[deep]
            lever = point - pivot[frames]
            axis = quat.unit(np.cross(lever, normal), eps=1e-9)
            size = (worst + bound) / np.maximum(np.linalg.norm(lever, axis=1), 0.05)
            turn = np.zeros((len(world), 3))
            turn[frames] = axis * size[:, None]
            magnitude = np.zeros(len(world))
            magnitude[frames] = size
            magnitude = gaussian_filter1d(maximum_filter1d(magnitude, 2 * ease + 1), ease / 2.0, mode="nearest")
            moved = np.flatnonzero(magnitude > 0)  # exactly 0 beyond the filters' reach: no turn there
            direction = quat.unit(gaussian_filter1d(turn, ease, axis=0, mode="nearest")[moved], eps=1e-9)
            total[moved] = quat.multiply(_rotation(direction * magnitude[moved, None]), total[moved])
            applied[side] += magnitude
            hit = np.zeros(len(world))
            hit[frames] = 1.0
            candidates = np.flatnonzero(maximum_filter1d(hit, 2 * ease + 1) > 0)  # where it went in
        moved = np.flatnonzero(applied[side] > 0)
        if len(moved):
            joints = np.array(subtree(kids, shoulder), dtype=np.int64)
            world[np.ix_(moved, joints)], positions[np.ix_(moved, joints)] = _turned(
                total[moved], _rows(world, moved, joints), _rows(positions, moved, joints), pivot[moved])
    return applied


def _rows(values: np.ndarray, frames: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """`values[frames][:, joints]` ([F, J, k] -> [f, j, k]) as one flat gather: several times faster
    than the 2-d fancy index."""
    at = (frames[:, None] * values.shape[1] + joints[None]).ravel()
    return np.take(values.reshape(-1, values.shape[2]), at, axis=0).reshape(len(frames), len(joints), -1)


def _rotation(turn: np.ndarray) -> np.ndarray:
    """Quaternions [f, 4] of rotation vectors `turn` [f, 3]."""
    angle = np.linalg.norm(turn, axis=1)
    axis = np.where(angle[:, None] > 1e-12, turn / np.maximum(angle, 1e-12)[:, None], [1.0, 0.0, 0.0])
    return quat.from_axis_angle(axis, angle)
