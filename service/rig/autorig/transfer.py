"""From the embedded simple skeleton to a full rig's joints: points in the simple joints' frames.

A target rig (`game_engine`, `mixamo`, `cmu_mb`) has more joints than the embedded skeleton
(fingers, clavicles, twist-free spines of its own spacing) and its own conventions for where a
joint sits (the spine near the back, not on the medial axis). Every head and tail of the rig is
stored once as an offset from its nearest simple joint, in that joint's frame (x along the joint's
limb, y toward the front, z their cross product) and in skeleton units; the offsets are fitted on
meshes where both are known (population bodies of hm08 topology, auto-rigged, against the rig placed
on them; `tools/fit_autorig.py`), then applied to any embedded skeleton. Pure numpy, batched over points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.rig.autorig.skeleton import Skeleton

__all__ = ["Transfer", "joint_frames", "fit_transfer", "apply_transfer"]

_FRONT = np.array([0.0, 0.0, 1.0])
_UP = np.array([0.0, 1.0, 0.0])


@dataclass(frozen=True)
class Transfer:
    """`anchor` [P] simple joint of each point, `offset` [P, 3] in its frame, skeleton units."""

    anchor: np.ndarray
    offset: np.ndarray


def joint_frames(positions: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """Orthonormal frames [J, 3, 3] (rows: limb axis, front, side) of joints [J, 3].

    The limb axis runs from the joint's parent to its first child (the root: to its first child;
    a leaf: from its parent), so it follows the limb through the joint."""
    parents = skeleton.parents
    first_child = np.full(len(parents), -1)
    for j in range(len(parents) - 1, 0, -1):
        first_child[parents[j]] = j
    start = np.where(parents >= 0, parents, np.arange(len(parents)))
    end = np.where(first_child >= 0, first_child, np.arange(len(parents)))
    axis = positions[end] - positions[start]
    axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
    ref = np.where(np.abs(axis @ _FRONT)[:, None] > 0.9, _UP, _FRONT)
    front = ref - np.sum(ref * axis, axis=1, keepdims=True) * axis
    front /= np.linalg.norm(front, axis=1, keepdims=True)
    return np.stack([axis, front, np.cross(axis, front)], axis=1)


def fit_transfer(simple: np.ndarray, skeleton: Skeleton, scale: np.ndarray, points: np.ndarray) -> Transfer:
    """Offsets of `points` [N, P, 3] from embedded skeletons `simple` [N, J, 3] at `scale` [N] (mesh
    height over the skeleton's), over N bodies: each point's anchor is its nearest joint on the
    mean body, the offset the mean over the bodies (the rig's convention, not one body's quirks)."""
    simple, points = np.asarray(simple), np.asarray(points)
    scale = np.asarray(scale, dtype=np.float64).reshape(-1)
    gap = np.linalg.norm(points.mean(axis=0)[:, None, :] - simple.mean(axis=0)[None], axis=2)
    anchor = np.argmin(gap, axis=1)
    offsets = [np.einsum("pab,pb->pa", joint_frames(s, skeleton)[anchor], p - s[anchor]) / k
               for s, p, k in zip(simple, points, scale)]
    return Transfer(anchor=anchor, offset=np.mean(offsets, axis=0))


def apply_transfer(transfer: Transfer, simple: np.ndarray, skeleton: Skeleton, scale: float) -> np.ndarray:
    """The points [P, 3] of `transfer` on an embedded skeleton `simple` [J, 3] at `scale`."""
    frames = joint_frames(simple, skeleton)[transfer.anchor]
    return simple[transfer.anchor] + scale * np.einsum("pba,pb->pa", frames, transfer.offset)
