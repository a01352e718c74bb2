"""Auto-rigging as a sequence of pure stages: interior, embedding, refinement, transfer, bone heat.

`embed_human(vertices, faces)` gives the refined simple skeleton; `autorig(vertices, faces, spec)`
the full rig described by a `RigSpec` (names, hierarchy, transfer offsets, which bones deform),
with the 4-influence skin. Every stage's wall time is returned (`timings`, seconds).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from service.rig.autorig.embed import Embedding, Frame, body_frame, embed_skeleton
from service.rig.autorig.heat import bone_heat
from service.rig.autorig.medial import InteriorGraph, interior_graph
from service.rig.autorig.refine import refine_joints
from service.rig.autorig.skeleton import HUMAN, Skeleton
from service.rig.autorig.transfer import Transfer, apply_transfer
from service.rig.autorig.volume import Volume, signed_volume

__all__ = ["GRID_CELLS", "Embedded", "RigSpec", "AutoRig", "embed_human", "autorig", "place_rig"]

GRID_CELLS = 220  # grid cells over the mesh's height (7.6 mm on a 1.67 m body)


@dataclass(frozen=True)
class Embedded:
    """The simple skeleton in one mesh: `joints` [J, 3] refined, plus the intermediate results."""

    joints: np.ndarray
    frame: Frame
    volume: Volume
    graph: InteriorGraph
    embedding: Embedding
    timings: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class RigSpec:
    """A target rig as the auto-rigger builds it: `bones` [B] (parents first), `parents` [B], head
    and tail transfers, floor-pinned heads/tails (the floor root), `skinned` [B] bones that get heat."""

    name: str
    bones: tuple[str, ...]
    parents: np.ndarray
    head: Transfer
    tail: Transfer
    head_floor: np.ndarray
    tail_floor: np.ndarray
    skinned: np.ndarray


@dataclass(frozen=True)
class AutoRig:
    """A rig built for one mesh: bone `heads`/`tails` [B, 3], skin [V, 4] indexing `bones`."""

    name: str
    bones: tuple[str, ...]
    parents: np.ndarray
    heads: np.ndarray
    tails: np.ndarray
    skin_joints: np.ndarray
    skin_weights: np.ndarray
    simple: np.ndarray
    penalty: float
    timings: dict[str, float]


def embed_human(vertices: np.ndarray, faces: np.ndarray, skeleton: Skeleton = HUMAN,
                cells: int = GRID_CELLS) -> Embedded:
    """The refined simple skeleton of a mesh (metres, Y up, facing +Z): vertices [V, 3], faces [F, 3]."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    timings = {}
    clock = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[stage] = now - clock
        clock = now

    frame = body_frame(vertices)
    volume = signed_volume(vertices, faces, spacing=frame.scale * 1.666 / cells)
    lap("distance_field")
    graph = interior_graph(volume)
    lap("interior_graph")
    embedding = embed_skeleton(graph, skeleton, frame)
    lap("embedding")
    joints = refine_joints(embedding, graph, volume, skeleton, frame, vertices, faces)
    lap("refinement")
    return Embedded(joints, frame, volume, graph, embedding, timings)


def place_rig(spec: RigSpec, simple: np.ndarray, frame: Frame, skeleton: Skeleton = HUMAN) -> tuple[np.ndarray, np.ndarray]:
    """Heads and tails [B, 3] of the spec's bones on an embedded skeleton; a floor root goes to the
    floor between the ankles, pointing to between the balls of the feet (as `service.rig.rig`)."""
    heads = apply_transfer(spec.head, simple, skeleton, frame.scale)
    tails = apply_transfer(spec.tail, simple, skeleton, frame.scale)
    ankle = simple[[skeleton.index("ankle_l"), skeleton.index("ankle_r")]].mean(axis=0)
    ball = simple[[skeleton.index("ball_l"), skeleton.index("ball_r")]].mean(axis=0)
    heads[spec.head_floor] = [ankle[0], frame.floor, ankle[2]]
    tails[spec.tail_floor] = [ball[0], frame.floor, ball[2]]
    return heads, tails


def autorig(vertices: np.ndarray, faces: np.ndarray, spec: RigSpec, skeleton: Skeleton = HUMAN) -> AutoRig:
    """The rig `spec` embedded in and skinned to the mesh vertices [V, 3], triangles [F, 3]."""
    embedded = embed_human(vertices, faces, skeleton)
    clock = time.perf_counter()
    heads, tails = place_rig(spec, embedded.joints, embedded.frame, skeleton)
    skinned = np.flatnonzero(spec.skinned)
    joints, weights = bone_heat(vertices, faces, heads[skinned], tails[skinned], embedded.volume)
    timings = {**embedded.timings, "skinning": time.perf_counter() - clock}
    return AutoRig(name=spec.name, bones=spec.bones, parents=spec.parents, heads=heads, tails=tails,
                   skin_joints=skinned[joints].astype(np.int32), skin_weights=weights, simple=embedded.joints,
                   penalty=embedded.embedding.penalty, timings=timings)
