"""glTF 2.0 binary (GLB) writer for skinned, animated human bodies (`service.gltf.reader` reads them back).

Pure functions: numpy arrays in, GLB bytes out. The JSON structure is built
with pygltflib; the binary chunk is laid out by hand with numpy (see `_BinPacker`).

Layout of what `write_glb` emits:

* scene roots: an identity "Armature" node holding the root joint, and the mesh node.
  The mesh node carries no transform and is a scene root, because glTF ignores the
  transforms of a skinned mesh's node and ancestors (validator warnings otherwise).
* joint nodes: `translation` = rest head position minus the parent's, no rotation, so an
  animation's local rotations are relative to the bind pose (identity = rest).
* inverseBindMatrices: inverse world rest transform of each joint, a pure translation.
* animation: one LINEAR sampler per channel, sharing one input (times) accessor.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pygltflib as gl

from service.geometry import quat

GENERATOR = "semantic-bodies"
# Linear-space base colour of a neutral light-medium skin tone (about sRGB #DEB09A).
SKIN_TONE: tuple[float, float, float, float] = (0.74, 0.44, 0.33, 1.0)
SKIN_ROUGHNESS = 0.6
IMAGE_TYPES = ("image/png", "image/jpeg")  # the image types of core glTF
# Joint rest offsets are written to the JSON rounded to a micrometre: readable numbers,
# and far below any mesh resolution.
_OFFSET_DECIMALS = 6
_WEIGHT_FULL = 255  # WEIGHTS_0 is normalized UNSIGNED_BYTE: rows sum to exactly this

COMPONENT_DTYPES: dict[int, str] = {
    gl.FLOAT: "<f4",
    gl.UNSIGNED_BYTE: "u1",
    gl.UNSIGNED_SHORT: "<u2",
    gl.UNSIGNED_INT: "<u4",
}
TYPE_WIDTHS: dict[str, int] = {gl.SCALAR: 1, gl.VEC2: 2, gl.VEC3: 3, gl.VEC4: 4, gl.MAT4: 16}


@dataclass(frozen=True)
class BaseColorTexture:
    """An image for the material's base colour, as its file's bytes (PNG or JPEG, passed through
    undecoded), the sampler's glTF fields and the colour factor it is multiplied by."""

    data: bytes
    mime: str  # "image/png" or "image/jpeg"
    sampler: dict = field(default_factory=dict)  # magFilter, minFilter, wrapS, wrapT (glTF enums)
    factor: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)


@dataclass
class SkinnedMesh:
    """A triangle mesh bound to a joint hierarchy, in metres, Y up, facing +Z.

    `uvs` follow the glTF convention (origin top-left: v already flipped by the caller); None
    writes no TEXCOORD_0 (a mesh that came without texture coordinates).
    `parents[j] < j`, with exactly one root (-1) at index 0. `skin_weights` rows sum to 1.
    """

    positions: np.ndarray  # [V, 3] float
    normals: np.ndarray  # [V, 3] float, unit
    uvs: np.ndarray | None  # [V, 2] float
    indices: np.ndarray  # [T, 3] int
    joint_names: list[str]  # [J]
    parents: np.ndarray  # [J] int
    joint_positions: np.ndarray  # [J, 3] world rest (bind) position of each joint head
    skin_joints: np.ndarray  # [V, 4] int
    skin_weights: np.ndarray  # [V, 4] float
    base_color: tuple[float, float, float, float] = SKIN_TONE
    name: str = "body"
    texture: BaseColorTexture | None = None  # mapped by `uvs` (which it needs)


@dataclass
class Animation:
    """Per-frame local joint rotations (xyzw, relative to rest) and root translation.

    `root_translation` is absolute, in the root joint's parent space. Joints whose
    `animated` flag is False get no rotation channel and stay at rest.
    """

    times: np.ndarray  # [F] seconds, strictly increasing, >= 0
    rotations: np.ndarray  # [F, J, 4] xyzw
    root_translation: np.ndarray  # [F, 3]
    animated: np.ndarray | None = None  # [J] bool, default all
    name: str = "clip"


# ----------------------------------------------------------------------------- writing


class _BinPacker:
    """Collects accessors, each in its own 4-byte aligned bufferView of one BIN buffer.

    Hand-written because pygltflib has no array-to-accessor helper: its GLB path only
    re-slices a blob the caller already built. Packing here with numpy keeps one copy
    per array, explicit little-endian dtypes, and min/max taken from the stored
    (quantised/float32) values, which is what the validator compares them against.
    """

    def __init__(self) -> None:
        self.views: list[gl.BufferView] = []
        self.accessors: list[gl.Accessor] = []
        self._chunks: list[bytes] = []
        self._length = 0

    def add(
        self,
        array: np.ndarray,
        component_type: int,
        accessor_type: str,
        *,
        target: int | None = None,
        normalized: bool = False,
        bounds: bool = False,
    ) -> int:
        """Append `array` (first axis = element count) and return its accessor index.

        Vertex views (target ARRAY_BUFFER) get an explicit byteStride; index, IBM and
        animation views must have none, and no target unless they hold vertex/index data.
        """
        stored = np.ascontiguousarray(array, dtype=COMPONENT_DTYPES[component_type])
        count = stored.shape[0]
        elements = stored.reshape(count, TYPE_WIDTHS[accessor_type])
        stride = elements.itemsize * elements.shape[1] if target == gl.ARRAY_BUFFER else None
        accessor = gl.Accessor(
            bufferView=self.add_bytes(elements.tobytes(), stride, target),
            componentType=component_type,
            normalized=normalized or None,
            count=count,
            type=accessor_type,
        )
        if bounds:
            accessor.min = elements.min(axis=0).tolist()
            accessor.max = elements.max(axis=0).tolist()
        self.accessors.append(accessor)
        return len(self.accessors) - 1

    def add_bytes(self, data: bytes, stride: int | None = None, target: int | None = None) -> int:
        """Append `data` (an accessor's elements, or an image) as its own 4-byte aligned
        bufferView; return its index."""
        padding = -self._length % 4
        self._chunks += [b"\0" * padding, data]
        self.views.append(gl.BufferView(buffer=0, byteOffset=self._length + padding, byteLength=len(data),
                                        byteStride=stride, target=target))
        self._length += padding + len(data)
        return len(self.views) - 1

    def blob(self) -> bytes:
        """The BIN chunk payload, zero-padded to a multiple of 4 bytes."""
        return b"".join(self._chunks) + b"\0" * (-self._length % 4)


def _unit_rows(vectors: np.ndarray, what: str) -> np.ndarray:
    """Renormalise rows in float64 so the float32 result passes unit-length checks."""
    norms = np.linalg.norm(vectors, axis=-1, keepdims=True)
    if not np.all(norms > 1e-8):
        raise ValueError(f"{what} contains zero-length vectors")
    return vectors / norms


def _merge_duplicate_influences(joints: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Fold weights of a joint listed twice in a row into its first slot.

    glTF forbids a joint appearing twice among a vertex's used influences.
    """
    merged = weights.copy()
    for k in range(1, joints.shape[1]):
        for earlier in range(k):
            same = (joints[:, k] == joints[:, earlier]) & (merged[:, earlier] > 0)
            merged[same, earlier] += merged[same, k]
            merged[same, k] = 0.0
    return merged


def quantize_weights(joints: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quantise skin weights to UNSIGNED_BYTE rows summing exactly to 255.

    Largest-remainder rounding keeps each row's sum exact (the validator checks it),
    influences are sorted by descending weight (engines that read fewer than four
    drop the smallest), and a joint index with zero weight is set to 0 (validator
    ACCESSOR_JOINTS_USED_ZERO_WEIGHT).
    """
    weights = np.clip(np.asarray(weights, dtype=np.float64), 0.0, None)
    weights = _merge_duplicate_influences(joints, weights)
    totals = weights.sum(axis=1, keepdims=True)
    if not np.all(totals > 0):
        raise ValueError("every vertex needs a positive skin weight")
    scaled = weights / totals * _WEIGHT_FULL
    quantized = np.floor(scaled)
    deficit = _WEIGHT_FULL - quantized.sum(axis=1)
    order = np.argsort(-(scaled - quantized), axis=1, kind="stable")
    rank = np.argsort(order, axis=1, kind="stable")
    quantized += rank < deficit[:, None]
    by_weight = np.argsort(-quantized, axis=1, kind="stable")
    quantized = np.take_along_axis(quantized, by_weight, axis=1)
    joints = np.take_along_axis(np.asarray(joints), by_weight, axis=1)
    joints = np.where(quantized > 0, joints, 0)
    return joints, quantized.astype(np.uint8)


def _check_mesh(mesh: SkinnedMesh) -> None:
    """Reject inputs that would produce an invalid or ambiguous file."""
    count = len(mesh.positions)
    shapes = {
        "positions": (mesh.positions, (count, 3)),
        "normals": (mesh.normals, (count, 3)),
        **({} if mesh.uvs is None else {"uvs": (mesh.uvs, (count, 2))}),
        "skin_joints": (mesh.skin_joints, (count, 4)),
        "skin_weights": (mesh.skin_weights, (count, 4)),
        "joint_positions": (mesh.joint_positions, (len(mesh.joint_names), 3)),
        "parents": (mesh.parents, (len(mesh.joint_names),)),
    }
    for name, (array, shape) in shapes.items():
        if np.shape(array) != shape:
            raise ValueError(f"{name} has shape {np.shape(array)}, expected {shape}")
    for name in ("positions", "normals", "uvs", "joint_positions", "skin_weights"):
        if getattr(mesh, name) is not None and not np.all(np.isfinite(getattr(mesh, name))):
            raise ValueError(f"{name} contains non-finite values")
    if mesh.texture is not None and (mesh.uvs is None or mesh.texture.mime not in IMAGE_TYPES):
        raise ValueError(f"a texture needs uvs and one of {IMAGE_TYPES}")
    indices = np.asarray(mesh.indices)
    if indices.ndim != 2 or indices.shape[1] != 3 or indices.min() < 0 or indices.max() >= count:
        raise ValueError("indices must be [T, 3] vertex indices")
    parents = np.asarray(mesh.parents)
    if parents[0] != -1 or np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, len(parents))):
        raise ValueError("parents must have a single root at 0 and parent index < child index")
    if np.asarray(mesh.skin_joints).min() < 0 or np.asarray(mesh.skin_joints).max() >= len(parents):
        raise ValueError("skin_joints reference a joint that does not exist")


def _check_animation(animation: Animation, joint_count: int) -> None:
    """Reject clips the validator would flag (negative / non-increasing times, bad shapes)."""
    times = np.asarray(animation.times)
    frames = len(times)
    if times.ndim != 1 or frames == 0:
        raise ValueError("times must be a non-empty 1-D array")
    if times[0] < 0 or np.any(np.diff(times.astype(np.float32)) <= 0):
        raise ValueError("times must be >= 0 and strictly increasing (in float32)")
    if np.shape(animation.rotations) != (frames, joint_count, 4):
        raise ValueError(f"rotations must be [{frames}, {joint_count}, 4]")
    if np.shape(animation.root_translation) != (frames, 3):
        raise ValueError(f"root_translation must be [{frames}, 3]")
    if animation.animated is not None and np.shape(animation.animated) != (joint_count,):
        raise ValueError(f"animated must be [{joint_count}] bools")
    if not (np.all(np.isfinite(animation.rotations)) and np.all(np.isfinite(animation.root_translation))):
        raise ValueError("animation contains non-finite values")


def rest_offsets(joint_positions: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Joint node translations: head minus parent head (root: its world position)."""
    positions = np.asarray(joint_positions, dtype=np.float64)
    offsets = positions - positions[np.maximum(parents, 0)]
    roots = parents < 0
    offsets[roots] = positions[roots]
    return np.round(offsets, _OFFSET_DECIMALS)


def inverse_bind_matrices(offsets: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Column-major [J, 16] inverses of the world rest transforms (pure translations).

    World positions are re-accumulated from the written (rounded) offsets so that
    rest pose skinning is the identity for what a viewer actually computes.
    """
    world = np.zeros_like(offsets)
    for joint, parent in enumerate(parents):
        world[joint] = offsets[joint] + (world[parent] if parent >= 0 else 0.0)
    matrices = np.tile(np.eye(4), (len(offsets), 1, 1))
    matrices[:, :3, 3] = -world
    return matrices.transpose(0, 2, 1).reshape(-1, 16)


def _continuous_quaternions(rotations: np.ndarray) -> np.ndarray:
    """Unit quaternions with each frame on the same hemisphere as the previous one.

    q and -q are the same rotation, but LINEAR interpolation between opposite signs
    takes the long way round in players that do not correct for it.
    """
    return quat.make_continuous(_unit_rows(np.asarray(rotations, dtype=np.float64), "rotations"))


def json_extras(extras: dict | None) -> dict:
    """Extras as plain JSON values (numpy scalars/arrays converted).

    pygltflib's serializer drops None values and empty containers, also inside extras.
    """

    def plain(value: Any) -> Any:
        if isinstance(value, (np.ndarray, np.generic)):
            return value.tolist()
        raise TypeError(f"extras value of type {type(value).__name__} is not JSON serializable")

    return json.loads(json.dumps(extras or {}, default=plain))


def _add_mesh(packer: _BinPacker, mesh: SkinnedMesh, material: int) -> gl.Mesh:
    """Vertex and index accessors for the body's single triangle primitive."""
    vertex_count = len(mesh.positions)
    joints, weights = quantize_weights(np.asarray(mesh.skin_joints), mesh.skin_weights)
    joint_type = gl.UNSIGNED_BYTE if len(mesh.joint_names) <= 256 else gl.UNSIGNED_SHORT
    # 65535 is the primitive-restart value, so UNSIGNED_SHORT indices need V <= 65535.
    index_type = gl.UNSIGNED_SHORT if vertex_count <= 65535 else gl.UNSIGNED_INT
    vertex = gl.ARRAY_BUFFER
    attributes = gl.Attributes(
        POSITION=packer.add(mesh.positions, gl.FLOAT, gl.VEC3, target=vertex, bounds=True),
        NORMAL=packer.add(_unit_rows(np.asarray(mesh.normals, np.float64), "normals"), gl.FLOAT, gl.VEC3, target=vertex),
        TEXCOORD_0=None if mesh.uvs is None else _add_uvs(packer, mesh.uvs),
        JOINTS_0=packer.add(joints, joint_type, gl.VEC4, target=vertex),
        WEIGHTS_0=packer.add(weights, gl.UNSIGNED_BYTE, gl.VEC4, target=vertex, normalized=True),
    )
    indices = packer.add(np.asarray(mesh.indices).reshape(-1), index_type, gl.SCALAR, target=gl.ELEMENT_ARRAY_BUFFER)
    primitive = gl.Primitive(attributes=attributes, indices=indices, material=material, mode=gl.TRIANGLES)
    return gl.Mesh(name=mesh.name, primitives=[primitive])


def _add_uvs(packer: _BinPacker, uvs: np.ndarray) -> int:
    """TEXCOORD_0 as normalized unsigned shorts when every coordinate lies in [0, 1] (core glTF,
    which every loader reads: half the bytes of float32, 58 kB or 8 % of a body GLB; a step of
    1/65535, a sixteenth of a texel of a 4096-pixel texture), else float32."""
    uvs = np.asarray(uvs, dtype=np.float64)
    if uvs.size and uvs.min() >= 0.0 and uvs.max() <= 1.0:
        return packer.add(np.rint(uvs * 65535.0), gl.UNSIGNED_SHORT, gl.VEC2, target=gl.ARRAY_BUFFER, normalized=True)
    return packer.add(uvs, gl.FLOAT, gl.VEC2, target=gl.ARRAY_BUFFER)


def _joint_nodes(mesh: SkinnedMesh, offsets: np.ndarray) -> list[gl.Node]:
    """One node per joint, children listed in joint order."""
    nodes = [gl.Node(name=name, translation=offset.tolist()) for name, offset in zip(mesh.joint_names, offsets)]
    for joint, parent in enumerate(np.asarray(mesh.parents)):
        if parent >= 0:
            nodes[parent].children.append(joint)
    return nodes


def _add_animation(packer: _BinPacker, animation: Animation, joint_nodes: list[int]) -> gl.Animation:
    """LINEAR channels: root translation, then a rotation per animated joint."""
    times = packer.add(animation.times, gl.FLOAT, gl.SCALAR, bounds=True)
    rotations = _continuous_quaternions(animation.rotations)
    animated = np.ones(len(joint_nodes), bool) if animation.animated is None else np.asarray(animation.animated, bool)
    outputs = [(joint_nodes[0], gl.TRANSLATION, packer.add(animation.root_translation, gl.FLOAT, gl.VEC3))]
    outputs += [
        (joint_nodes[j], gl.ROTATION, packer.add(rotations[:, j], gl.FLOAT, gl.VEC4)) for j in np.flatnonzero(animated)
    ]
    samplers = [gl.AnimationSampler(input=times, output=output, interpolation=gl.ANIM_LINEAR) for _, _, output in outputs]
    channels = [
        gl.AnimationChannel(sampler=i, target=gl.AnimationChannelTarget(node=node, path=path))
        for i, (node, path, _) in enumerate(outputs)
    ]
    return gl.Animation(name=animation.name, samplers=samplers, channels=channels)


def _add_texture(packer: _BinPacker, texture: BaseColorTexture | None,
                 material: gl.Material) -> tuple[list[gl.Image], list[gl.Sampler], list[gl.Texture]]:
    """The base colour image in the BIN chunk, and the material pointed at it (with its factor)."""
    if texture is None:
        return [], [], []
    image = gl.Image(bufferView=packer.add_bytes(texture.data), mimeType=texture.mime)
    material.pbrMetallicRoughness.baseColorTexture = gl.TextureInfo(index=0)
    material.pbrMetallicRoughness.baseColorFactor = [float(c) for c in texture.factor]
    return [image], [gl.Sampler(**texture.sampler)], [gl.Texture(sampler=0, source=0)]


def write_glb(mesh: SkinnedMesh, animation: Animation | None = None, extras: dict | None = None) -> bytes:
    """Encode a skinned body (and optionally one animation clip) as GLB bytes.

    Deterministic: the same inputs give byte-identical output. `extras` (e.g.
    achieved measurements) are stored as the scene's extras.
    """
    _check_mesh(mesh)
    parents = np.asarray(mesh.parents)
    if animation is not None:
        _check_animation(animation, len(parents))
    offsets = rest_offsets(mesh.joint_positions, parents)
    packer = _BinPacker()
    body = _add_mesh(packer, mesh, material=0)
    ibm = packer.add(inverse_bind_matrices(offsets, parents), gl.FLOAT, gl.MAT4)

    # Node order: joints 0..J-1, then the armature, then the mesh node.
    joint_nodes = list(range(len(parents)))
    armature, body_node = len(parents), len(parents) + 1
    nodes = _joint_nodes(mesh, offsets)
    nodes.append(gl.Node(name="Armature", children=[joint_nodes[0]]))
    nodes.append(gl.Node(name=mesh.name, mesh=0, skin=0))
    animations = [] if animation is None else [_add_animation(packer, animation, joint_nodes)]

    material = gl.Material(
        name="skin",
        pbrMetallicRoughness=gl.PbrMetallicRoughness(
            baseColorFactor=[float(c) for c in mesh.base_color], metallicFactor=0.0, roughnessFactor=SKIN_ROUGHNESS
        ),
    )
    images, samplers, textures = _add_texture(packer, mesh.texture, material)
    blob = packer.blob()
    gltf = gl.GLTF2(
        asset=gl.Asset(version="2.0", generator=GENERATOR),
        scene=0,
        scenes=[gl.Scene(name=mesh.name, nodes=[armature, body_node], extras=json_extras(extras))],
        nodes=nodes,
        meshes=[body],
        skins=[gl.Skin(name="skin", joints=joint_nodes, skeleton=joint_nodes[0], inverseBindMatrices=ibm)],
        materials=[material],
        animations=animations,
        images=images,
        samplers=samplers,
        textures=textures,
        accessors=packer.accessors,
        bufferViews=packer.views,
        buffers=[gl.Buffer(byteLength=len(blob))],
    )
    gltf.set_binary_blob(blob)
    return b"".join(gltf.save_to_bytes())
