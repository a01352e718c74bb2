"""Map any source skeleton onto a body rig by graph structure and rest-pose geometry.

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

The result is a set of *chains* per skeleton, one per role (`spine`, `neck`, `head`,
`clavicle_l`, `upperarm_l`, `forearm_l`, `hand_l`, `hip_l`, `thigh_l`, `shin_l`, `foot_l`,
`toe_l`, and `_r`), each a joint path plus, for terminal chains, a tip point. Two hubs, `hips`
and `chest`, are matched one to one. Within a chain, joints of the two skeletons are related by
normalised arc length in the rest pose (`retarget` uses the exact fractions; the printed
mapping names, for each target joint, the source joint whose bone covers the middle of the
target bone). Target joints outside every chain (fingers, thumbs, face, twist bones, the floor
root) are unmatched: they keep their rest orientation relative to their parent.

Name aliases (CMU, 3ds Max, Mixamo, Unreal, Blender/Rigify) only annotate the mapping
(`Mapping.confirmed`): replacing every joint name by a meaningless one gives the same mapping.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "MatchError",
    "Chain",
    "Anatomy",
    "Mapping",
    "analyse_skeleton",
    "match_skeleton",
    "match_command",
    "CHAIN_ROLES",
    "LIMB_ROLES",
]

SIDES = ("l", "r")
_TORSO = ("spine", "neck", "head")
_ARM = ("clavicle", "upperarm", "forearm", "hand")
_LEG = ("hip", "thigh", "shin", "foot", "toe")
#: Every chain role, trunk first, then arms and legs (left before right).
CHAIN_ROLES: tuple[str, ...] = _TORSO + tuple(f"{p}_{s}" for s in SIDES for p in _ARM + _LEG)
#: The bones whose direction the retarget reproduces most strictly (tests and bench measure them).
LIMB_ROLES: tuple[str, ...] = tuple(f"{p}_{s}" for s in SIDES for p in ("upperarm", "forearm", "thigh", "shin"))

# Limb partition score (see module docstring): radians of bend inside a group cost BEND_WEIGHT.
_BEND_WEIGHT = 4.0
_RATIO_SIGMA = {"arm": 0.35, "leg": 0.2}  # thigh and shin are nearly equal in people
_LOWER_OVER_UPPER = {"arm": 0.85, "leg": 1.0}
_GIRDLE_WEIGHT = 2.0
# A girdle (clavicle, hip bone) longer than this fraction of the upper bone costs more and more.
_GIRDLE_OVER_UPPER = 0.6
_GIRDLE_SIGMA = 0.5
_EPS = 1e-9


class MatchError(ValueError):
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
                cached[role] = (cum / total if total > _EPS else np.zeros_like(cum), total)
            self.__dict__["_arc_cache"] = cached
        return cached


# --------------------------------------------------------------------------- tree helpers


def _children(parents: np.ndarray) -> list[list[int]]:
    children: list[list[int]] = [[] for _ in parents]
    for j, p in enumerate(parents):
        if p >= 0:
            children[int(p)].append(j)
    return children


def _ancestors(parents: np.ndarray, j: int) -> list[int]:
    """j, its parent, ..., the root."""
    out = [j]
    while parents[out[-1]] >= 0:
        out.append(int(parents[out[-1]]))
    return out


def _lca(parents: np.ndarray, a: int, b: int) -> int:
    above = set(_ancestors(parents, a))
    return next(j for j in _ancestors(parents, b) if j in above)


def _path(parents: np.ndarray, top: int, bottom: int) -> list[int]:
    """Joints from `top` down to `bottom`, both included (top must be an ancestor)."""
    up = _ancestors(parents, bottom)
    if top not in up:
        raise MatchError("internal: path top is not an ancestor")
    return up[: up.index(top) + 1][::-1]


def _subtree_leaves(children: list[list[int]], j: int) -> list[int]:
    stack, leaves = [j], []
    while stack:
        k = stack.pop()
        if children[k]:
            stack.extend(children[k])
        else:
            leaves.append(k)
    return sorted(leaves)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > _EPS else np.zeros(3)


# --------------------------------------------------------------------------- analysis


def analyse_skeleton(parents: np.ndarray, rest: np.ndarray, tips: dict[int, np.ndarray] | None = None) -> Anatomy:
    """Hubs and chains of a biped skeleton from its rest pose (canonical frame).

    `parents` [J] (root first, -1), `rest` [J, 3] joint positions, `tips` optional end points per
    joint (BVH end sites as world rest points, or rig bone tails). Raises `MatchError`.
    """
    parents = np.asarray(parents, dtype=np.int64)
    rest = np.asarray(rest, dtype=np.float64)
    tips = {} if tips is None else {int(j): np.asarray(p, dtype=np.float64) for j, p in tips.items()}
    children = _children(parents)
    leaves = [j for j in range(len(parents)) if not children[j]]
    point = {j: tips.get(j, rest[j]) for j in leaves}

    # 1. feet: lowest leaf on each side.
    feet = {}
    for side, sign in (("l", 1.0), ("r", -1.0)):
        candidates = [j for j in leaves if sign * point[j][0] > 0]
        if not candidates:
            raise MatchError(f"no leaf joint on the {'left' if side == 'l' else 'right'} side: not a biped")
        feet[side] = min(candidates, key=lambda j: (point[j][1], -sign * point[j][0], j))
    hips = _lca(parents, feet["l"], feet["r"])
    if hips in (feet["l"], feet["r"]):
        raise MatchError("the two feet lie on one chain: not a biped")
    leg_tops = {_path(parents, hips, feet[s])[1] for s in SIDES}

    # Tree distance from the hips (for the hands) of every joint below it.
    dist = np.full(len(parents), -1.0)
    dist[hips] = 0.0
    for j in range(len(parents)):
        p = parents[j]
        if p >= 0 and dist[p] >= 0:
            dist[j] = dist[p] + np.linalg.norm(rest[j] - rest[p])

    def in_legs(j: int) -> bool:
        return any(a in leg_tops for a in _ancestors(parents, j))

    upper = [j for j in leaves if dist[j] >= 0 and not in_legs(j)]
    if not upper:
        raise MatchError("no upper body below the common ancestor of the feet")
    head_leaf = max(upper, key=lambda j: (point[j][1], -j))
    hands = {}
    for side, sign in (("l", 1.0), ("r", -1.0)):
        candidates = [j for j in upper if sign * point[j][0] > 0 and j != head_leaf]
        if not candidates:
            raise MatchError(f"no {'left' if side == 'l' else 'right'} hand found")
        hands[side] = max(candidates, key=lambda j: (dist[j] + np.linalg.norm(point[j] - rest[j]), -j))
    chest = _lca(parents, hands["l"], hands["r"])
    if hips not in _ancestors(parents, chest):
        raise MatchError("the hands do not hang below the hips")
    if chest not in _ancestors(parents, head_leaf) or chest == head_leaf:
        raise MatchError("the head does not hang below the common ancestor of the hands")

    # 2. trunk: head joint = first branching joint after the chest, else the head leaf.
    to_head = _path(parents, chest, head_leaf)[1:]
    head = next((j for j in to_head if len(children[j]) >= 2), head_leaf)
    head_tip = tips.get(head)
    if head_tip is None and head != head_leaf:
        head_tip = point[head_leaf]
    chains: dict[str, Chain] = {
        "spine": Chain("spine", tuple(_path(parents, hips, chest)[1:])),
        "neck": Chain("neck", tuple(_path(parents, chest, head)[1:])),
        "head": Chain("head", (head,), _tip(head_tip, rest[head])),
    }

    # 3. limbs.
    for side in SIDES:
        arm = _path(parents, chest, hands[side])[1:]
        wrist_at = _wrist(arm, children, hands[side], tips, rest)
        limb = arm[: wrist_at + 1]
        g, u = _partition(limb, rest, "arm")
        wrist = limb[-1]
        hand_leaves = _subtree_leaves(children, wrist)
        far = max(hand_leaves, key=lambda j: (np.linalg.norm(tips.get(j, rest[j]) - rest[wrist]), -j))
        hand_tip = tips.get(far, rest[far]) if far != wrist else tips.get(wrist)
        chains[f"clavicle_{side}"] = Chain(f"clavicle_{side}", tuple(limb[: g + 1]))
        chains[f"upperarm_{side}"] = Chain(f"upperarm_{side}", tuple(limb[g : u + 1]))
        chains[f"forearm_{side}"] = Chain(f"forearm_{side}", tuple(limb[u:]))
        chains[f"hand_{side}"] = Chain(f"hand_{side}", (wrist,), _tip(hand_tip, rest[wrist]))

        leg = _path(parents, hips, feet[side])[1:]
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
    )


def _tip(tip: np.ndarray | None, joint: np.ndarray) -> np.ndarray | None:
    """A tip only counts when it lies away from its joint."""
    if tip is None or np.linalg.norm(tip - joint) < 1e-6:
        return None
    return np.asarray(tip, dtype=np.float64)


def _wrist(arm: list[int], children: list[list[int]], leaf: int, tips: dict, rest: np.ndarray) -> int:
    """Index in `arm` of the deepest joint whose subtree holds two or more leaves."""
    for i in range(len(arm) - 1, -1, -1):
        if len(_subtree_leaves(children, arm[i])) >= 2:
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
    n = len(limb) - 1
    if n < 2:
        return 0, min(n, 1) if n >= 1 else 0
    segs = np.diff(rest[limb], axis=0)
    lengths = np.linalg.norm(segs, axis=1)
    dirs = np.where(lengths[:, None] > 1e-6, segs / np.maximum(lengths, 1e-12)[:, None], 0.0)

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
    return best


# --------------------------------------------------------------------------- names (optional)

# Role of a joint by normalised name (lowercase, left/right markers and separators removed).
_ALIASES: dict[str, tuple[str, ...]] = {
    "hips": ("hips", "hip", "pelvis", "root", "bip01pelvis", "bip01", "mixamorighips"),
    "chest": ("spine1", "spine2", "spine3", "chest", "chest2", "upperchest", "spine03", "spine01", "spine04"),
    "spine": ("spine", "spine1", "spine2", "spine3", "lowerback", "abdomen", "chest", "chest2", "torso", "spine01",
              "spine02", "spine03", "spine04", "spine05", "waist"),
    "neck": ("neck", "neck1", "neck01", "neck02", "neck03", "lowerneck", "upperneck"),
    "head": ("head",),
    "clavicle": ("shoulder", "collar", "clavicle", "clav"),
    "upperarm": ("arm", "upperarm", "uparm", "shoulder", "shldr", "humerus", "upperarm01", "upperarm02", "upperarm"),
    "forearm": ("forearm", "lowerarm", "elbow", "lowarm", "lowerarm01", "lowerarm02", "radius"),
    "hand": ("hand", "wrist"),
    "hip": ("hipjoint", "pelvis"),
    "thigh": ("upleg", "upperleg", "thigh", "hip", "upperleg01", "upperleg02", "femur"),
    "shin": ("leg", "lowerleg", "knee", "calf", "shin", "lowleg", "lowerleg01", "lowerleg02", "tibia"),
    "foot": ("foot", "ankle"),
    "toe": ("toe", "toebase", "toes", "ball", "toe0", "toeend"),
}
_SIDE_WORDS = re.compile(r"left|right|(?<![a-z])[lr](?![a-z])")
_PREFIX = re.compile(r"^(mixamorig\d*|bip\d+|def|org|mch|jnt|bone|cc_base)[:_ .-]*", re.IGNORECASE)


def _name_key(name: str) -> str:
    text = _PREFIX.sub("", name.split(":")[-1] if ":" in name else name)
    text = re.sub(r"([a-z])([A-Z])", r"\1 \2", text).lower()
    text = re.sub(r"[._\-\s]+", " ", text).strip()
    text = _SIDE_WORDS.sub(" ", text)
    return re.sub(r"[^a-z0-9]", "", text)


def _name_agrees(name: str, role: str) -> bool:
    base = role.rsplit("_", 1)[0] if role.endswith(("_l", "_r")) else role
    key, aliases = _name_key(name), _ALIASES.get(base, ())
    return key in aliases or (key[:1] in ("l", "r") and key[1:] in aliases)  # "lhand", "rShldr"


# --------------------------------------------------------------------------- mapping


@dataclass
class Mapping:
    """Target joint -> source joint (None: unmatched), plus both skeletons' chains.

    `joints` is ordered like the target rig. `roles[target]` names the chain (or hub) a target
    joint belongs to; `confirmed[target]` tells whether the source joint's name agrees with that
    role (informative only). `str(mapping)` is the printable form.
    """

    source_names: list[str]
    target_names: list[str]
    source: Anatomy
    target: Anatomy
    joints: dict[str, str | None]
    roles: dict[str, str]
    confirmed: dict[str, bool] = field(default_factory=dict)

    def source_chains(self) -> dict[str, list[str]]:
        return {role: [self.source_names[j] for j in c.joints] for role, c in self.source.chains.items()}

    def target_chains(self) -> dict[str, list[str]]:
        return {role: [self.target_names[j] for j in c.joints] for role, c in self.target.chains.items()}

    def as_dict(self) -> dict:
        """JSON-ready form (for an API response or a log)."""
        return {
            "joints": dict(self.joints),
            "roles": dict(self.roles),
            "source_chains": self.source_chains(),
            "target_chains": self.target_chains(),
            "hubs": {
                "hips": [self.target_names[self.target.hips], self.source_names[self.source.hips]],
                "chest": [self.target_names[self.target.chest], self.source_names[self.source.chest]],
            },
        }

    def __str__(self) -> str:
        width = max(len(n) for n in self.target_names)
        lines = ["target joint".ljust(width) + "  role          source joint"]
        unmatched = []
        for name in self.target_names:
            src = self.joints[name]
            if src is None:
                unmatched.append(name)
                continue
            mark = "  (name agrees)" if self.confirmed.get(name) else ""
            lines.append(f"{name.ljust(width)}  {self.roles[name]:12s}  {src}{mark}")
        lines.append(f"unmatched target joints (keep their rest pose relative to their parent): {len(unmatched)}")
        if unmatched:
            lines.append("  " + ", ".join(unmatched))
        lines.append("source chains:")
        for role, names in self.source_chains().items():
            tip = " > (tip)" if self.source.chains[role].tip is not None else ""
            lines.append(f"  {role:12s} {' > '.join(names) if names else '-'}{tip}")
        used = {n for n in self.joints.values() if n is not None}
        spare = [n for n in self.source_names if n not in used]
        lines.append(f"source joints driving nothing: {', '.join(spare) if spare else '-'}")
        return "\n".join(lines)


def segment_at(arc: np.ndarray, s: float) -> tuple[int, float]:
    """Segment index k and fraction f with arc[k] <= s <= arc[k+1], skipping zero-length
    segments (ties go to the later segment, so s = 0.5 on [0, .5, 1] is segment 1 at f = 0)."""
    n = len(arc) - 1
    k = int(np.clip(np.searchsorted(arc, s, side="right") - 1, 0, n - 1))
    while k > 0 and arc[k + 1] - arc[k] < _EPS:
        k -= 1
    span = arc[k + 1] - arc[k]
    return k, float(np.clip((s - arc[k]) / span, 0.0, 1.0)) if span > _EPS else 0.0


def chain_correspondence(source: Anatomy, target: Anatomy, role: str) -> list[tuple[int, int | None, float, float]]:
    """For each target joint owning a segment of `role`: (target joint, source joint or None,
    start and end fraction of rest arc length). The source joint is the one whose bone covers the
    middle of the target bone; a terminal source chain without extent (a head or hand leaf with
    no end site) still lends its joint's rotation: then the fractions are NaN (no direction)."""
    t_chain, s_chain = target.chains[role], source.chains[role]
    t_arc, s_arc = target.arc(role), source.arc(role)
    s_owners = s_chain.owners
    directed = len(s_owners) > 0 and source.length(role) > 1e-6
    terminal = role in ("head", "hand_l", "hand_r", "toe_l", "toe_r") or (
        role.startswith("foot_") and not source.chains["toe_" + role[-1]].joints
    )
    rotation_only = s_chain.joints[-1] if (not directed and terminal and s_chain.joints) else None
    out = []
    for i, j in enumerate(t_chain.owners):
        a, b = t_arc[i], t_arc[i + 1]
        if directed and b - a > _EPS:
            k, _ = segment_at(s_arc, 0.5 * (a + b))
            out.append((j, s_owners[k], a, b))
        else:
            out.append((j, rotation_only, np.nan, np.nan))
    return out


def source_tips(motion) -> dict[int, np.ndarray]:
    """End sites of a Motion as rest-pose world points."""
    from service.motion.bvh import rest_positions

    rest = rest_positions(motion)
    return {j: rest[j] + np.asarray(site) for j, site in motion.end_sites.items()}


def match_skeleton(
    source,
    rig_bones,
    rig_parents,
    rig_rest_positions,
    rig_tails: np.ndarray | None = None,
) -> Mapping:
    """Map the rig's joints onto `source` (a `service.motion.bvh.Motion`).

    `rig_rest_positions` are the rig's joint heads on the body [J, 3]; `rig_tails` (optional,
    [J, 3]) gives leaf bones an extent (head top, finger tips). Raises `MatchError` when either
    skeleton is not a recognisable biped.
    """
    from service.motion.bvh import rest_positions

    src_rest = rest_positions(source)
    src = analyse_skeleton(source.parents, src_rest, source_tips(source))
    tails = None if rig_tails is None else {j: np.asarray(t) for j, t in enumerate(np.asarray(rig_tails))}
    tgt = analyse_skeleton(np.asarray(rig_parents), np.asarray(rig_rest_positions, dtype=np.float64), tails)
    names = [str(b) for b in rig_bones]
    joints: dict[str, str | None] = {n: None for n in names}
    roles: dict[str, str] = {}
    for hub in ("hips", "chest"):
        t, s = getattr(tgt, hub), getattr(src, hub)
        joints[names[t]] = source.names[s]
        roles[names[t]] = hub
    for role in CHAIN_ROLES:
        for j, s, _, _ in chain_correspondence(src, tgt, role):
            if names[j] in roles:  # a hub keeps its hub match
                continue
            roles[names[j]] = role
            joints[names[j]] = None if s is None else source.names[s]
    confirmed = {t: _name_agrees(s, roles[t]) for t, s in joints.items() if s is not None}
    return Mapping(list(source.names), names, src, tgt, joints, roles, confirmed)


def match_command(path: str, rig: str) -> str:
    """Text for `bodies match FILE.bvh --rig RIG`: the mapping onto the rig on the mean body."""
    from pathlib import Path

    from service.motion.bvh import parse_bvh
    from service.rig.rig import load_rig

    motion = parse_bvh(Path(path).read_bytes())
    skeleton = load_rig(rig)
    vertices = _reference_body()
    heads, tails = skeleton.heads(vertices), skeleton.tails(vertices)
    mapping = match_skeleton(motion, skeleton.bones, skeleton.parents, heads, tails)
    header = (
        f"{Path(path).name}: {motion.num_joints} joints, {motion.num_frames} frames at "
        f"{1.0 / motion.frame_time:.4g} fps, units {motion.source_units}, up {motion.up_axis}, "
        f"forward {motion.forward_axis}\nrig {rig}: {skeleton.joint_count} joints\n"
    )
    return header + str(mapping)


def _reference_body() -> np.ndarray:
    """MakeHuman's base mesh in metres, standing on y = 0 (the rig's own reference body)."""
    from service.body.assets import BODY_VERTEX_COUNT, load_assets

    base = load_assets()["vertices_dm"] * 0.1
    return base - np.array([0.0, base[:BODY_VERTEX_COUNT, 1].min(), 0.0])
