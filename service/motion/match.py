"""Map any source skeleton onto a body rig, chain by chain (see `service.motion.anatomy`).

Both skeletons are analysed alike (`analyse_skeleton`); the two hubs, `hips` and `chest`, are
matched one to one. Within a chain, joints of the two skeletons are related by normalised arc
length in the rest pose (`retarget` uses the exact fractions; the printed mapping names, for each
target joint, the source joint whose bone covers the middle of the target bone). Target joints
outside every chain (fingers, thumbs, face, twist bones, the floor root) are unmatched: they keep
their rest orientation relative to their parent.

Name aliases (CMU, 3ds Max, Mixamo, Unreal, Blender/Rigify) only annotate the mapping
(`Mapping.confirmed`): replacing every joint name by a meaningless one gives the same mapping.
"""

from __future__ import annotations

import bisect
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from service.motion.anatomy import ARC_EPS, CHAIN_ROLES, Anatomy, analyse_skeleton
from service.motion.ops import rest_end_sites, rest_positions
from service.motion.skeleton import Motion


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

    def stubs(self) -> list[str]:
        """Source leaves recognised as stubs (pelvis, breast, face leaves): they drive nothing."""
        return [self.source_names[j] for j in self.source.stubs]

    def as_dict(self) -> dict:
        """JSON-ready form (for an API response or a log)."""
        return {
            "joints": dict(self.joints),
            "roles": dict(self.roles),
            "source_chains": self.source_chains(),
            "target_chains": self.target_chains(),
            "stubs": self.stubs(),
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
        lines.append(f"stub leaves ignored: {', '.join(self.stubs()) if self.stubs() else '-'}")
        return "\n".join(lines)


def segment_at(arc: np.ndarray, s: float) -> tuple[int, float]:
    """Segment index k and fraction f with arc[k] <= s <= arc[k+1], skipping zero-length
    segments (ties go to the later segment, so s = 0.5 on [0, .5, 1] is segment 1 at f = 0).
    Plain floats: a retarget plans a few dozen of these on arrays of a handful of points."""
    arc = arc.tolist() if isinstance(arc, np.ndarray) else list(arc)
    n = len(arc) - 1
    k = min(max(bisect.bisect_right(arc, s) - 1, 0), n - 1)
    while k > 0 and arc[k + 1] - arc[k] < ARC_EPS:
        k -= 1
    span = arc[k + 1] - arc[k]
    return k, min(max((s - arc[k]) / span, 0.0), 1.0) if span > ARC_EPS else 0.0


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
        if directed and b - a > ARC_EPS:
            k, _ = segment_at(s_arc, 0.5 * (a + b))
            out.append((j, s_owners[k], a, b))
        else:
            out.append((j, rotation_only, np.nan, np.nan))
    return out


def match_skeleton(
    source: Motion,
    rig_bones: Sequence[str],
    rig_parents: np.ndarray,
    rig_rest_positions: np.ndarray,
    rig_tails: np.ndarray | None = None,
) -> Mapping:
    """Map the rig's joints onto the `source` motion's skeleton.

    `rig_rest_positions` are the rig's joint heads on the body [J, 3]; `rig_tails` (optional,
    [J, 3]) gives leaf bones an extent (head top, finger tips). Raises `MatchError` when either
    skeleton is not a recognisable biped.
    """
    src = analyse_skeleton(source.parents, rest_positions(source), rest_end_sites(source))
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


__all__ = ["Mapping", "segment_at", "chain_correspondence", "match_skeleton"]
