"""The annotations of the frames of one sequence: a body, its retargeted window, skinned vertices,
joints projected into the cameras, and the renders.

`Context` holds what a worker loads once per plan (model, rig, clips, part map, GL context).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from service.assembly.targets import target_from_body
from service.body.assets import BODY_VERTEX_COUNT
from service.body.model import BodyModel
from service.body.template import load_template
from service.datasets.cameras import extrinsics, in_frame, intrinsics, project
from service.datasets.parts import PartMap, part_map
from service.datasets.sampling import Plan, draw_body, draw_sequence
from service.datasets.skinning import skin
from service.motion.skinning import rest_matrix
from service.geometry.half import to_half
from service.motion.anatomy import analyse_skeleton
from service.motion.io.bvh_read import parse_bvh
from service.motion.match import match_skeleton
from service.motion.retarget import RetargetOptions, retarget
from service.motion.skeleton import Motion, ancestors
from service.rig.rig import Rig, load_rig

SKIN_ALBEDO = (0.80, 0.62, 0.52)  # linear RGB of the shaded render
NEAR_M = 0.05
#: A joint counts as visible when the rendered surface on its pixel is at most this far in front
#: of it: a multiple of the joint's depth under the skin (the median distance to its 32 nearest
#: vertices on the mean body), plus a floor.
_VISIBLE_SCALE, _VISIBLE_FLOOR_M, _NEAREST = 1.5, 0.02, 32


@dataclass
class Body:
    vertices: np.ndarray  # [19158, 3] metres
    draw: object
    target: object  # TargetSkeleton
    skin_matrix: object  # scipy.sparse [V, 4 J], see service.datasets.skinning
    model: BodyModel

    @cached_property
    def achieved(self) -> dict[str, float]:
        """The body's measurements (cm, kg): only worked out for the `measurements` output."""
        return self.model.measurements.evaluate_dict(self.vertices)


@dataclass
class Context:
    plan: Plan
    model: BodyModel
    rig: Rig
    skin_joints: np.ndarray
    skin_weights: np.ndarray
    motions: list[Motion]
    parts: PartMap
    hips: int
    tolerance: np.ndarray  # [J] metres, see _VISIBLE_SCALE
    bodies: dict[int, Body] = field(default_factory=dict)
    _raster: object = None

    @classmethod
    def load(cls, plan: Plan) -> "Context":
        model = BodyModel.load(plan.model_dir)
        rig = load_rig(plan.spec.bodies.rig)
        joints = np.asarray(rig.skin_joints[:BODY_VERTEX_COUNT])
        weights = np.asarray(rig.skin_weights[:BODY_VERTEX_COUNT])
        motions = [parse_bvh(Path(c.path).read_bytes()) for c in plan.clips]
        mean = model.decode(np.zeros(model.k))  # the part map is the mean body's, the same for all
        target = target_from_body(mean, rig)
        parts = part_map(target, joints, weights)
        hips = analyse_skeleton(target.parents, target.rest, dict(enumerate(target.tails))).hips
        tolerance = _tolerance(target.rest, mean[:BODY_VERTEX_COUNT])
        tolerance[[a for a in ancestors(target.parents, hips) if a != hips]] = -1.0  # a floor root is never seen
        return cls(plan, model, rig, joints, weights, motions, parts, hips, tolerance)

    @property
    def rasterizer(self):
        if self._raster is None:
            from service.render.rasterizer import Rasterizer

            cams = self.plan.spec.cameras
            self._raster = Rasterizer(*cams.resolution, load_template().triangles, self.parts.vertex_parts, SKIN_ALBEDO,
                                      cameras=cams.count)
        return self._raster

    def body(self, index: int) -> Body:
        """Body `index` (kept for the shard: its sequences are consecutive)."""
        if index not in self.bodies:
            self.bodies = {index: make_body(self.model, self.rig, draw_body(self.plan, index),
                                            self.skin_joints, self.skin_weights)}
        return self.bodies[index]


def _tolerance(heads: np.ndarray, body: np.ndarray) -> np.ndarray:
    """[J] metres: how far in front of a joint the visible surface may be (see _VISIBLE_SCALE)."""
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(body).query(heads, k=_NEAREST)
    return _VISIBLE_SCALE * np.median(dist, axis=1) + _VISIBLE_FLOOR_M


def make_body(model: BodyModel, rig: Rig, draw, skin_joints: np.ndarray, skin_weights: np.ndarray) -> Body:
    """The drawn body: meeting its measurement targets, or a population draw from the prior
    (projected onto the plausible ball like the solver's bodies)."""
    if draw.targets:
        weights = model.solve(draw.targets, sex=draw.sex, age=draw.age).weights
    else:
        plausible = model.plausible(draw.sex, draw.age)
        u = draw.normal
        norm = float(np.linalg.norm(u))
        if norm > plausible.radius:
            u = u * (plausible.radius / norm)
        weights = plausible.prior.colour(u)
    vertices = model.decode(weights)
    target = target_from_body(vertices, rig)
    a = rest_matrix(vertices[:BODY_VERTEX_COUNT], skin_joints, skin_weights, len(target.parents))
    return Body(vertices, draw, target, a, model)


@dataclass
class SequenceFrames:
    sequence: int
    draw: object  # SequenceDraw
    body: Body
    frames: list[int]  # frame indices inside the window
    joints: np.ndarray  # [F, J, 3] float32 world metres
    vertices: np.ndarray | None  # [F, V, 3] in the spec's vertices dtype (when an output)
    k: np.ndarray  # [3, 3]
    rotations: np.ndarray  # [C, 3, 3]
    translations: np.ndarray  # [F, C, 3]
    keypoints: np.ndarray  # [F, C, J, 2]
    in_frame: np.ndarray  # [F, C, J]
    visible: np.ndarray | None  # [F, C, J] (with a depth render)
    renders: list[list] | None  # [F][C] Render


def _retarget(ctx: Context, body: Body, seq) -> tuple[np.ndarray, np.ndarray]:
    spec = ctx.plan.spec.motions
    motion = ctx.motions[seq.clip]
    target = body.target
    mapping = match_skeleton(motion, target.names, target.parents, target.rest, target.tails)
    options = RetargetOptions(fps=spec.fps, start=seq.start / spec.fps, end=(seq.start + spec.window - 1) / spec.fps)
    clip = retarget(motion, mapping, target, options)
    if len(clip.times) < spec.window:
        raise RuntimeError(f"clip {ctx.plan.clips[seq.clip].name}: {len(clip.times)} frames from "
                           f"{seq.start}, fewer than the window {spec.window}")
    return clip.positions[: spec.window], clip.world_rotations[: spec.window]


def sequence_frames(ctx: Context, plan: Plan, sequence: int, frames: list[int], timings: dict) -> SequenceFrames:
    """Everything but the encoding for `frames` of `sequence` (the whole window is retargeted,
    so a frame's numbers do not depend on which shard asks for it)."""
    t0 = time.perf_counter()
    seq = draw_sequence(plan, sequence)
    body = ctx.body(seq.body)
    positions, world = _retarget(ctx, body, seq)
    positions, world = positions[frames], world[frames]
    t1 = time.perf_counter()
    skinned = vertices = None
    if plan.spec.renders:
        skinned = skin(body.skin_matrix, body.target.rest, world, positions)  # [F, V, 3] float32
    if "vertices" in plan.spec.outputs:
        dtype = plan.spec.vertices_dtype
        if skinned is None:
            vertices = skin(body.skin_matrix, body.target.rest, world, positions, dtype)
        else:
            vertices = to_half(skinned) if dtype == "float16" else skinned
    t2 = time.perf_counter()
    cams = plan.spec.cameras
    w, h = cams.resolution
    k = intrinsics(plan.spec.focal_px, w, h)
    rotations, translations = extrinsics(seq.cameras, positions[:, ctx.hips])
    uv, z = project(positions, k, rotations, translations)
    inside = in_frame(uv, z, w, h, NEAR_M)
    t3 = time.perf_counter()
    renders = visible = None
    if plan.spec.renders:
        renders = [ctx.rasterizer.render(skinned[f], [(k, rotations[c], translations[f, c]) for c in range(cams.count)])
                   for f in range(len(frames))]
        visible = _visible(uv, z, inside, renders, ctx.tolerance)
    t4 = time.perf_counter()
    for stage, dt in (("retarget", t1 - t0), ("skin", t2 - t1), ("project", t3 - t2), ("render", t4 - t3)):
        timings[stage] += dt
    return SequenceFrames(sequence, seq, body, frames, positions.astype(np.float32), vertices, k, rotations,
                          translations, uv.astype(np.float32), inside, visible, renders)


def _visible(uv: np.ndarray, z: np.ndarray, inside: np.ndarray, renders: list[list], tolerance: np.ndarray) -> np.ndarray:
    """[F, C, J]: in the frame and not hidden: the rendered surface on the joint's pixel (the
    depth render's millimetres) is at most `tolerance` in front of the joint (joints lie inside
    the body)."""
    h, w = renders[0][0].depth_mm.shape
    px = np.clip(np.rint(np.nan_to_num(uv)).astype(np.int64), 0, [w - 1, h - 1])  # [F, C, J, 2]
    surface = np.array([[r.depth_mm[px[f, c, :, 1], px[f, c, :, 0]] for c, r in enumerate(row)]
                        for f, row in enumerate(renders)]) / 1000.0
    return inside & (surface > 0) & (z - surface <= tolerance)


__all__ = ["Context", "Body", "SequenceFrames", "make_body", "sequence_frames", "SKIN_ALBEDO"]
