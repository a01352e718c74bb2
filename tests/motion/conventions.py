"""Skeleton conventions users bring, made from a clip we have: the test corpus's converter.

`convert(motion, source, convention)` rewrites a parsed `Motion` onto another skeleton: its joints
sit at anatomical points of the source (`KEYS`: hips, thigh_l, ...), each new joint turning with one
source joint (`follow`), with optional twist-split joints, stub leaves and a per-joint bind frame
(LAFAN1: every bone along its parent's local +X, so the rest pose is no pose at all). The result is
written with `write_bvh` in the convention's units and up axis. Tests compare a retarget with the
*converted* file's own forward kinematics, so the conversion need not reproduce the source exactly.
`tests/data/bvh/make_corpus.py` writes the committed files from the built-in clips.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.geometry import quat
from service.motion.ops import forward_kinematics, rest_end_sites, rest_positions
from service.motion.skeleton import Motion

# Anatomical key -> joint name, per source skeleton ({s}: Left / Right).
SOURCES = {
    "synth": dict(hips="Hips", thigh="{s}UpLeg", shin="{s}Leg", foot="{s}Foot", toe="{s}ToeBase", spine0="Spine",
                  spine1="Spine1", chest="Spine2", neck="Neck", head="Head", clav="{s}Shoulder", upperarm="{s}Arm",
                  forearm="{s}ForeArm", hand="{s}Hand"),
    "cmu_01_01": dict(hips="Hips", thigh="{s}UpLeg", shin="{s}Leg", foot="{s}Foot", toe="{s}ToeBase",
                      spine0="LowerBack", spine1="Spine", chest="Spine1", neck="Neck", head="Head",
                      clav="{s}Shoulder", upperarm="{s}Arm", forearm="{s}ForeArm", hand="{s}Hand"),
    "cmu_131_01": dict(hips="Hips", thigh="{s}Hip", shin="{s}Knee", foot="{s}Ankle", toe="{s}Toe",
                       spine0="lowerback", spine1="Chest", chest="Chest2", neck="lowerneck", head="Head",
                       clav="{s}Collar", upperarm="{s}Shoulder", forearm="{s}Elbow", hand="{s}Wrist"),
}


@dataclass(frozen=True)
class J:
    """A joint of a convention: `at` an anatomical key ("thigh_l"), "a|b" (midpoint of two keys)
    or "key+dx,dy,dz" (metres from a key, canonical axes; x mirrored on the right); `follow` the
    key whose rotation it takes (default: `at`'s first key); `tip` an end site like `at`."""

    name: str
    parent: str | None
    at: str
    follow: str | None = None
    tip: str | None = None


@dataclass(frozen=True)
class Convention:
    name: str
    joints: tuple[J, ...]
    units: str
    up: str
    order: str = "ZYX"
    along_x: bool = False  # LAFAN1-style bind: each bone along its parent's local +X
    all_positions: bool = False  # position channels on every joint (LAFAN1)
    fps: float = 30.0
    # (rig bone, rig bone) -> (file joint, file joint or "tip:<joint>") pairs to compare, {s} = l/r.
    bones: dict = field(default_factory=dict)


def _sided(specs: list[tuple], side: str) -> list[J]:
    out = []
    for spec in specs:
        name, parent, at, *rest = spec
        follow = rest[0] if rest else None
        tip = rest[1] if len(rest) > 1 else None
        fill = lambda t: None if t is None else t.replace("{S}", side).replace("{s}", side[0].lower())  # noqa: E731
        out.append(J(fill(name), fill(parent), fill(at), fill(follow), fill(tip)))
    return out


def _lafan() -> Convention:
    legs = [("{S}UpLeg", "Hips", "thigh_{s}"), ("{S}Leg", "{S}UpLeg", "shin_{s}"), ("{S}Foot", "{S}Leg", "foot_{s}"),
            ("{S}Toe", "{S}Foot", "toe_{s}")]
    arms = [("{S}Shoulder", "Spine2", "clav_{s}"), ("{S}Arm", "{S}Shoulder", "upperarm_{s}"),
            ("{S}ForeArm", "{S}Arm", "forearm_{s}"), ("{S}Hand", "{S}ForeArm", "hand_{s}")]
    joints = [J("Hips", None, "hips"), *_sided(legs, "Left"), *_sided(legs, "Right"),
              J("Spine", "Hips", "spine0"), J("Spine1", "Spine", "spine1"), J("Spine2", "Spine1", "chest"),
              J("Neck", "Spine2", "neck"), J("Head", "Neck", "head"), *_sided(arms, "Left"), *_sided(arms, "Right")]
    bones = {("upperarm", "lowerarm"): ("{S}Arm", "{S}ForeArm"), ("lowerarm", "hand"): ("{S}ForeArm", "{S}Hand"),
             ("thigh", "calf"): ("{S}UpLeg", "{S}Leg"), ("calf", "foot"): ("{S}Leg", "{S}Foot"),
             ("spine_01", "spine_03"): ("Spine", "Spine2")}
    return Convention("lafan1", tuple(joints), "cm", "Y", along_x=True, all_positions=True, bones=bones)


def _rigify() -> Convention:
    legs = [("DEF-thigh.{S}", "DEF-spine", "thigh_{s}"), ("DEF-thigh.{S}.001", "DEF-thigh.{S}", "thigh_{s}|shin_{s}"),
            ("DEF-shin.{S}", "DEF-thigh.{S}.001", "shin_{s}"),
            ("DEF-shin.{S}.001", "DEF-shin.{S}", "shin_{s}|foot_{s}"), ("DEF-foot.{S}", "DEF-shin.{S}.001", "foot_{s}"),
            ("DEF-toe.{S}", "DEF-foot.{S}", "toe_{s}", None, "toetip_{s}"),
            ("DEF-pelvis.{S}", "DEF-spine", "hips", "hips", "hips+0.11,0.09,0.07")]
    arms = [("DEF-shoulder.{S}", "DEF-spine.003", "clav_{s}"),
            ("DEF-upper_arm.{S}", "DEF-shoulder.{S}", "upperarm_{s}"),
            ("DEF-upper_arm.{S}.001", "DEF-upper_arm.{S}", "upperarm_{s}|forearm_{s}", "upperarm_{s}"),
            ("DEF-forearm.{S}", "DEF-upper_arm.{S}.001", "forearm_{s}"),
            ("DEF-forearm.{S}.001", "DEF-forearm.{S}", "forearm_{s}|hand_{s}", "forearm_{s}", "hand_{s}"),
            ("DEF-breast.{S}", "DEF-spine.003", "chest+0.09,-0.06,0.08", "chest", "chest+0.09,-0.06,0.17")]
    joints = [J("DEF-spine", None, "hips"), *_sided(legs, "L"), *_sided(legs, "R"),
              J("DEF-spine.001", "DEF-spine", "spine0"), J("DEF-spine.002", "DEF-spine.001", "spine1"),
              J("DEF-spine.003", "DEF-spine.002", "chest"), *_sided(arms, "L"), *_sided(arms, "R"),
              J("DEF-spine.004", "DEF-spine.003", "neck"), J("DEF-spine.005", "DEF-spine.004", "neck|head", "neck"),
              J("DEF-spine.006", "DEF-spine.005", "head"),
              J("DEF-face", "DEF-spine.006", "head+0.0,0.04,0.07", "head", "head+0.0,0.03,0.14")]
    bones = {("upperarm", "lowerarm"): ("DEF-upper_arm.{S}", "DEF-forearm.{S}"),
             ("lowerarm", "hand"): ("DEF-forearm.{S}", "tip:DEF-forearm.{S}.001"),
             ("thigh", "calf"): ("DEF-thigh.{S}", "DEF-shin.{S}"), ("calf", "foot"): ("DEF-shin.{S}", "DEF-foot.{S}"),
             ("spine_01", "spine_03"): ("DEF-spine.001", "DEF-spine.003")}
    return Convention("rigify", tuple(joints), "m", "Y", order="XYZ", bones=bones)


def _mixamo() -> Convention:
    p = "mixamorig:"
    legs = [(p + "{S}UpLeg", p + "Hips", "thigh_{s}"), (p + "{S}Leg", p + "{S}UpLeg", "shin_{s}"),
            (p + "{S}Foot", p + "{S}Leg", "foot_{s}"), (p + "{S}ToeBase", p + "{S}Foot", "toe_{s}"),
            (p + "{S}Toe_End", p + "{S}ToeBase", "toetip_{s}", "toe_{s}", "toetip_{s}")]
    arms = [(p + "{S}Shoulder", p + "Spine2", "clav_{s}"), (p + "{S}Arm", p + "{S}Shoulder", "upperarm_{s}"),
            (p + "{S}ForeArm", p + "{S}Arm", "forearm_{s}"), (p + "{S}Hand", p + "{S}ForeArm", "hand_{s}")]
    for finger, base in (("Thumb", "hand_{s}+0.03,-0.015,0.035"), ("Index", "hand_{s}+0.09,0.0,0.025"),
                         ("Middle", "hand_{s}+0.095,0.0,0.0")):
        parent = p + "{S}Hand"
        key, dx, dy, dz = base.split("+")[0], *map(float, base.split("+")[1].split(","))
        for k in range(1, 4):
            at = f"{key}+{dx + 0.035 * (k - 1):.3f},{dy:.3f},{dz:.3f}"
            tip = f"{key}+{dx + 0.035 * k:.3f},{dy:.3f},{dz:.3f}" if k == 3 else None
            arms.append((p + f"{{S}}Hand{finger}{k}", parent, at, "hand_{s}", tip))
            parent = p + f"{{S}}Hand{finger}{k}"
    joints = [J(p + "Hips", None, "hips"), J(p + "Spine", p + "Hips", "spine0"), J(p + "Spine1", p + "Spine", "spine1"),
              J(p + "Spine2", p + "Spine1", "chest"), J(p + "Neck", p + "Spine2", "neck"),
              J(p + "Head", p + "Neck", "head"), J(p + "HeadTop_End", p + "Head", "headtop", "head", "headtop"),
              *_sided(arms, "Left"), *_sided(arms, "Right"), *_sided(legs, "Left"), *_sided(legs, "Right")]
    bones = {("upperarm", "lowerarm"): (p + "{S}Arm", p + "{S}ForeArm"),
             ("lowerarm", "hand"): (p + "{S}ForeArm", p + "{S}Hand"),
             ("thigh", "calf"): (p + "{S}UpLeg", p + "{S}Leg"), ("calf", "foot"): (p + "{S}Leg", p + "{S}Foot"),
             ("spine_01", "spine_03"): (p + "Spine", p + "Spine2")}
    return Convention("mixamo", tuple(joints), "cm", "Y", bones=bones)


def _max() -> Convention:
    b = "Bip01 "
    legs = [(b + "{S} Thigh", b + "Spine", "thigh_{s}"), (b + "{S} Calf", b + "{S} Thigh", "shin_{s}"),
            (b + "{S} Foot", b + "{S} Calf", "foot_{s}"),
            (b + "{S} Toe0", b + "{S} Foot", "toe_{s}", None, "toetip_{s}")]
    arms = [(b + "{S} Clavicle", b + "Neck", "clav_{s}"), (b + "{S} UpperArm", b + "{S} Clavicle", "upperarm_{s}"),
            (b + "{S} Forearm", b + "{S} UpperArm", "forearm_{s}"), (b + "{S} Hand", b + "{S} Forearm", "hand_{s}"),
            (b + "{S} Finger0", b + "{S} Hand", "hand_{s}+0.03,-0.015,0.035", "hand_{s}", "hand_{s}+0.07,-0.02,0.05"),
            (b + "{S} Finger1", b + "{S} Hand", "hand_{s}+0.09,0.0,0.01", "hand_{s}", "hand_{s}+0.18,0.0,0.01")]
    joints = [J("Bip01", None, "hips"), J(b + "Pelvis", "Bip01", "hips"), J(b + "Spine", b + "Pelvis", "spine0"),
              *_sided(legs, "L"), *_sided(legs, "R"), J(b + "Spine1", b + "Spine", "spine1"),
              J(b + "Spine2", b + "Spine1", "chest"),
              J(b + "Neck", b + "Spine2", "neck"), J(b + "Head", b + "Neck", "head", None, "headtop"),
              *_sided(arms, "L"), *_sided(arms, "R")]
    bones = {("upperarm", "lowerarm"): (b + "{S} UpperArm", b + "{S} Forearm"),
             ("lowerarm", "hand"): (b + "{S} Forearm", b + "{S} Hand"),
             ("thigh", "calf"): (b + "{S} Thigh", b + "{S} Calf"), ("calf", "foot"): (b + "{S} Calf", b + "{S} Foot"),
             ("spine_01", "spine_03"): (b + "Spine1", b + "Neck")}
    return Convention("max", tuple(joints), "inch", "Z", order="ZXY", bones=bones)


CONVENTIONS = {c.name: c for c in (_lafan(), _rigify(), _mixamo(), _max())}


# --------------------------------------------------------------------------- conversion


def _source_points(motion: Motion, source: str) -> tuple[dict[str, int], dict[str, np.ndarray]]:
    """Key -> source joint, and key -> rest point (joints, toe tips, head top)."""
    names = SOURCES[source]
    index, points = {}, {}
    rest, ends = rest_positions(motion), rest_end_sites(motion)
    for key, name in names.items():
        for side, word in (("_l", "Left"), ("_r", "Right")) if "{s}" in name else (("", ""),):
            j = motion.names.index(name.format(s=word))
            index[key + side] = j
            points[key + side] = rest[j]
    for side in ("_l", "_r"):
        toe = index["toe" + side]
        points["toetip" + side] = ends.get(toe, rest[toe] + 0.6 * (rest[toe] - rest[index["foot" + side]]))
    head = index["head"]
    points["headtop"] = ends.get(head, rest[head] + np.array([0.0, 0.18, 0.0]))
    index["toetip_l"], index["toetip_r"], index["headtop"] = index["toe_l"], index["toe_r"], head
    return index, points


def _point(expr: str, points: dict[str, np.ndarray]) -> np.ndarray:
    if "|" in expr:
        a, b = expr.split("|")
        return 0.5 * (points[a] + points[b])
    if "+" in expr:
        key, offset = expr.split("+")
        d = np.array([float(v) for v in offset.split(",")])
        if key.endswith("_r"):
            d[0] = -d[0]
        return points[key] + d
    return points[expr]


def _key(expr: str) -> str:
    return expr.split("|")[0].split("+")[0]


def _bind(conv: Convention, joints: tuple[J, ...], rest: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Per-joint bind frames: identity, or (LAFAN1) local +X along the bone to the first child, with
    a deterministic roll about it so the frames are not shortest arcs from the world axes."""
    count = len(joints)
    bind = quat.identity((count,))
    if not conv.along_x:
        return bind
    for j in range(count):
        kids = [k for k in range(count) if parents[k] == j]
        if kids:
            direction = rest[kids[0]] - rest[j]
            if np.linalg.norm(direction) < 1e-6:  # CMU's neck sits on the chest joint
                direction = rest[j] - rest[parents[j]]
            roll = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.radians(17.0 * (j + 1)))
            bind[j] = quat.multiply(quat.between(np.array([1.0, 0.0, 0.0]), direction), roll)
        elif j > 0:
            bind[j] = bind[parents[j]]
    return bind


def convert(motion: Motion, source: str, conv: Convention, frames: slice | None = None) -> Motion:
    """`motion` (a parsed clip of skeleton `source`) on the convention's skeleton (canonical frame)."""
    index, points = _source_points(motion, source)
    names = [j.name for j in conv.joints]
    parents = np.array([-1 if j.parent is None else names.index(j.parent) for j in conv.joints])
    rest = np.array([_point(j.at, points) for j in conv.joints])
    follow = np.array([index[_key(j.follow or j.at)] for j in conv.joints])
    bind = _bind(conv, conv.joints, rest, parents)
    step = max(1, int(round(1.0 / (conv.fps * motion.frame_time))))
    frames = frames or slice(None)
    pos, rot = forward_kinematics(motion)
    pos, rot = pos[frames][::step], rot[frames][::step]
    world = quat.multiply(rot[:, follow], bind[None])
    local = world.copy()
    local[:, 1:] = quat.conjugate_multiply(world[:, parents[1:]], world[:, 1:])
    src_rest = rest_positions(motion)
    root = pos[:, follow[0]] + quat.rotate(rot[:, follow[0]], rest[0] - src_rest[follow[0]])
    offsets = rest - np.vstack([np.zeros(3), rest[parents[1:]]])
    offsets[1:] = quat.rotate(quat.conjugate(bind[parents[1:]]), offsets[1:])
    if conv.along_x:
        offsets[0] = np.array([-0.42, 0.92, -0.40])  # LAFAN1 roots sit far from the origin at rest
    ends = {k: quat.rotate(quat.conjugate(bind[k]), _point(j.tip, points) - rest[k])
            for k, j in enumerate(conv.joints) if j.tip is not None}
    translations = {}
    if conv.all_positions:
        translations = {k: np.tile(offsets[k], (len(root), 1)) for k in range(1, len(names))}
    return Motion(names=names, parents=parents, offsets=offsets, frame_time=motion.frame_time * step,
                  root_positions=root, rotations=quat.make_continuous(quat.normalize(local)), end_sites=ends,
                  translations=translations)


def bone_pairs(conv: Convention) -> list[tuple[str, tuple[str, str], tuple[str, str]]]:
    """(label, (rig joint, rig joint), (file joint, file joint or "tip:<joint>")) for game_engine."""
    out = []
    for (ta, tb), (sa, sb) in conv.bones.items():
        sided = "{S}" in sa + sb
        for s, S, word in (("l", "L", "Left"), ("r", "R", "Right")) if sided else (("", "", ""),):
            full = word if conv.name in ("lafan1", "mixamo") else S
            fill = lambda n: n.replace("{S}", full)  # noqa: E731
            suffix = f"_{s}" if sided else ""
            out.append((ta + suffix, (ta + suffix, tb + suffix), (fill(sa), fill(sb))))
    return out
