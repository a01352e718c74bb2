"""What each joint of a biped skeleton is, from its graph structure and rest-pose geometry.

Names are never needed. Both skeletons (the BVH source in the canonical frame: metres, Y up,
facing +Z, +X = the character's left; the rig on the body, same frame) go through the same
analysis of their rest pose (zero rotations for the source, the bind pose for the rig):

1. Leaves by geometry. A leaf's point is its end site (BVH) or bone tail (rig), else the joint.
   Feet: the lowest leaf on each side (+X left, -X right). Head: the highest leaf. Hands: on each
   side, the leaf outside the legs that is farthest from the hips along the tree (the arm is the
   longest branch; this holds for T-poses, A-poses and arms-down rests alike).
2. Common parents of pairs of leaves: hips = common ancestor of the feet, chest = common ancestor
   of the hands. The neck region is the path chest -> head joint, where the head joint is the
   first joint after the chest that branches (face bones), else the head leaf itself.
3. Limb joints in between. Wrist: the deepest joint on the chest -> hand path whose subtree holds
   two or more leaves (fingers, thumb). Ankle: the first joint after hip and knee from which the
   path runs forward rather than down (the foot). The path from the trunk to the wrist (ankle) is
   split into girdle (clavicle / hip bone, may be empty), upper (upper arm / thigh) and lower
   (forearm / shin) groups by a small exhaustive search scoring: straightness within a group
   (twist-split bones are collinear), the lower/upper length ratio, and a girdle that runs
   sideways from the trunk. Beyond the ankle: foot (ankle -> next joint) and toe (the rest).

The result (`Anatomy`) is a set of *chains*, one per role (`spine`, `neck`, `head`,
`clavicle_l`, `upperarm_l`, `forearm_l`, `hand_l`, `hip_l`, `thigh_l`, `shin_l`, `foot_l`,
`toe_l`, and `_r`), each a joint path plus, for terminal chains, a tip point, and two hubs,
`hips` and `chest`. `service.motion.match` relates the chains of two skeletons.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from service.errors import InputRejected
from service.geometry import quat
from service.motion.skeleton import ancestors, children, common_ancestor, leaves, path, subtree

SIDES = ("l", "r")
_TORSO = ("spine", "neck", "head")
_ARM = ("clavicle", "upperarm", "forearm", "hand")
_LEG = ("hip", "thigh", "shin", "foot", "toe")
#: Every chain role, trunk first, then arms and legs (left before right).
CHAIN_ROLES: tuple[str, ...] = _TORSO + tuple(f"{p}_{s}" for s in SIDES for p in _ARM + _LEG)

# Limb partition score (see module docstring): radians of bend inside a group cost BEND_WEIGHT.
_BEND_WEIGHT = 4.0
_RATIO_SIGMA = {"arm": 0.35, "leg": 0.2}  # thigh and shin are nearly equal in people
_LOWER_OVER_UPPER = {"arm": 0.85, "leg": 1.0}
_GIRDLE_WEIGHT = 2.0
# A girdle (clavicle, hip bone) longer than this fraction of the upper bone costs more and more.
_GIRDLE_OVER_UPPER = 0.6
_GIRDLE_SIGMA = 0.5
#: Lengths (metres, or normalised arc length) at or below this count as zero.
ARC_EPS = 1e-9


class MatchError(InputRejected):
    """The skeleton does not look like a biped (no two feet, no two hands, ...)."""


@dataclass(frozen=True)
class Chain:
    """A joint path of one skeleton. `tip` is a rest-pose end point past the last joint (head
    top, finger tip, toe tip) for terminal chains, else None (the last joint starts the next
    chain). Joint i owns the segment to point i + 1 (the tip for the last joint)."""

    role: str
    joints: tuple[int, ...]
    tip: np.ndarray | None = None

    def points(self, rest: np.ndarray) -> np.ndarray:
        """Rest positions of the chain's joints, then its tip."""
        pts = rest[list(self.joints)]
        return pts if self.tip is None else np.vstack([pts, self.tip[None]])

    @property
    def owners(self) -> tuple[int, ...]:
        """Joints that own a segment of this chain."""
        return self.joints if self.tip is not None else self.joints[:-1]


@dataclass
class Anatomy:
    """Result of `analyse_skeleton`: hubs, extremity leaves and chains by role."""

    hips: int
    chest: int
    head: int
    leaves: dict[str, int]  # foot_l, foot_r, hand_l, hand_r, head
    chains: dict[str, Chain]
    rest: np.ndarray  # [J, 3]
    stubs: tuple[int, ...] = ()  # leaves that drive nothing: pelvis / breast stubs, face leaves

    def arc(self, role: str) -> np.ndarray:
        """Cumulative rest arc length of a chain's points, normalised to [0, 1] (zeros if the
        chain has no length)."""
        return self._arcs()[role][0]

    def length(self, role: str) -> float:
        return self._arcs()[role][1]

    def _arcs(self) -> dict[str, tuple[np.ndarray, float]]:
        cached = self.__dict__.get("_arc_cache")
        if cached is None:
            cached = {}
            for role, chain in self.chains.items():
                pts = chain.points(self.rest)
                lengths = np.linalg.norm(np.diff(pts, axis=0), axis=1)
                total = float(lengths.sum())
                cum = np.concatenate([[0.0], np.cumsum(lengths)])
                cached[role] = (cum / total if total > ARC_EPS else np.zeros_like(cum), total)
            self.__dict__["_arc_cache"] = cached
        return cached


def analyse_skeleton(parents: np.ndarray, rest: np.ndarray, tips: dict[int, np.ndarray] | None = None) -> Anatomy:
    """Hubs and chains of a biped skeleton from its rest pose (canonical frame).

    `parents` [J] (root first, -1), `rest` [J, 3] joint positions, `tips` optional end points per
    joint (BVH end sites as world rest points, or rig bone tails). Raises `MatchError`.

    The same skeleton is analysed several times per retarget (the rig placed on a body, then the
    match of it and of the clip's skeleton), so results are kept by content (`_analysed`): the
    `Anatomy` returned is shared, its `rest` read-only, and it must not be modified.
    """
    parents = np.ascontiguousarray(parents, dtype=np.int64)
    rest = np.ascontiguousarray(rest, dtype=np.float64)
    tips = {} if tips is None else {int(j): np.asarray(p, dtype=np.float64) for j, p in tips.items()}
    keyed = tuple((j, tips[j].shape, tips[j].tobytes()) for j in sorted(tips))
    return _analysed(parents.tobytes(), rest.shape, rest.tobytes(), keyed)


@lru_cache(maxsize=64)
def _analysed(parents_bytes: bytes, shape: tuple[int, ...], rest_bytes: bytes,
              tips_bytes: tuple[tuple[int, tuple[int, ...], bytes], ...]) -> Anatomy:
    """`analyse_skeleton` of the skeleton these bytes hold (read-only arrays straight from them)."""
    parents = np.frombuffer(parents_bytes, dtype=np.int64)
    rest = np.frombuffer(rest_bytes, dtype=np.float64).reshape(shape)
    tips = {j: np.frombuffer(b, dtype=np.float64).reshape(s) for j, s, b in tips_bytes}
    kids = children(parents)
    ends = [j for j in range(len(parents)) if not kids[j]]
    point = {j: tips.get(j, rest[j]) for j in ends}
    # Sides are taken about the root (a LAFAN1 rest puts the root far from the origin).
    x = {j: point[j][0] - rest[0][0] for j in ends}

    # 1. feet: lowest leaf on each side.
    feet = {}
    for side, sign in (("l", 1.0), ("r", -1.0)):
        candidates = [j for j in ends if sign * x[j] > 0]
        if not candidates:
            raise MatchError(f"no leaf joint on the {'left' if side == 'l' else 'right'} side: not a biped")
        feet[side] = min(candidates, key=lambda j: (point[j][1], -sign * x[j], j))
    hips = common_ancestor(parents, feet["l"], feet["r"])
    if hips in (feet["l"], feet["r"]):
        raise MatchError("the two feet lie on one chain: not a biped")
    leg_tops = {path(parents, hips, feet[s])[1] for s in SIDES}

    # Tree distance from the hips (for the hands) of every joint below it.
    dist = np.full(len(parents), -1.0)
    dist[hips] = 0.0
    for j in range(len(parents)):
        p = parents[j]
        if p >= 0 and dist[p] >= 0:
            dist[j] = dist[p] + np.linalg.norm(rest[j] - rest[p])

    def in_legs(j: int) -> bool:
        return any(a in leg_tops for a in ancestors(parents, j))

    upper = [j for j in ends if dist[j] >= 0 and not in_legs(j)]
    if not upper:
        raise MatchError("no upper body below the common ancestor of the feet")
    head_leaf = max(upper, key=lambda j: (point[j][1], -j))
    stubs = []
    if _face_leaf(head_leaf, parents, rest, tips):
        stubs.append(head_leaf)
        head_leaf = int(parents[head_leaf])  # the head itself, without extent
    hands = {}
    for side, sign in (("l", 1.0), ("r", -1.0)):
        candidates = [j for j in upper if sign * x[j] > 0 and j != head_leaf]
        if not candidates:
            raise MatchError(f"no {'left' if side == 'l' else 'right'} hand found")
        hands[side] = max(candidates, key=lambda j: (dist[j] + np.linalg.norm(point[j] - rest[j]), -j))
    chest = common_ancestor(parents, hands["l"], hands["r"])
    if hips not in ancestors(parents, chest):
        raise MatchError("the hands do not hang below the hips")
    if chest not in ancestors(parents, head_leaf) or chest == head_leaf:
        raise MatchError("the head does not hang below the common ancestor of the hands")

    # 2. trunk: head joint = first branching joint after the chest, else the head leaf.
    to_head = path(parents, chest, head_leaf)[1:]
    head = next((j for j in to_head if len(kids[j]) >= 2), head_leaf)
    head_tip = tips.get(head)
    if head_tip is None and head != head_leaf:
        head_tip = point[head_leaf]
    chains: dict[str, Chain] = {
        "spine": Chain("spine", tuple(path(parents, hips, chest)[1:])),
        "neck": Chain("neck", tuple(path(parents, chest, head)[1:])),
        "head": Chain("head", (head,), _tip(head_tip, rest[head])),
    }

    # 3. limbs.
    for side in SIDES:
        arm = path(parents, chest, hands[side])[1:]
        chains.update(_arm(side, arm, kids, hands[side], tips, rest))

        leg = path(parents, hips, feet[side])[1:]
        ankle_at = _ankle(leg, tips.get(feet[side]), rest)
        limb = leg[: ankle_at + 1]
        g, u = _partition(limb, rest, "leg")
        chains[f"hip_{side}"] = Chain(f"hip_{side}", tuple(limb[: g + 1]))
        chains[f"thigh_{side}"] = Chain(f"thigh_{side}", tuple(limb[g : u + 1]))
        chains[f"shin_{side}"] = Chain(f"shin_{side}", tuple(limb[u:]))
        after = leg[ankle_at:]
        foot_tip = _tip(tips.get(feet[side]), rest[feet[side]])
        if len(after) >= 2:
            chains[f"foot_{side}"] = Chain(f"foot_{side}", tuple(after[:2]))
            chains[f"toe_{side}"] = Chain(f"toe_{side}", tuple(after[1:]), foot_tip)
        else:
            chains[f"foot_{side}"] = Chain(f"foot_{side}", tuple(after), foot_tip)
            chains[f"toe_{side}"] = Chain(f"toe_{side}", ())
    return Anatomy(
        hips=hips,
        chest=chest,
        head=head,
        leaves={"foot_l": feet["l"], "foot_r": feet["r"], "hand_l": hands["l"], "hand_r": hands["r"],
                "head": head_leaf},
        chains=chains,
        rest=rest,
        stubs=tuple(sorted(stubs + _stubs(ends, chains, kids, head))),
    )


def _arm(side: str, arm: list[int], kids: list[list[int]], leaf: int, tips: dict, rest: np.ndarray) -> dict[str, Chain]:
    """Clavicle, upper arm, forearm and hand chains of one arm (chest excluded).

    With fingers the wrist is where they branch. Without, the arm's last point is either a hand's
    end (the wrist one bone before) or the wrist itself (a LAFAN1 hand leaf; a Rigify forearm leaf
    whose tip is the wrist, no hand at all): the hypothesis whose limb partitions better wins."""
    tip = _tip(tips.get(leaf), rest[leaf])
    if len(leaves(kids, arm[0])) > 1 or (tip is None and len(arm) < 3):
        return _arm_chains(side, arm[: _wrist(arm, kids, leaf, tips, rest) + 1], kids, tips, rest)
    if tip is not None:  # the tip as a virtual last joint (index J)
        points = np.vstack([rest, tip[None]])
        wrist_at_tip = _best_partition(arm + [len(rest)], points, "arm")[1] < _best_partition(arm, rest, "arm")[1]
        if wrist_at_tip:
            (g, u), _ = _best_partition(arm + [len(rest)], points, "arm")
            return {f"clavicle_{side}": Chain(f"clavicle_{side}", tuple(arm[: g + 1])),
                    f"upperarm_{side}": Chain(f"upperarm_{side}", tuple(arm[g : u + 1])),
                    f"forearm_{side}": Chain(f"forearm_{side}", tuple(arm[u:]), tip),
                    f"hand_{side}": Chain(f"hand_{side}", ())}
        return _arm_chains(side, arm, kids, tips, rest)
    wrist_at_leaf = _best_partition(arm, rest, "arm")[1] < _best_partition(arm[:-1], rest, "arm")[1]
    return _arm_chains(side, arm if wrist_at_leaf else arm[:-1], kids, tips, rest)


def _arm_chains(side: str, limb: list[int], kids: list[list[int]], tips: dict, rest: np.ndarray) -> dict[str, Chain]:
    g, u = _partition(limb, rest, "arm")
    wrist = limb[-1]
    far = max(leaves(kids, wrist), key=lambda j: (np.linalg.norm(tips.get(j, rest[j]) - rest[wrist]), -j))
    hand_tip = tips.get(far, rest[far]) if far != wrist else tips.get(wrist)
    return {f"clavicle_{side}": Chain(f"clavicle_{side}", tuple(limb[: g + 1])),
            f"upperarm_{side}": Chain(f"upperarm_{side}", tuple(limb[g : u + 1])),
            f"forearm_{side}": Chain(f"forearm_{side}", tuple(limb[u:])),
            f"hand_{side}": Chain(f"hand_{side}", (wrist,), _tip(hand_tip, rest[wrist]))}


def _face_leaf(leaf: int, parents: np.ndarray, rest: np.ndarray, tips: dict) -> bool:
    """A face, jaw or eye leaf: the highest leaf, but its bone runs forwards more than up."""
    tip = tips.get(leaf)
    bone = tip - rest[leaf] if _tip(tip, rest[leaf]) is not None else rest[leaf] - rest[parents[leaf]]
    return parents[leaf] > 0 and bone[2] > abs(bone[1])


def _stubs(ends: list[int], chains: dict[str, Chain], kids: list[list[int]], head: int) -> list[int]:
    """Leaves outside every chain and outside the hands, feet and head (whose fingers, toes and
    face bones are expected): stubs such as Rigify's pelvis.L/R, breasts or a face leaf."""
    used = {j for c in chains.values() for j in c.joints}
    extremities = [c.joints[0] for r, c in chains.items() if r.startswith(("hand_", "foot_", "toe_")) and c.joints]
    below = {j for top in extremities + [head] for j in subtree(kids, top)}
    return [j for j in ends if j not in used and j not in below]


def _tip(tip: np.ndarray | None, joint: np.ndarray) -> np.ndarray | None:
    """A tip only counts when it lies away from its joint."""
    if tip is None or np.linalg.norm(tip - joint) < 1e-6:
        return None
    return np.asarray(tip, dtype=np.float64)


def _wrist(arm: list[int], kids: list[list[int]], leaf: int, tips: dict, rest: np.ndarray) -> int:
    """Index in `arm` of the deepest joint whose subtree holds two or more leaves."""
    for i in range(len(arm) - 1, -1, -1):
        if len(leaves(kids, arm[i])) >= 2:
            return i
    # No fingers: the hand is the leaf if it has an extent, else its parent.
    if _tip(tips.get(leaf), rest[leaf]) is None and len(arm) >= 3:
        return len(arm) - 2
    return len(arm) - 1


def _ankle(leg: list[int], leaf_tip: np.ndarray | None, rest: np.ndarray) -> int:
    """Index in `leg` of the ankle: the first joint after two leg bones from which the next
    bone runs forward (+Z) more than down."""
    points = [rest[j] for j in leg] + ([leaf_tip] if leaf_tip is not None else [])
    bones = 0
    for i in range(len(leg)):
        if i + 1 >= len(points):
            break
        seg = points[i + 1] - points[i]
        if np.linalg.norm(seg) < 1e-6:
            continue
        if bones >= 2 and seg[2] > abs(seg[1]):
            return i
        bones += 1
    return max(len(leg) - 2, 0) if leaf_tip is None else len(leg) - 1


def _partition(limb: list[int], rest: np.ndarray, kind: str) -> tuple[int, int]:
    """Split limb joints g_0..g_n (g_n = wrist/ankle) into girdle [0, a), upper [a, b) and lower
    [b, n) segment groups; returns (a, b): the shoulder/hip and elbow/knee indices."""
    return _best_partition(limb, rest, kind)[0]


def _best_partition(limb: list[int], rest: np.ndarray, kind: str) -> tuple[tuple[int, int], float]:
    """`_partition`'s split and its score (lower is more limb-like)."""
    n = len(limb) - 1
    if n < 2:
        return (0, min(n, 1) if n >= 1 else 0), np.inf
    segs = np.diff(rest[limb], axis=0)
    lengths = np.linalg.norm(segs, axis=1)
    dirs = quat.unit(segs, eps=1e-6)

    def bend(lo: int, hi: int) -> float:
        nonzero = [dirs[i] for i in range(lo, hi) if lengths[i] > 1e-6]
        return sum(float(np.arccos(np.clip(a @ b, -1, 1))) for a, b in zip(nonzero, nonzero[1:]))

    best, best_cost = (0, 1), np.inf
    for a, b in itertools.combinations(range(n), 2):
        upper, lower = lengths[a:b].sum(), lengths[b:].sum()
        if upper < 1e-6 or lower < 1e-6:
            continue
        cost = _BEND_WEIGHT * (bend(a, b) + bend(b, n))
        cost += ((np.log(lower / upper) - np.log(_LOWER_OVER_UPPER[kind])) / _RATIO_SIGMA[kind]) ** 2
        if a > 0:
            chord = rest[limb[a]] - rest[limb[0]]
            span = np.linalg.norm(chord)
            if span > 1e-6:
                cost += _GIRDLE_WEIGHT * (1.0 - abs(chord[0]) / span)
            excess = np.log(max(lengths[:a].sum(), 1e-9) / upper) - np.log(_GIRDLE_OVER_UPPER)
            cost += (max(excess, 0.0) / _GIRDLE_SIGMA) ** 2
        if cost < best_cost - 1e-12:
            best, best_cost = (a, b), cost
    return best, best_cost


__all__ = ["MatchError", "Chain", "Anatomy", "analyse_skeleton", "CHAIN_ROLES", "SIDES", "ARC_EPS"]
