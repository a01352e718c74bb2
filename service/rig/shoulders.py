"""Shoulders that deform like shoulders: the hump measured, and skin weights that avoid it.

With linear blend skinning a vertex moves by its weight on the upper arm times the arm's rigid
motion. MakeHuman's weights give the top of the shoulder, *medial* to the shoulder joint (towards
the neck, over the acromion), a large upper-arm weight; lowering the arm from the rest A-pose
turns those vertices about the joint and lifts them: the deltoid rises above the acromion, a hump.

`hump` measures it: the arm turned from its rest direction down to hanging, the largest rise of
any vertex near the shoulder joint and above it (the clavicle does not move, so the clavicle line
is where it was at rest). `shoulder_weights` fixes it: near each shoulder joint (within
`_REGION_M`, fading out at the edge), a vertex's upper-arm weight is capped by how far it lies
along the arm from the joint (a smooth step over +-`_BAND_M`): vertices beyond the joint keep
following the arm (the deltoid goes down with it), vertices on the trunk side go to the clavicle.
The rig's own `skin_weights` stay as MakeHuman ships them; the GLB and the NPZ skin with these.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from service.body.assets import BODY_VERTEX_COUNT, load_assets
from service.geometry import quat
from service.rig.rig import Rig, load_rig

__all__ = ["hump", "shoulder_weights", "corrected_weights", "lowered"]

_REGION_M = 0.2  # radius around the shoulder joint where weights are changed
_BAND_M = 0.05  # the upper-arm weight goes from 0 to 1 over this distance either side of the joint
_HUMP_REGION_M = 0.12  # vertices this close to the shoulder joint and above it are measured
# Per rig: the bone the shoulder's weight goes to, the upper arm (whose subtree turns) and the
# forearm ({s}: the rig's side marker). The rig layer cannot use `service.motion`'s anatomy.
_BONES = {
    "game_engine": ("clavicle_{s}", "upperarm_{s}", "lowerarm_{s}", ("l", "r")),
    "mixamo": ("mixamorig:{s}Shoulder", "mixamorig:{s}Arm", "mixamorig:{s}ForeArm", ("Left", "Right")),
    "cmu_mb": ("{s}Shoulder", "{s}Arm", "{s}ForeArm", ("Left", "Right")),
    "default": ("shoulder01.{s}", "upperarm01.{s}", "lowerarm01.{s}", ("L", "R")),
}


def _subtree(parents: np.ndarray, top: int) -> list[int]:
    below = [top]
    for j in range(top + 1, len(parents)):  # parents come before children
        if parents[j] in below:
            below.append(j)
    return below


def _shoulders(rig: Rig, vertices: np.ndarray) -> list[tuple[int, list[int], np.ndarray, np.ndarray]]:
    """Per side: (clavicle joint, the upper arm's subtree, joint head [3], arm direction [3]) at rest."""
    heads = rig.heads(vertices)
    clavicle, upper, fore, sides = _BONES[rig.name]
    out = []
    for s in sides:
        c, u, f = (rig.index(n.format(s=s)) for n in (clavicle, upper, fore))
        out.append((c, _subtree(np.asarray(rig.parents), u), heads[u], quat.unit(heads[f] - heads[u])))
    return out


def _arm_weight(joints: np.ndarray, weights: np.ndarray, arm: list[int]) -> np.ndarray:
    return np.where(np.isin(joints, arm), weights, 0.0).sum(axis=1)


def hump(rig: Rig, joints: np.ndarray, weights: np.ndarray, vertices: np.ndarray | None = None,
         steps: int = 12) -> dict[str, float]:
    """Largest rise (m) of shoulder-top vertices while each arm is lowered from rest to hanging,
    per side ("l", "r"), with skin `joints`/`weights` [V, 4] on the rest `vertices` (the
    standing base mesh by default)."""
    vertices = load_assets().standing_base_vertices() if vertices is None else vertices
    body = vertices[:BODY_VERTEX_COUNT]
    out = {}
    for side, (_, arm, head, direction) in zip(("l", "r"), _shoulders(rig, vertices)):
        near = np.linalg.norm(body - head, axis=1) < _HUMP_REGION_M
        region = np.flatnonzero(near & (body[:, 1] > head[1]))
        w = _arm_weight(joints[region], weights[region], arm)
        down = np.array([0.0, -1.0, 0.0])
        full = np.arccos(np.clip(direction @ down, -1, 1))
        axis = quat.unit(np.cross(direction, down))
        rise = 0.0
        for angle in np.linspace(0.0, full, steps):
            q = quat.from_axis_angle(axis, np.array(angle))
            moved = head + quat.rotate(q, body[region] - head)  # rigidly with the arm
            rise = max(rise, float((w * (moved[:, 1] - body[region, 1])).max()))
        out[side] = rise
    return out


def shoulder_weights(rig: Rig, joints: np.ndarray, weights: np.ndarray,
                     vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Skin `joints`/`weights` [V, 4] with the shoulder fix (see module doc) on rest `vertices`."""
    joints, weights = np.array(joints), np.array(weights, dtype=np.float64)
    body = vertices[:BODY_VERTEX_COUNT]
    for clavicle, arm, head, direction in _shoulders(rig, vertices):
        distance = np.linalg.norm(body - head, axis=1)
        rows = np.flatnonzero(distance < _REGION_M)
        on_arm = np.isin(joints[rows], arm)
        w_arm = np.where(on_arm, weights[rows], 0.0).sum(axis=1)
        along = np.clip(((body[rows] - head) @ direction / _BAND_M + 1.0) / 2.0, 0.0, 1.0)
        cap = along * along * (3.0 - 2.0 * along)
        fade = 1.0 - np.clip(distance[rows] / _REGION_M, 0.0, 1.0) ** 4
        new_arm = w_arm - fade * np.maximum(w_arm - cap, 0.0)
        scale = np.where(w_arm > 0, new_arm / np.maximum(w_arm, 1e-12), 1.0)
        moved = (w_arm - new_arm)
        block_w = np.where(on_arm, weights[rows] * scale[:, None], weights[rows])
        block_j = joints[rows]
        dense_j, dense_w = _add(block_j, block_w, clavicle, moved)
        joints[rows], weights[rows] = dense_j, dense_w
    return joints, weights


def _add(joints: np.ndarray, weights: np.ndarray, bone: int, amount: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Add `amount` [N] of weight on `bone` to 4-influence rows, keeping the 4 largest, descending."""
    extra_j = np.concatenate([joints, np.full((len(joints), 1), bone)], axis=1)
    extra_w = np.concatenate([weights, amount[:, None]], axis=1)
    # merge duplicates of `bone`
    same = extra_j[:, :-1] == bone
    extra_w[:, -1] += np.where(same, extra_w[:, :-1], 0.0).sum(axis=1)
    extra_w[:, :-1] = np.where(same, 0.0, extra_w[:, :-1])
    order = np.argsort(-extra_w, axis=1, kind="stable")[:, :4]
    rows = np.arange(len(joints))[:, None]
    w, j = extra_w[rows, order], extra_j[rows, order]
    w /= w.sum(axis=1, keepdims=True)
    j = np.where(w > 0, j, 0)
    return j.astype(joints.dtype), w


@lru_cache(maxsize=None)
def _corrected(name: str) -> tuple[np.ndarray, np.ndarray]:
    rig = load_rig(name)
    joints, weights = shoulder_weights(rig, rig.skin_joints, rig.skin_weights, load_assets().standing_base_vertices())
    joints.setflags(write=False)
    weights.setflags(write=False)
    return joints, weights


def corrected_weights(rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    """The rig's skin joints and weights [V_all, 4] with the shoulder fix (computed once per rig)."""
    return _corrected(rig.name)


def lowered(rig: Rig, joints: np.ndarray, weights: np.ndarray, vertices: np.ndarray, side: int = 0) -> np.ndarray:
    """Body vertices [V, 3] skinned with one arm (0 left, 1 right) lowered from rest to hanging."""
    body = vertices[:BODY_VERTEX_COUNT]
    _, arm, head, direction = _shoulders(rig, vertices)[side]
    down = np.array([0.0, -1.0, 0.0])
    angle = np.array(np.arccos(np.clip(direction @ down, -1, 1)))
    q = quat.from_axis_angle(quat.unit(np.cross(direction, down)), angle)
    w = _arm_weight(joints[:BODY_VERTEX_COUNT], weights[:BODY_VERTEX_COUNT], arm)
    return body + w[:, None] * (head + quat.rotate(q, body - head) - body)
