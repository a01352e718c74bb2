"""The retarget's target: a rig placed on one body, with the foot vertices that can touch the floor.

This is where the rig and the body meet motion: `service.motion` only knows joint trees and
arrays (`TargetSkeleton`), the rig layer knows bones and skin weights.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from service.body.assets import BODY_VERTEX_COUNT
from service.motion.anatomy import MatchError, analyse_skeleton
from service.motion.penetration import arm_points, solid_of
from service.motion.retarget import TargetSkeleton
from service.motion.skeleton import children, subtree
from service.rig.rig import Rig, load_rig

if TYPE_CHECKING:  # an auto-rigged mesh's rig, skinned like a `Rig` (`service.assembly.autorigged`)
    from service.rig.autorig import AutoRig

_SUPPORT_DIRECTIONS = 2048
_ARM_DIRECTIONS = 512  # support directions of each forearm and hand checked against torso and thighs
_REST_CLEARANCE = 0.01  # m: arm vertices closer than this to them at rest (the armpit) are not checked
_SCAN_LIMIT = 200_000  # directions x points below which a plain scan beats the convex hull


class RigAnalysisError(RuntimeError):
    """The service's own rig, placed on a body, is not a recognisable biped: a defect of the rig
    or the body model, never the client's input (so not an `InputRejected`)."""


def target_from_body(vertices: np.ndarray, rig: Rig | str) -> TargetSkeleton:
    """The rig (a `Rig` or its name) placed on `vertices` [19158, 3], with sole candidates."""
    rig = load_rig(rig) if isinstance(rig, str) else rig
    vertices = np.asarray(vertices, dtype=np.float64)
    heads, tails = rig.heads(vertices), rig.tails(vertices)
    parents = np.asarray(rig.parents, dtype=np.int64)
    sole, weights = _sole_candidates(vertices[:BODY_VERTEX_COUNT], rig, parents, heads, tails)
    arms, solids = _arms_and_solids(vertices[:BODY_VERTEX_COUNT], rig, parents, heads, tails)
    return TargetSkeleton(list(rig.bones), parents, heads, tails, sole, weights, arms, solids)


@dataclass(frozen=True, eq=False)
class _Skin:
    """A rig's skin on its mesh's first vertices (joints and weights [V, 4], each vertex's dominant
    joint [V]) and the vertex set of every part asked for: topology facts, the same on every body,
    so kept per `Rig` (`_skin`). Arrays handed out are read-only: callers share them."""

    joints: np.ndarray
    weights: np.ndarray
    dominant: np.ndarray
    parts: dict = field(default_factory=dict)

    @classmethod
    def of(cls, rig: Rig | AutoRig, count: int) -> "_Skin":
        joints, weights = np.asarray(rig.skin_joints[:count]), np.asarray(rig.skin_weights[:count])
        return cls(joints, weights, _frozen(joints[np.arange(len(joints)), np.argmax(weights, axis=1)]))

    def members(self, part: tuple[int, ...], any_weight: bool) -> np.ndarray:
        """Sorted vertices with some weight on a joint of `part` (`any_weight`), else dominated by one."""
        key = (part, any_weight)
        if key not in self.parts:
            mask = np.isin(self.joints, part).any(axis=1) if any_weight else np.isin(self.dominant, part)
            self.parts[key] = _frozen(np.flatnonzero(mask))
        return self.parts[key]


def _skin(rig: Rig | AutoRig, count: int) -> _Skin:
    """`_Skin` of `rig` on `count` vertices: kept for the service's rigs, afresh for an auto-rig
    (one mesh's, never seen again)."""
    return _rig_skin(rig, count) if isinstance(rig, Rig) else _Skin.of(rig, count)


@lru_cache(maxsize=8)
def _rig_skin(rig: Rig, count: int) -> _Skin:
    return _Skin.of(rig, count)


def _dense(joints: np.ndarray, weights: np.ndarray, count: int) -> np.ndarray:
    dense = np.zeros((len(joints), count))
    np.add.at(dense, (np.repeat(np.arange(len(joints)), joints.shape[1]), joints.ravel()), weights.ravel())
    return dense / dense.sum(axis=1, keepdims=True)


def _arms_and_solids(body: np.ndarray, rig: Rig | AutoRig, parents: np.ndarray, heads: np.ndarray,
                     tails: np.ndarray) -> tuple[tuple, tuple]:
    """The torso and thigh bones as solids (from the vertices each dominates), and per arm up to
    support points of its forearm and of its hand among the vertices clear of them at rest."""
    anatomy = analyse_skeleton(parents, heads, dict(enumerate(tails)))  # `_sole_candidates`' own, kept
    skin = _skin(rig, len(body))
    joints, weights = skin.joints, skin.weights
    bones = [anatomy.hips, *anatomy.chains["spine"].joints, anatomy.chest,
             *anatomy.chains["thigh_l"].owners, *anatomy.chains["thigh_r"].owners]
    owned = {b: skin.members((b,), False) for b in dict.fromkeys(bones)}
    solids = tuple(solid_of(b, heads[b], tails[b], body[m]) for b, m in owned.items() if len(m) >= 20)
    kids = children(parents)
    directions = _sphere_directions(_ARM_DIRECTIONS)
    parts = []  # per side, the vertices of each part
    for side in ("l", "r"):
        # Forearm and hand (the upper arm always touches the chest at the armpit): the support
        # points of each, the first to go in when it moves into a solid (it is nearly rigid).
        forearm = anatomy.chains[f"forearm_{side}"].joints[0]
        hand = anatomy.chains[f"hand_{side}"].joints[0] if anatomy.chains[f"hand_{side}"].joints else forearm
        whole = set(subtree(kids, forearm))
        split = [whole - set(subtree(kids, hand)), set(subtree(kids, hand))] if hand != forearm else [whole]
        parts.append([skin.members(tuple(sorted(part)), False) for part in split])
    # Clear of every solid at rest: all parts of both arms in one test per solid.
    every = np.concatenate([m for side in parts for m in side])
    clear = np.ones(len(every), dtype=bool)
    for solid in solids:
        clear &= solid.depth(body[every], _REST_CLEARANCE) == 0
    clear = iter(np.split(clear, np.cumsum([len(m) for side in parts for m in side])[:-1]))
    arms = []
    for side in parts:
        picked = []
        for members in side:
            members = members[next(clear)]
            if len(members):
                picked.append(members[_lowest_along(-directions, body[members])])
        members = np.unique(np.concatenate(picked)) if picked else np.zeros(0, dtype=np.int64)
        arms.append(arm_points(body[members], _dense(joints[members], weights[members], len(parents)), heads, parents))
    return tuple(arms), solids


def _sole_candidates(
    body: np.ndarray, rig: Rig | AutoRig, parents: np.ndarray, heads: np.ndarray, tails: np.ndarray
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Support points of each foot's skinned vertices in 2048 directions, of the whole foot and of
    each of its parts (the lowest point of a nearly rigid part in any orientation is one of them,
    to a fraction of a millimetre), with
    their skin weights as dense rows; None when no body vertex is skinned to a foot."""
    try:
        anatomy = analyse_skeleton(parents, heads, dict(enumerate(tails)))
    except MatchError as exc:
        raise RigAnalysisError(f"rig {rig.name!r} on this body: {exc}") from exc
    skin = _skin(rig, len(body))
    joints, weights = skin.joints, skin.weights
    kids = children(parents)
    directions = _sphere_directions(_SUPPORT_DIRECTIONS)
    picked = []
    for side in ("l", "r"):
        foot = subtree(kids, anatomy.chains[f"foot_{side}"].joints[0])
        # Per rigid part (foot, toes): the toes bend, so support points of the whole foot miss
        # the toe tips when they do.
        for part in [foot] + [[j] for j in foot]:
            members = skin.members(tuple(part), len(part) > 1)
            if len(members):
                picked.append(members[_lowest_along(directions, body[members])])
    if not picked:
        return None, None
    idx = np.unique(np.concatenate(picked))
    return body[idx], _dense(joints[idx], weights[idx], len(parents))


def _lowest_along(directions: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Sorted indices of the `points` [N, 3] lowest along some of `directions` [D, 3] (the first
    of equals). Only points on their convex hull can be (its vertices, and the points qhull finds
    within rounding of a facet), so only those are scanned: about a hundred of a part's hundreds
    or thousands, where the [D, N] products were most of the rig's placement on a body. A small
    part (a forearm's few hundred points) is scanned whole: cheaper than its hull."""
    on = np.arange(len(points))
    if len(directions) * len(points) > _SCAN_LIMIT:
        try:
            hull = ConvexHull(points)
            on = np.union1d(hull.vertices, hull.coplanar[:, 0])
        except QhullError:  # flat or too few points: scan them all
            pass
    return on[np.unique(np.argmin(directions @ points[on].T, axis=1))]


@lru_cache(maxsize=4)
def _sphere_directions(count: int) -> np.ndarray:
    """Nearly uniform unit vectors (Fibonacci sphere)."""
    k = np.arange(count) + 0.5
    y = 1.0 - 2.0 * k / count
    r = np.sqrt(1.0 - y * y)
    phi = np.pi * (3.0 - np.sqrt(5.0)) * k
    return _frozen(np.stack([r * np.cos(phi), y, r * np.sin(phi)], axis=1))


def _frozen(array: np.ndarray) -> np.ndarray:
    """`array`, read-only: the caches above hand the same array to every caller."""
    array.flags.writeable = False
    return array


__all__ = ["RigAnalysisError", "target_from_body"]
