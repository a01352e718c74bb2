"""Which unit, up axis and facing a motion file uses, detected from its rest skeleton.

Files differ in units (m, cm, inches, the CMU unit), in up axis and in facing; nothing in a BVH
file says which. The rest skeleton does: head and hands lie above the feet (up), toes point
forwards (facing; failing that, left-named joints lie left of right-named ones), and a human
stands 1.2-2.2 m tall (units). `detect_frame` returns the verdict as a `FileFrame`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from service.errors import InputRejected
from service.geometry import quat
from service.motion.ops import chain_offsets
from service.motion.skeleton import children, leaves

#: Metres per file unit.  CMU's ASF files declare ``length 0.45``: one unit is
#: 1/0.45 inch, about 0.0564 m (hips sit 17-18 units above the floor).
UNIT_SCALES: dict[str, float] = {
    "m": 1.0,
    "dm": 0.1,
    "cm": 0.01,
    "mm": 0.001,
    "inch": 0.0254,
    "cmu": 0.0254 / 0.45,
}

#: Plausible standing height of a human rest skeleton, metres.  Units are chosen
#: so the height lands closest (in log scale) to the middle of this range.
HUMAN_HEIGHT_RANGE = (1.2, 2.2)

_AXIS_NAMES = "XYZ"
# "LeftArm", "LHipJoint", "lShldr", "Bip01 L Thigh", "hand.L", "arm_l"; not "LowerBack".
_LEFT = re.compile(r"(?i:left)|(?:^|(?<=[_.\s:-]))[lL](?=[A-Z_.\s:-]|$)")
_RIGHT = re.compile(r"(?i:right)|(?:^|(?<=[_.\s:-]))[rR](?=[A-Z_.\s:-]|$)")


@dataclass(frozen=True)
class FileFrame:
    """A file's unit and axes: `up` and `forward` are unit file-axis vectors, `facing_source`
    says how the facing was found ("feet", "names", "default" or "override")."""

    units: str
    up: np.ndarray
    forward: np.ndarray
    facing_source: str

    @property
    def scale(self) -> float:
        """Metres per file unit."""
        return UNIT_SCALES[self.units]

    @property
    def rotation(self) -> np.ndarray:
        """The quaternion taking file axes to canonical ones (left = +X, up = +Y, forward = +Z)."""
        return quat.from_matrix(np.stack([np.cross(self.up, self.forward), self.up, self.forward]))

    @property
    def up_axis(self) -> str:
        return axis_name(self.up)

    @property
    def forward_axis(self) -> str:
        return axis_name(self.forward)


def check_units(units: str | None) -> None:
    """A unit override must name a key of `UNIT_SCALES`."""
    if units is not None and units not in UNIT_SCALES:
        raise InputRejected(f"units must be one of {sorted(UNIT_SCALES)}, got {units!r}")


def detect_frame(
    names: list[str],
    parents: np.ndarray,
    bones: np.ndarray,
    end_sites: dict[int, np.ndarray],
    *,
    units: str | None = None,
    up: str | None = None,
    forward: str | None = None,
) -> FileFrame:
    """Unit and axes of a rest skeleton in file units and axes (`bones [J, 3]`: each joint's
    offset from its parent). `units`, `up` and `forward` (file axes such as "Z" or "-Y")
    override detection."""
    check_units(units)
    pose = _rest_pose(names, np.asarray(parents), np.asarray(bones, dtype=float), end_sites)
    up_vec = axis_vector(up) if up else _detect_up(pose)
    if forward:
        forward_vec, source = axis_vector(forward), "override"
        if abs(forward_vec @ up_vec) > 0.5:
            raise InputRejected(f"forward axis {forward!r} must be perpendicular to up {axis_name(up_vec)!r}")
    else:
        forward_vec, source = _detect_forward(pose, up_vec)
    height = float(np.ptp(pose.points @ up_vec))
    return FileFrame(units or _detect_units(height), up_vec, forward_vec, source)


def axis_vector(name: str) -> np.ndarray:
    """The unit vector of an axis name such as "Y", "+Z" or "-Y"."""
    match = re.fullmatch(r"([+-]?)([XYZ])", name.strip().upper())
    if match is None:
        raise InputRejected(f"axis must look like 'Y', '+Z' or '-Y', got {name!r}")
    vector = np.zeros(3)
    vector[_AXIS_NAMES.index(match.group(2))] = -1.0 if match.group(1) == "-" else 1.0
    return vector


def axis_name(vector: np.ndarray) -> str:
    """The signed name ("+Y", "-Z") of the coordinate axis a vector lies closest to."""
    index = int(np.argmax(np.abs(vector)))
    return ("+" if vector[index] > 0 else "-") + _AXIS_NAMES[index]


def _snap(vector: np.ndarray, exclude: np.ndarray | None = None) -> np.ndarray:
    """Nearest signed coordinate axis, optionally ignoring the axis ``exclude`` lies on."""
    v = np.array(vector, dtype=float)
    if exclude is not None:
        v[np.abs(exclude) > 0.5] = 0.0
    out = np.zeros(3)
    index = int(np.argmax(np.abs(v)))
    out[index] = 1.0 if v[index] >= 0 else -1.0
    return out


@dataclass
class _RestPose:
    """A rest skeleton in file units and axes, with the body parts detection needs."""

    joints: np.ndarray
    points: np.ndarray  # joints and end sites together, for the height
    names: list[str]
    torso_tips: np.ndarray | None = None  # leaf points of the branch holding head and hands
    leg_tips: np.ndarray | None = None  # leaf points of the other branches (feet)
    leg_tops: np.ndarray | None = None  # where each of those branches starts (hips)
    foot_bases: np.ndarray | None = None  # where each leg's last bone starts (the toes' base)


def _rest_pose(names: list[str], parents: np.ndarray, bones: np.ndarray, end_sites: dict) -> _RestPose:
    joints = chain_offsets(parents, bones)
    tips = {j: joints[j] + np.asarray(site) for j, site in end_sites.items()}
    pose = _RestPose(joints=joints, points=np.vstack([joints, *tips.values()]), names=names)
    _find_body_parts(pose, parents, tips)
    return pose


def _find_body_parts(pose: _RestPose, parents: np.ndarray, tips: dict[int, np.ndarray]) -> None:
    """Split the leaf chains at the first branching joint (the pelvis).

    The branch with the most leaves holds head and fingers (upper body); the
    others are legs.  Plain chains or ties leave the pose without body parts.
    """
    kids = children(parents)
    pelvis = 0
    while len(kids[pelvis]) == 1:
        pelvis = kids[pelvis][0]
    groups = sorted(((top, leaves(kids, top)) for top in kids[pelvis]), key=lambda g: -len(g[1]))
    if len(groups) < 2 or len(groups[0][1]) == len(groups[1][1]):
        return
    pose.torso_tips = np.array([tips.get(j, pose.joints[j]) for j in groups[0][1]])
    legs = [(top, leaf) for top, tops_leaves in groups[1:] for leaf in tops_leaves]
    pose.leg_tips = np.array([tips.get(leaf, pose.joints[leaf]) for _, leaf in legs])
    pose.leg_tops = np.array([pose.joints[top] for top, _ in legs])
    # The last bone of each leg (toe), from its joint to the tip, or from its parent to the leaf.
    pose.foot_bases = np.array([pose.joints[leaf if leaf in tips else parents[leaf]] for _, leaf in legs])


def _detect_up(pose: _RestPose) -> np.ndarray:
    """Head and hands lie above the feet: up is the axis from leg tips to torso tips."""
    if pose.torso_tips is None:
        return np.array([0.0, 1.0, 0.0])
    return _snap(pose.torso_tips.mean(axis=0) - pose.leg_tips.mean(axis=0))


def _detect_forward(pose: _RestPose, up: np.ndarray) -> tuple[np.ndarray, str]:
    """Toes point forward; failing that, left-named joints lie left of right-named ones.

    The toes' own bones are asked first (in a posed reference, see `service.motion.reference`,
    the feet need not lie ahead of the hips), then the legs from hip to tip."""
    if pose.leg_tips is not None:
        toes = pose.leg_tips - pose.foot_bases
        flat = toes - np.outer(toes @ up, up)
        forward = flat.mean(axis=0)
        if np.linalg.norm(forward) > 0.5 * np.linalg.norm(toes, axis=1).mean() and np.all(flat @ forward > 0):
            return _snap(forward, exclude=up), "feet"
        legs = pose.leg_tips - pose.leg_tops
        flat = legs - np.outer(legs @ up, up)
        spread = pose.leg_tips - pose.leg_tips.mean(axis=0)
        spread -= np.outer(spread @ up, up)
        forward = flat.mean(axis=0)
        if len(legs) > 1 and np.linalg.norm(spread) > 1e-9:
            lateral = np.linalg.svd(spread)[2][0]
            forward -= (forward @ lateral) * lateral  # splayed legs must not count
        if np.linalg.norm(forward) > 0.05 * np.linalg.norm(legs, axis=1).mean():
            return _snap(forward, exclude=up), "feet"
    left = [j for j, n in enumerate(pose.names) if _LEFT.search(n) and not _RIGHT.search(n)]
    right = [j for j, n in enumerate(pose.names) if _RIGHT.search(n) and not _LEFT.search(n)]
    if left and right:
        leftward = pose.joints[left].mean(axis=0) - pose.joints[right].mean(axis=0)
        leftward -= (leftward @ up) * up
        if np.linalg.norm(leftward) > 1e-9:
            return _snap(np.cross(leftward, up), exclude=up), "names"
    return _default_forward(up), "default"


def _default_forward(up: np.ndarray) -> np.ndarray:
    """Y-up tools face +Z; Z-up tools (Blender, 3ds Max) face -Y."""
    return np.array([0.0, -1.0, 0.0]) if abs(up[2]) > 0.5 else np.array([0.0, 0.0, 1.0])


def _detect_units(height: float) -> str:
    centre = math.sqrt(HUMAN_HEIGHT_RANGE[0] * HUMAN_HEIGHT_RANGE[1])
    if height <= 0:
        return "m"
    return min(UNIT_SCALES, key=lambda unit: abs(math.log(height * UNIT_SCALES[unit] / centre)))


__all__ = ["UNIT_SCALES", "HUMAN_HEIGHT_RANGE", "FileFrame", "check_units", "detect_frame", "axis_vector",
           "axis_name"]
