"""The fixed body-part table of every dataset, and a rig's joints and body vertices mapped onto it.

Parts come from the rig's anatomy (`service.motion.anatomy`: chains found from the skeleton's
structure, not from bone names), so every rig gets the same 22 labels. A joint owns the segment to
the next joint of its chain; joints outside the chains (fingers, face, twist bones) take their
parent's part. A vertex takes the part its skin weights favour in total.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.motion.anatomy import SIDES, analyse_skeleton
from service.motion.retarget import TargetSkeleton

_LIMBS = ("clavicle", "upperarm", "forearm", "hand", "thigh", "shin", "foot", "toe")
#: Label -> part name; 0 is the background of the segmentation render.
PARTS: tuple[str, ...] = ("background", "pelvis", "spine", "chest", "neck", "head") + tuple(
    f"{limb}_{side}" for side in SIDES for limb in _LIMBS)
LABEL = {name: i for i, name in enumerate(PARTS)}


@dataclass(frozen=True)
class PartMap:
    joint_parts: np.ndarray  # [J] uint8 label of each rig joint
    vertex_parts: np.ndarray  # [V] uint8 label of each body vertex
    neighbours: tuple[frozenset[int], ...]  # per joint: the parts of the joints at most two bones away


def joint_parts(target: TargetSkeleton) -> np.ndarray:
    """[J] uint8: the part each joint of the placed rig belongs to."""
    anatomy = analyse_skeleton(target.parents, target.rest, dict(enumerate(target.tails)))
    parts = np.zeros(len(target.parents), dtype=np.uint8)
    for role, chain in anatomy.chains.items():
        if role.startswith("hip_"):
            continue  # the hip girdle is the pelvis
        for j in chain.owners:
            parts[j] = LABEL[role]
    parts[anatomy.hips] = LABEL["pelvis"]
    parts[anatomy.chest] = LABEL["chest"]
    for j, p in enumerate(target.parents):  # topological order: a parent is labelled before its children
        if parts[j] == 0:
            parts[j] = parts[p] if p >= 0 else LABEL["pelvis"]
    return parts


def vertex_parts(skin_joints: np.ndarray, skin_weights: np.ndarray, parts_of_joints: np.ndarray) -> np.ndarray:
    """[V] uint8: per vertex the part with the largest total skin weight."""
    totals = np.zeros((len(skin_joints), len(PARTS)))
    rows = np.repeat(np.arange(len(skin_joints)), skin_joints.shape[1])
    np.add.at(totals, (rows, parts_of_joints[skin_joints.ravel()]), skin_weights.ravel())
    return totals.argmax(axis=1).astype(np.uint8)


def part_map(target: TargetSkeleton, skin_joints: np.ndarray, skin_weights: np.ndarray) -> PartMap:
    parts = joint_parts(target)
    near = [{j} for j in range(len(parts))]  # joints one bone away
    for j, p in enumerate(target.parents):
        if p >= 0:
            near[j].add(int(p))
            near[p].add(j)
    neighbours = [{int(parts[k]) for i in near[j] for k in near[i]} for j in range(len(parts))]
    return PartMap(parts, vertex_parts(skin_joints, skin_weights, parts), tuple(frozenset(n) for n in neighbours))


__all__ = ["PARTS", "LABEL", "PartMap", "joint_parts", "vertex_parts", "part_map"]
