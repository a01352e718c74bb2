"""Meshes of any topology, auto-rigged: the rig placed and skinned, a GLB, an animation.

`rig_mesh` runs the auto-rigger (`service.rig.autorig`) for one of our rigs; `rigged_glb` writes
the result with the same glTF writer as generated bodies, and `animate_rigged` plays a BVH clip on
it through the same matcher and retargeter (`service.assembly.animate` does it for hm08 bodies).
Failures caused by the mesh (no interior, not a humanoid) are `InputRejected`.
"""

from __future__ import annotations

import io
import json

import numpy as np

from service.assembly.animate import GLB_MEDIA_TYPE, NPZ_MEDIA_TYPE, AnimationOptions, AnimationResult, skin_vertices
from service.assembly.body_glb import vertex_normals
from service.assembly.mesh_input import Texture
from service.assembly.targets import _arms_and_solids, _sole_candidates
from service.errors import InputRejected
from service.gltf.writer import SKIN_TONE, Animation, BaseColorTexture, SkinnedMesh, write_glb
from service.motion.io.bvh_read import parse_bvh
from service.motion.match import match_skeleton
from service.motion.retarget import RetargetOptions, TargetSkeleton, retarget
from service.rig.autorig import AutoRig, NoInterior, NotHumanoid, autorig
from service.rig.autorig.specs import AUTORIG_RIGS, rig_spec

__all__ = ["AUTORIG_RIGS", "rig_mesh", "rigged_mesh", "rigged_glb", "animate_rigged", "rigged_target", "rig_npz",
           "load_rig_npz", "rig_inputs", "rig_work", "rigged_animation_work", "RIG_FILE"]

RIG_FILE = "rig.npz"  # the input file of an animation job of a rig


def rig_mesh(vertices: np.ndarray, faces: np.ndarray, rig: str = "game_engine") -> AutoRig:
    """Auto-rig a mesh (metres, Y up, facing +Z, [V, 3] and triangles [F, 3]) with rig `rig`."""
    if rig not in AUTORIG_RIGS:
        raise InputRejected(f"rig must be one of {AUTORIG_RIGS}, got {rig!r}")
    try:
        return autorig(vertices, faces, rig_spec(rig))
    except (NoInterior, NotHumanoid) as exc:
        raise InputRejected(str(exc)) from exc


def rigged_mesh(vertices: np.ndarray, faces: np.ndarray, rigged: AutoRig, texture: Texture | None = None,
                name: str = "body") -> SkinnedMesh:
    """The skinned mesh of an auto-rigged mesh; with the input's `texture`, its vertices split at
    the UV seams again, each copy with its merged vertex's position, normal and skin (so a seam
    never opens when the mesh moves), and its base colour image if it had one; without, no
    texture coordinates."""
    vertices = np.asarray(vertices, dtype=np.float64)
    normals = vertex_normals(vertices, faces)
    joints, weights, indices, uvs = rigged.skin_joints, rigged.skin_weights, faces, None
    if texture is not None:
        pick = texture.vertex
        vertices, normals, joints, weights = vertices[pick], normals[pick], joints[pick], weights[pick]
        indices, uvs = texture.faces, np.asarray(texture.uvs, np.float64)
    return SkinnedMesh(
        positions=vertices.astype(np.float32),
        normals=normals.astype(np.float32),
        uvs=uvs,
        indices=np.asarray(indices, dtype=np.int64),
        joint_names=list(rigged.bones),
        parents=np.asarray(rigged.parents),
        joint_positions=rigged.heads,
        skin_joints=joints,
        skin_weights=weights,
        base_color=SKIN_TONE,
        name=name,
        texture=None if texture is None else texture.image,
    )


def rigged_glb(vertices: np.ndarray, faces: np.ndarray, rigged: AutoRig, texture: Texture | None = None,
               extras: dict | None = None, animation: Animation | None = None) -> bytes:
    """GLB bytes of the auto-rigged mesh (optionally animated), with the input's texture
    coordinates when it had some."""
    return write_glb(rigged_mesh(vertices, faces, rigged, texture), animation=animation, extras=extras)


def rigged_target(vertices: np.ndarray, rigged: AutoRig) -> TargetSkeleton:
    """The retarget's target for an auto-rigged mesh, as `target_from_body` builds a body's: its
    joints, the feet's support points, and the arms' points and torso/thigh solids (so the arms are
    kept out of the body here too)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    parents = np.asarray(rigged.parents, dtype=np.int64)
    sole, weights = _sole_candidates(vertices, rigged, parents, rigged.heads, rigged.tails)
    arms, solids = _arms_and_solids(vertices, rigged, parents, rigged.heads, rigged.tails)
    return TargetSkeleton(list(rigged.bones), parents, rigged.heads, rigged.tails, sole, weights, arms, solids)


def animate_rigged(vertices: np.ndarray, faces: np.ndarray, rigged: AutoRig, bvh: bytes,
                   options: AnimationOptions = AnimationOptions(), texture: Texture | None = None) -> AnimationResult:
    """The auto-rigged mesh playing the BVH clip: GLB (with `texture`'s coordinates, see
    `rigged_mesh`), or NPZ (`vertices` [F, V, 3] of the merged vertices, `joints`, `times`,
    `joint_names`, `parents`) as `service.assembly.animate.animate_body` writes them."""
    fmt = options.format.lower()
    if fmt not in ("glb", "npz"):
        raise InputRejected(f"format must be glb or npz, got {options.format!r}")
    motion = parse_bvh(bvh)
    target = rigged_target(vertices, rigged)
    mapping = match_skeleton(motion, target.names, target.parents, target.rest, target.tails)
    clip = retarget(motion, mapping, target, RetargetOptions(fps=options.fps, start=options.start, end=options.end,
                                                             in_place=options.in_place))
    if fmt == "glb":
        animation = Animation(times=clip.times, rotations=clip.rotations, root_translation=clip.root_translation,
                              animated=clip.animated, name="clip")
        extras = {"animation": {"frames": len(clip.times), "duration_s": float(clip.times[-1]),
                                "mapping": {t: s for t, s in mapping.joints.items() if s is not None}}}
        data, media = rigged_glb(vertices, faces, rigged, texture, extras, animation), GLB_MEDIA_TYPE
    else:
        skinned = skin_vertices(np.asarray(vertices, dtype=np.float64), rigged.skin_joints, rigged.skin_weights,
                                target.rest, clip.world_rotations, clip.positions)
        buffer = io.BytesIO()
        np.savez(buffer, vertices=skinned, joints=clip.positions.astype(np.float32), times=clip.times,
                 joint_names=np.asarray(target.names), parents=target.parents.astype(np.int32))
        data, media = buffer.getvalue(), NPZ_MEDIA_TYPE
    fps = options.fps if options.fps is not None else 1.0 / motion.frame_time
    return AnimationResult(data=data, media_type=media, frames=len(clip.times), fps=float(fps),
                           duration_s=float(clip.times[-1]), mapping=dict(mapping.joints))


# ----------------------------------------------------------------------------- jobs (`service.jobs`)

_RIG_ARRAYS = ("parents", "heads", "tails", "skin_joints", "skin_weights", "simple")


def _texture_arrays(texture: Texture | None) -> dict[str, np.ndarray]:
    if texture is None:
        return {}
    arrays = {"uvs": np.asarray(texture.uvs, np.float64), "texture_faces": np.asarray(texture.faces, np.int32),
              "texture_vertex": np.asarray(texture.vertex, np.int32)}
    if texture.image is not None:
        image = texture.image
        arrays |= {"image": np.frombuffer(image.data, np.uint8), "image_mime": np.asarray(image.mime),
                   "image_sampler": np.asarray(json.dumps(image.sampler, sort_keys=True)),
                   "image_factor": np.asarray(image.factor, np.float64)}
    return arrays


def _texture_of(z) -> Texture | None:
    """The `Texture` stored by `_texture_arrays` in an NPZ, if any (rigs stored before texture
    coordinates were kept have none)."""
    if "uvs" not in z.files:
        return None
    image = None
    if "image" in z.files:
        image = BaseColorTexture(z["image"].tobytes(), str(z["image_mime"]), json.loads(str(z["image_sampler"])),
                                 tuple(float(c) for c in z["image_factor"]))
    return Texture(uvs=z["uvs"], faces=z["texture_faces"].astype(np.int64), vertex=z["texture_vertex"].astype(np.int64),
                   image=image)


def rig_inputs(faces: np.ndarray, texture: Texture | None = None) -> bytes:
    """A rig job's input beside its vertices: the faces and the texture coordinates (NPZ bytes)."""
    buffer = io.BytesIO()
    np.savez(buffer, faces=np.asarray(faces, np.int32), **_texture_arrays(texture))
    return buffer.getvalue()


def rig_npz(vertices: np.ndarray, faces: np.ndarray, rigged: AutoRig, texture: Texture | None = None) -> bytes:
    """An auto-rigged mesh as NPZ bytes: what a rig job stores, and what animating it reads back."""
    buffer = io.BytesIO()
    np.savez(buffer, vertices=np.asarray(vertices, np.float64), faces=np.asarray(faces, np.int32),
             bones=np.asarray(rigged.bones), name=np.asarray(rigged.name), penalty=np.asarray(rigged.penalty),
             **{k: np.asarray(getattr(rigged, k)) for k in _RIG_ARRAYS}, **_texture_arrays(texture))
    return buffer.getvalue()


def load_rig_npz(data: bytes) -> tuple[np.ndarray, np.ndarray, AutoRig, Texture | None]:
    """(vertices [V, 3], faces [F, 3], the rig, the texture coordinates) of `rig_npz` bytes."""
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        rigged = AutoRig(name=str(z["name"]), bones=tuple(str(b) for b in z["bones"]), penalty=float(z["penalty"]),
                         timings={}, **{k: z[k] for k in _RIG_ARRAYS})
        return z["vertices"], z["faces"].astype(np.int64), rigged, _texture_of(z)


def rig_work(vertices: np.ndarray, rig: str, clip: bytes, options: AnimationOptions, progress=None,
             inputs=None) -> dict:
    """A rig job: `clip` holds the faces and texture coordinates (`rig_inputs`; a bare `.npy` of
    faces from before them), the mesh already normalised by `load_mesh`."""
    loaded = np.load(io.BytesIO(clip), allow_pickle=False)
    if isinstance(loaded, np.ndarray):
        faces, texture = loaded.astype(np.int64), None
    else:
        with loaded:
            faces, texture = loaded["faces"].astype(np.int64), _texture_of(loaded)
    if progress is not None:
        progress(0.05)
    rigged = rig_mesh(vertices, faces, rig)
    return {"data": rig_npz(vertices, faces, rigged, texture), "media_type": NPZ_MEDIA_TYPE}


def rigged_animation_work(vertices: np.ndarray, rig: str, clip: bytes, options: AnimationOptions, progress=None,
                          inputs=None) -> AnimationResult:
    """An animation job of a rig: its `RIG_FILE` (the rig job's result) in the input folder `inputs`."""
    mesh_vertices, faces, rigged, texture = load_rig_npz((inputs / RIG_FILE).read_bytes())
    if rigged.name != rig:
        raise InputRejected(f"the rig is {rigged.name}, not {rig}")
    return animate_rigged(mesh_vertices, faces, rigged, clip, options, texture)
