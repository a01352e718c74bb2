"""Animate a body with a BVH clip: parse, match, retarget, then a GLB or an NPZ of poses.

`animate_body` is the one entry point for the API and the CLI. Errors caused by the request are
`InputRejected`: the BVH reader's `BvhError` (malformed or over-limit file), `MatchError` (not a
biped) and bad options (time range, fps, format, too many frames for NPZ). Anything else (such
as `RigAnalysisError`) is a defect of the service.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from service.assembly.body_glb import body_glb
from service.assembly.targets import target_from_body
from service.body.assets import BODY_VERTEX_COUNT
from service.errors import InputRejected
from service.gltf.writer import Animation
from service.motion.io.bvh_read import parse_bvh
from service.motion.match import match_skeleton
from service.motion.retarget import Retargeted, RetargetOptions, TargetSkeleton, retarget
from service.motion.skinning import rest_matrix, transform_columns
from service.rig.rig import load_rig
from service.rig.shoulders import corrected_weights

__all__ = [
    "AnimationOptions",
    "AnimationResult",
    "animate_body",
    "skin_vertices",
    "GLB_MEDIA_TYPE",
    "NPZ_MEDIA_TYPE",
    "FORMATS",
    "MAX_NPZ_FRAMES",
]

GLB_MEDIA_TYPE = "model/gltf-binary"
NPZ_MEDIA_TYPE = "application/x-npz"
FORMATS = ("glb", "npz")
CONTACT_MODES = ("auto", "off")
#: NPZ output holds every vertex of every frame (13,380 x 3 float32 = 160 kB a frame): 900 frames
#: (30 s at 30 fps) are a 145 MB file, about twice that in memory while it is written.
MAX_NPZ_FRAMES = 900
_SKIN_CHUNK = 32  # frames skinned at once (the product of a chunk: 13,380 x 96 float64, 10 MB)


@dataclass
class AnimationOptions:
    fps: float = 30.0  # output frame rate (None: the source's own frames)
    start: float | None = None  # seconds from the first motion frame (after a skipped T-pose)
    end: float | None = None
    in_place: bool = False
    format: str = "glb"
    contact: str = "auto"  # "auto": ground contact, leg IK, arms out of the body; "off": none of it


@dataclass
class AnimationResult:
    data: bytes
    media_type: str
    frames: int
    fps: float
    duration_s: float
    mapping: dict[str, str | None] = field(default_factory=dict)  # target joint -> source joint


def animate_body(
    vertices: np.ndarray,
    rig: str,
    bvh: bytes,
    options: AnimationOptions = AnimationOptions(),
    progress: Callable[[float], None] | None = None,
) -> AnimationResult:
    """The body `vertices` [19158, 3] (metres, Y up, facing +Z, on y = 0) with rig `rig` playing
    the BVH clip `bvh`. GLB: the skinned body and one LINEAR animation (rotation channels for
    the driven joints, translation for the root joint, times from 0 at `fps`). NPZ: arrays
    `vertices` [F, 13380, 3] float32 (linear blend skinning), `joints` [F, J, 3] float32 (joint
    heads), `times` [F] float64 seconds, `joint_names` [J] str, `parents` [J] int.
    `progress(fraction)` is called with increasing fractions ending at 1.0.
    """
    report = progress or (lambda fraction: None)
    fmt = options.format.lower()
    if fmt not in FORMATS:
        raise InputRejected(f"format must be one of {FORMATS}, got {options.format!r}")
    if options.contact not in CONTACT_MODES:
        raise InputRejected(f"contact must be one of {CONTACT_MODES}, got {options.contact!r}")
    try:
        fps = None if options.fps is None else float(options.fps)
    except (TypeError, ValueError):
        raise InputRejected(f"fps must be a positive number, got {options.fps!r}") from None
    if fps is not None and not (fps > 0 and np.isfinite(fps)):
        raise InputRejected(f"fps must be a positive number, got {options.fps!r}")
    vertices = np.asarray(vertices, dtype=np.float64)
    report(0.0)
    motion = parse_bvh(bvh)
    report(0.25)
    target = target_from_body(vertices, rig)
    mapping = match_skeleton(motion, target.names, target.parents, target.rest, target.tails)
    report(0.35)
    constrained = options.contact == "auto"  # "off": the source's joint angles, untouched
    settings = RetargetOptions(fps=fps, start=options.start, end=options.end, in_place=options.in_place,
                               contact=constrained, penetration=constrained)
    clip = retarget(motion, mapping, target, settings)
    frames = len(clip.times)
    if fmt == "npz" and frames > MAX_NPZ_FRAMES:
        raise InputRejected(f"{frames} frames exceed the NPZ limit of {MAX_NPZ_FRAMES}: shorten the range or lower fps")
    report(0.6)
    if fmt == "glb":
        data, media = _glb(vertices, rig, clip, mapping.joints), GLB_MEDIA_TYPE
    else:
        data, media = _npz(vertices, rig, clip, target, report), NPZ_MEDIA_TYPE
    report(1.0)
    return AnimationResult(
        data=data,
        media_type=media,
        frames=frames,
        fps=float(fps) if fps is not None else 1.0 / motion.frame_time,
        duration_s=float(clip.times[-1]),
        mapping=dict(mapping.joints),
    )


def _glb(vertices: np.ndarray, rig: str, clip: Retargeted, mapping: dict[str, str | None]) -> bytes:
    animation = Animation(
        times=clip.times,
        rotations=clip.rotations,
        root_translation=clip.root_translation,
        animated=clip.animated,
        name="clip",
    )
    extras = {
        "animation": {
            "frames": len(clip.times),
            "duration_s": float(clip.times[-1]),
            "source_start_s": clip.source_start_s,
            "skipped_calibration_frame": clip.skipped_tpose,
            "root_scale": clip.scale,
            "contact": "off" if clip.contacts is None else "auto",
            "contact_frames": None if clip.contacts is None else [int(n) for n in clip.contacts.sum(axis=1)],
            "mapping": {t: s for t, s in mapping.items() if s is not None},
        }
    }
    return body_glb(vertices, rig, extras=extras, animation=animation)


def skin_vertices(rest_vertices: np.ndarray, skin_joints: np.ndarray, skin_weights: np.ndarray,
                  rest_heads: np.ndarray, world_rotations: np.ndarray, positions: np.ndarray,
                  progress: Callable[[float], None] | None = None) -> np.ndarray:
    """Linear blend skinning, float32 [F, V, 3]: v' = sum_k w_k (p_k + R_k (v - h_k)), in float64:
    per chunk of frames one sparse product of the body's rest matrix with the joints' transforms
    (`service.motion.skinning.rest_matrix`): 300 frames in 54 ms against 219 for blending each vertex's
    transform first, the same floats."""
    count_v = len(rest_vertices)
    frames, count_j = world_rotations.shape[:2]
    a = rest_matrix(rest_vertices, skin_joints, skin_weights, count_j, dtype=np.float64)
    out = np.empty((frames, count_v, 3), dtype=np.float32)
    for lo in range(0, frames, _SKIN_CHUNK):
        hi = min(lo + _SKIN_CHUNK, frames)
        columns = transform_columns(world_rotations[lo:hi], positions[lo:hi], rest_heads, np.float64)
        product = a @ columns.reshape(4 * count_j, -1)  # [V, f*3]
        out[lo:hi] = product.reshape(count_v, hi - lo, 3).transpose(1, 0, 2)
        if progress is not None:
            progress(hi / frames)
    return out


def _npz(vertices: np.ndarray, rig: str, clip: Retargeted, target: TargetSkeleton,
         report: Callable[[float], None]) -> bytes:
    skin_joints, skin_weights = corrected_weights(load_rig(rig))  # as the GLB skins
    skinned = skin_vertices(
        vertices[:BODY_VERTEX_COUNT],
        np.asarray(skin_joints[:BODY_VERTEX_COUNT]),
        np.asarray(skin_weights[:BODY_VERTEX_COUNT]),
        target.rest,
        clip.world_rotations,
        clip.positions,
        progress=lambda f: report(0.6 + 0.3 * f),
    )
    buffer = io.BytesIO()
    np.savez(
        buffer,
        vertices=skinned,
        joints=clip.positions.astype(np.float32),
        times=np.asarray(clip.times, dtype=np.float64),
        joint_names=np.asarray(target.names),
        parents=np.asarray(target.parents, dtype=np.int32),
    )
    return buffer.getvalue()
