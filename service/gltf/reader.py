"""A small GLB reader for checks: the skinned mesh, skeleton and first animation of a GLB we wrote
(or any LINEAR-sampled skinned glTF), and forward kinematics of its joints over time.

Tests, benchmarks and `bodies measure` use it to check what engines will see; the service reads
only an uploaded GLB's base colour image with it (`base_color_texture`, for the auto-rigger).
"""

from __future__ import annotations

import base64

import numpy as np
import pygltflib as gl

from service.geometry import quat
from service.gltf.writer import COMPONENT_DTYPES, TYPE_WIDTHS, BaseColorTexture


def _accessor_array(gltf: gl.GLTF2, blob: bytes, index: int) -> np.ndarray:
    """Decode an accessor to a float64 [count, width] array (normalized ints scaled)."""
    accessor = gltf.accessors[index]
    view = gltf.bufferViews[accessor.bufferView]
    dtype = np.dtype(COMPONENT_DTYPES[accessor.componentType])
    width = TYPE_WIDTHS[accessor.type]
    stride = view.byteStride or dtype.itemsize * width
    start = (view.byteOffset or 0) + (accessor.byteOffset or 0)
    rows = np.lib.stride_tricks.as_strided(
        np.frombuffer(blob, dtype=dtype, count=(accessor.count - 1) * stride // dtype.itemsize + width, offset=start),
        shape=(accessor.count, width),
        strides=(stride, dtype.itemsize),
    )
    values = rows.astype(np.float64)
    return values / np.iinfo(dtype).max if accessor.normalized else values


def _joint_parents(gltf: gl.GLTF2, joints: list[int]) -> np.ndarray:
    """Parent of each skin joint as an index into `joints` (-1 when not a joint)."""
    position = {node: j for j, node in enumerate(joints)}
    parents = np.full(len(joints), -1)
    for node_index, node in enumerate(gltf.nodes):
        for child in node.children:
            if child in position and node_index in position:
                parents[position[child]] = position[node_index]
    return parents


def _node_matrix(node: gl.Node) -> np.ndarray:
    """Local 4x4 (row-major, column vectors) of a node from its TRS or matrix."""
    if node.matrix:
        return np.asarray(node.matrix, dtype=np.float64).reshape(4, 4).T
    translation = np.asarray(node.translation or [0.0, 0.0, 0.0])
    rotation = np.asarray(node.rotation or [0.0, 0.0, 0.0, 1.0])
    scale = np.asarray(node.scale or [1.0, 1.0, 1.0])
    return _trs_matrices(translation[None], rotation[None], scale[None])[0]


def _ancestors_matrix(gltf: gl.GLTF2, node_index: int) -> np.ndarray:
    """World transform of a node's parent chain (identity for a scene root)."""
    parent_of = {child: i for i, node in enumerate(gltf.nodes) for child in node.children}
    matrix = np.eye(4)
    while node_index in parent_of:
        node_index = parent_of[node_index]
        matrix = _node_matrix(gltf.nodes[node_index]) @ matrix
    return matrix


def _sample_channel(times: np.ndarray, values: np.ndarray, at: np.ndarray, path: str) -> np.ndarray:
    """LINEAR sampling (slerp for rotations), clamped outside the keyed range."""
    if len(times) == 1:
        return np.repeat(values, len(at), axis=0)
    k = np.clip(np.searchsorted(times, at, side="right") - 1, 0, len(times) - 2)
    u = np.clip((at - times[k]) / (times[k + 1] - times[k]), 0.0, 1.0)[:, None]
    a, b = values[k], values[k + 1]
    if path != gl.ROTATION:
        return a + (b - a) * u
    return quat.slerp(a, b, u[:, 0])


def _read_animation(gltf: gl.GLTF2, blob: bytes, joints: list[int]) -> dict | None:
    """The first animation's joint channels as raw keys plus per-frame local poses."""
    if not gltf.animations:
        return None
    animation = gltf.animations[0]
    position = {node: j for j, node in enumerate(joints)}
    channels = []
    for channel in animation.channels:
        sampler = animation.samplers[channel.sampler]
        if sampler.interpolation not in (None, gl.ANIM_LINEAR):
            raise ValueError(f"unsupported interpolation {sampler.interpolation}")
        if channel.target.node in position:
            channels.append(
                {
                    "joint": position[channel.target.node],
                    "path": channel.target.path,
                    "times": _accessor_array(gltf, blob, sampler.input)[:, 0],
                    "values": _accessor_array(gltf, blob, sampler.output),
                }
            )
    return {"name": animation.name, "channels": channels}


def base_color_texture(data: bytes) -> BaseColorTexture | None:
    """The base colour image of a GLB whose every primitive uses one material, with its sampler
    and factor; None when there is none, when the primitives use several materials, when it maps
    by another texture coordinate set than the first or through an extension (a texture
    transform, which the rigged GLB would not carry), or when its image is not inside the file."""
    gltf = gl.GLTF2.load_from_bytes(data)
    used = {p.material for m in gltf.meshes for p in m.primitives}
    if len(used) != 1 or None in used:
        return None
    pbr = gltf.materials[used.pop()].pbrMetallicRoughness
    info = pbr.baseColorTexture if pbr is not None else None
    if info is None or (info.texCoord or 0) != 0 or info.extensions:  # e.g. KHR_texture_transform: not carried
        return None
    texture = gltf.textures[info.index]
    if texture.source is None:
        return None
    image = gltf.images[texture.source]
    if image.bufferView is not None:
        view = gltf.bufferViews[image.bufferView]
        start = view.byteOffset or 0
        raw = gltf.binary_blob()[start:start + view.byteLength]
    elif image.uri and image.uri.startswith("data:"):
        raw = base64.b64decode(image.uri.split(",", 1)[1])
    else:  # an image file beside the GLB: not uploaded with it
        return None
    mime = _image_type(bytes(raw[:8]))
    if mime is None:
        return None
    sampler = gltf.samplers[texture.sampler] if texture.sampler is not None else None
    fields = {} if sampler is None else {k: getattr(sampler, k) for k in ("magFilter", "minFilter", "wrapS", "wrapT")
                                          if getattr(sampler, k) is not None}
    return BaseColorTexture(bytes(raw), mime, fields, tuple(float(c) for c in pbr.baseColorFactor or (1, 1, 1, 1)))


def _image_type(head: bytes) -> str | None:
    """PNG or JPEG by their signatures (what core glTF allows), else None."""
    if head == b"\x89PNG\r\n\x1a\n":
        return "image/png"
    return "image/jpeg" if head[:3] == b"\xff\xd8\xff" else None


def read_glb_skinned(data: bytes) -> dict:
    """Parse a GLB written by `write_glb` (first skinned mesh, skin and animation).

    Returns arrays: positions, normals, uvs (None when the mesh has none), indices [T, 3], skin_joints, skin_weights
    (dequantised), joint_names, parents (indices into the skin's joints), local rest
    translations / rotations (xyzw) / scales, inverse_bind_matrices [J, 4, 4]
    (row-major, column vectors), skeleton_parent_matrix (world transform above the root
    joint), extras (scene) and animation (None, or name, times, per-frame local
    rotations [F, J, 4] / translations [F, J, 3] sampled at the union of key times,
    and the raw channels).
    """
    gltf = gl.GLTF2.load_from_bytes(data)
    blob = gltf.binary_blob()
    node_index = next(i for i, node in enumerate(gltf.nodes) if node.skin is not None and node.mesh is not None)
    skin = gltf.skins[gltf.nodes[node_index].skin]
    primitive = gltf.meshes[gltf.nodes[node_index].mesh].primitives[0]
    attributes = primitive.attributes
    joints = list(skin.joints)
    joint_nodes = [gltf.nodes[j] for j in joints]
    parents = _joint_parents(gltf, joints)
    skeleton = {
        "positions": _accessor_array(gltf, blob, attributes.POSITION),
        "normals": _accessor_array(gltf, blob, attributes.NORMAL),
        "uvs": None if attributes.TEXCOORD_0 is None else _accessor_array(gltf, blob, attributes.TEXCOORD_0),
        "indices": _accessor_array(gltf, blob, primitive.indices).astype(np.int64).reshape(-1, 3),
        "skin_joints": _accessor_array(gltf, blob, attributes.JOINTS_0).astype(np.int64),
        "skin_weights": _accessor_array(gltf, blob, attributes.WEIGHTS_0),
        "joint_names": [node.name for node in joint_nodes],
        "parents": parents,
        "translations": np.array([node.translation or [0.0, 0.0, 0.0] for node in joint_nodes], dtype=np.float64),
        "rotations": np.array([node.rotation or [0.0, 0.0, 0.0, 1.0] for node in joint_nodes], dtype=np.float64),
        "scales": np.array([node.scale or [1.0, 1.0, 1.0] for node in joint_nodes], dtype=np.float64),
        "inverse_bind_matrices": _accessor_array(gltf, blob, skin.inverseBindMatrices)
        .reshape(-1, 4, 4)
        .transpose(0, 2, 1),
        "skeleton_parent_matrix": _ancestors_matrix(gltf, joints[int(np.flatnonzero(parents < 0)[0])]),
        "extras": gltf.scenes[gltf.scene or 0].extras or {},
        "animation": _read_animation(gltf, blob, joints),
    }
    if skeleton["animation"] is not None:
        channels = skeleton["animation"]["channels"]
        times = np.unique(np.concatenate([c["times"] for c in channels])) if channels else np.zeros(1)
        translations, rotations, _ = sample_local_pose(skeleton, times)
        skeleton["animation"].update(times=times, translations=translations, rotations=rotations)
    return skeleton


def sample_local_pose(skeleton: dict, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local joint translations [F, J, 3], rotations [F, J, 4], scales [F, J, 3] at `times`.

    Un-animated properties keep their rest values.
    """
    times = np.asarray(times, dtype=np.float64)
    rest = {"translation": skeleton["translations"], "rotation": skeleton["rotations"], "scale": skeleton["scales"]}
    pose = {path: np.repeat(values[None], len(times), axis=0) for path, values in rest.items()}
    for channel in (skeleton["animation"] or {}).get("channels", []):
        pose[channel["path"]][:, channel["joint"]] = _sample_channel(
            channel["times"], channel["values"], times, channel["path"]
        )
    return pose["translation"], pose["rotation"], pose["scale"]


def _trs_matrices(translation: np.ndarray, rotation: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """[N, 4, 4] matrices T * R * S from [N, 3], [N, 4] xyzw, [N, 3]."""
    x, y, z, w = np.moveaxis(rotation / np.linalg.norm(rotation, axis=-1, keepdims=True), -1, 0)
    matrices = np.zeros(translation.shape[:-1] + (4, 4))
    matrices[..., 0, :3] = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1)
    matrices[..., 1, :3] = np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1)
    matrices[..., 2, :3] = np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)
    matrices[..., :3, :3] *= scale[..., None, :]
    matrices[..., :3, 3] = translation
    matrices[..., 3, 3] = 1.0
    return matrices


def _parents_first(parents: np.ndarray) -> list[int]:
    """Joint indices ordered so every parent precedes its children (any skin order)."""
    depth = np.zeros(len(parents), dtype=int)
    for _ in range(len(parents)):
        depth = np.where(parents >= 0, depth[np.maximum(parents, 0)] + 1, 0)
    return list(np.argsort(depth, kind="stable"))


def forward_kinematics_glb(
    data: bytes, frames: int | np.ndarray | None = None, *, times: np.ndarray | None = None
) -> np.ndarray:
    """World joint head positions [F, J, 3] of the emitted skeleton and animation.

    Pose at keyframe indices `frames`, or sampled at `times` (seconds); neither gives
    every keyframe (the rest pose, F = 1, when there is no animation).
    """
    skeleton = read_glb_skinned(data)
    animation = skeleton["animation"]
    if frames is not None and times is not None:
        raise ValueError("pass frames or times, not both")
    if times is None:
        keys = np.zeros(1) if animation is None else animation["times"]
        times = keys if frames is None else keys[np.atleast_1d(frames)]
    translation, rotation, scale = sample_local_pose(skeleton, np.atleast_1d(times))
    local = _trs_matrices(translation, rotation, scale)
    world = np.empty_like(local)
    for joint in _parents_first(skeleton["parents"]):
        parent = skeleton["parents"][joint]
        above = world[:, parent] if parent >= 0 else skeleton["skeleton_parent_matrix"]
        world[:, joint] = above @ local[:, joint]
    return world[..., :3, 3]
