"""The auto-rigger measured against MakeHuman's artist rig on bodies of hm08 topology.

On each body the template's own rig is ignored, the body (its 13,380 surface vertices and
triangles, nothing else) is auto-rigged, and compared with the rig placed on it by MakeHuman:

* joint positions: distance of every deforming, non-finger head (fingers are not embedded);
* skinning weights: per-vertex L1 between the dense weight rows (the artist's finger weights
  summed into the hand, since the auto-rig gives the whole hand to the hand bone), 0 to 2;
* the same BVH clip through both rigs (same matcher, retargeter and linear blend skinning):
  per-vertex distance over all frames.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, replace

import numpy as np

from service.assembly.animate import AnimationOptions, animate_body
from service.assembly.autorigged import animate_rigged, rig_mesh
from service.body.assets import BODY_VERTEX_COUNT
from service.body.template import load_template
from service.rig.autorig import AutoRig
from service.rig.rig import Rig, load_rig
from service.rig.shoulders import corrected_weights

__all__ = ["BodyScore", "score_body", "dense_weights", "summarise", "clip_causes"]

ELBOWS = ("lowerarm_l", "lowerarm_r")
KNEES = ("calf_l", "calf_r")


@dataclass
class BodyScore:
    joint_names: list[str]
    joint_error_m: np.ndarray  # [J] compared joints
    weight_l1: np.ndarray  # [V]
    clip_distance_m: np.ndarray | None  # [F * V] or None without a clip
    timings: dict[str, float]
    rigged: AutoRig


def dense_weights(joints: np.ndarray, weights: np.ndarray, count: int, merge: np.ndarray | None = None) -> np.ndarray:
    """Dense [V, count] weights of 4-influence skins; `merge` maps bones onto others first."""
    idx = joints if merge is None else merge[joints]
    out = np.zeros((len(joints), count))
    np.add.at(out, (np.arange(len(joints))[:, None].repeat(joints.shape[1], axis=1), idx), weights)
    return out


def _hand_merge(rig: Rig, skinned: np.ndarray) -> np.ndarray:
    """Each bone mapped to itself, or, for a bone that gets no heat, to its nearest skinned ancestor."""
    merge = np.arange(rig.joint_count)
    for b in range(rig.joint_count):
        p = b
        while not skinned[p] and rig.parents[p] >= 0:
            p = rig.parents[p]
        merge[b] = p
    return merge


def score_body(vertices: np.ndarray, bvh: bytes | None = None, clip_end_s: float = 2.0) -> BodyScore:
    """Auto-rig body `vertices` [19158, 3] with game_engine and compare (see the module docstring)."""
    rig = load_rig("game_engine")
    body = np.asarray(vertices, dtype=np.float64)[:BODY_VERTEX_COUNT]
    faces = load_template().triangles
    rigged = rig_mesh(body, faces, "game_engine")
    skinned = np.zeros(rig.joint_count, dtype=bool)
    skinned[np.unique(rigged.skin_joints[rigged.skin_weights > 0])] = True
    compared = np.flatnonzero(rig.deforming & (_hand_merge(rig, skinned) == np.arange(rig.joint_count)))
    error = np.linalg.norm(rigged.heads - rig.heads(vertices), axis=1)[compared]
    merge = _hand_merge(rig, skinned)
    auto = dense_weights(rigged.skin_joints, rigged.skin_weights, rig.joint_count)
    artist = dense_weights(rig.skin_joints[:BODY_VERTEX_COUNT], rig.skin_weights[:BODY_VERTEX_COUNT], rig.joint_count, merge)
    distance = None
    if bvh is not None:
        options = AnimationOptions(format="npz", end=clip_end_s)
        a = np.load(io.BytesIO(animate_body(vertices, "game_engine", bvh, options).data))["vertices"]
        b = np.load(io.BytesIO(animate_rigged(body, faces, rigged, bvh, options).data))["vertices"]
        distance = np.linalg.norm(a - b, axis=2).ravel()
    return BodyScore([rig.bones[j] for j in compared], error, np.abs(auto - artist).sum(axis=1), distance,
                     rigged.timings, rigged)


def clip_causes(vertices: np.ndarray, rigged: AutoRig, bvh: bytes, clip_end_s: float = 2.0) -> dict:
    """Where the clip distance of one body comes from: per-vertex distances [F, V] (metres) to the
    artist's animation of the auto-rig as it is, of the artist's joints with the auto-rig's weights
    and of the auto-rig's joints with the artist's weights (each through `animate_rigged`, so the
    same target building), and the region [V] of each vertex (the artist's dominant bone, sides and
    fingers merged: hand, forearm, foot, ...)."""
    rig = load_rig("game_engine")
    body = np.asarray(vertices, dtype=np.float64)[:BODY_VERTEX_COUNT]
    faces = load_template().triangles
    options = AnimationOptions(format="npz", end=clip_end_s)
    joints, weights = (np.asarray(a)[:BODY_VERTEX_COUNT] for a in corrected_weights(rig))
    artist = replace(rigged, heads=rig.heads(vertices), tails=rig.tails(vertices))
    cases = {"auto_rig": rigged, "artist_joints_auto_weights": artist,
             "auto_joints_artist_weights": replace(rigged, skin_joints=joints, skin_weights=weights)}
    reference = np.load(io.BytesIO(animate_body(vertices, "game_engine", bvh, options).data))["vertices"]
    out = {}
    for name, r in cases.items():
        posed = np.load(io.BytesIO(animate_rigged(body, faces, r, bvh, options).data))["vertices"]
        out[name] = np.linalg.norm(posed - reference, axis=2)
    dominant = joints[np.arange(len(joints)), np.argmax(weights, axis=1)]
    names = [b[:-2] if b[-2:] in ("_l", "_r") else b for b in rig.bones]
    hand = [b.startswith(("index", "middle", "ring", "pinky", "thumb")) for b in names]
    out["region"] = np.array(["hand" if hand[b] else names[b].split("_")[0] for b in dominant])
    return out


def summarise(scores: list[BodyScore]) -> dict:
    """Figures over bodies, in centimetres (weights: L1 units)."""
    names = scores[0].joint_names
    errors = np.stack([s.joint_error_m for s in scores]) * 100
    pick = lambda group: errors[:, [names.index(n) for n in group]]  # noqa: E731
    out = {
        "bodies": len(scores),
        "joint_mean_cm": float(errors.mean()),
        "joint_max_cm": float(errors.max()),
        "elbow_mean_cm": float(pick(ELBOWS).mean()),
        "knee_mean_cm": float(pick(KNEES).mean()),
        "per_joint_mean_cm": {n: round(float(e), 2) for n, e in zip(names, errors.mean(axis=0))},
        "weight_l1_mean": float(np.mean([s.weight_l1.mean() for s in scores])),
        "weight_l1_median": float(np.median(np.concatenate([s.weight_l1 for s in scores]))),
    }
    clips = [s.clip_distance_m for s in scores if s.clip_distance_m is not None]
    if clips:
        all_d = np.concatenate(clips) * 100
        out["clip_vertex_p95_cm"] = float(np.percentile(all_d, 95))
        out["clip_vertex_median_cm"] = float(np.median(all_d))
    return out


def remeshed(vertices: np.ndarray, faces: np.ndarray, target_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """The surface remeshed to about `target_vertices` vertices (another topology): midpoint
    subdivision when it must grow, then quadric decimation (`fast-simplification`) to the count."""
    import fast_simplification
    import trimesh

    v, f = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    while len(v) < target_vertices:
        v, f = trimesh.remesh.subdivide(v, f)
    reduction = 1.0 - target_vertices / len(v)
    if reduction > 0:
        v, f = fast_simplification.simplify(v.astype(np.float32), f, target_reduction=reduction)
    return np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)
