"""GLB writer: validator-clean, loadable, deterministic, and its animation FK is right."""

from __future__ import annotations

import io
import struct
from dataclasses import replace

import numpy as np
import pygltflib as gl
import pytest
import trimesh
from gltf_validator import assert_valid
from scipy.spatial.transform import Rotation, Slerp

from service.datasets.encode import png
from service.gltf import (Animation, BaseColorTexture, SkinnedMesh, base_color_texture, forward_kinematics_glb,
                          quantize_weights, read_glb_skinned, write_glb)

# A small rig: a spine chain up a 1 m tube plus a side branch off the chest.
NAMES = ["root", "spine", "chest", "head", "arm"]
PARENTS = np.array([-1, 0, 1, 2, 2])
JOINTS = np.array([[0.0, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.6, 0.0], [0.0, 0.9, 0.0], [0.1, 0.6, 0.0]])


def tube_mesh(
    rings: int,
    segments: int,
    parents: np.ndarray,
    joint_positions: np.ndarray,
    height: float = 1.0,
    names: list[str] | None = None,
) -> SkinnedMesh:
    """Open cylinder (seam column duplicated for UVs) skinned to its 4 nearest joints."""
    angle = np.linspace(0.0, 2 * np.pi, segments + 1)
    y = np.linspace(0.0, height, rings + 1)
    a, yy = np.meshgrid(angle, y)
    radial = np.stack([np.sin(a), np.zeros_like(a), np.cos(a)], -1).reshape(-1, 3)
    positions = (radial * 0.12 + np.stack([np.zeros_like(yy), yy, np.zeros_like(yy)], -1).reshape(-1, 3)).astype(
        np.float32
    )
    uvs = np.stack([a / (2 * np.pi), 1.0 - yy / height], -1).reshape(-1, 2).astype(np.float32)
    grid = np.arange((rings + 1) * (segments + 1)).reshape(rings + 1, segments + 1)
    quads = np.stack([grid[:-1, :-1], grid[:-1, 1:], grid[1:, 1:], grid[1:, :-1]], -1).reshape(-1, 4)
    indices = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]).astype(np.uint32)  # CCW outside
    distance = np.linalg.norm(positions[:, None] - joint_positions[None], axis=-1)
    nearest = np.argsort(distance, axis=1, kind="stable")[:, :4]
    near = np.take_along_axis(distance, nearest, axis=1)
    weights = np.exp(-(near - near[:, :1]) / 0.05)
    weights[:10] = [1.0, 0.0, 0.0, 0.0]  # one-hot rows whose unused slots name real joints
    return SkinnedMesh(
        positions=positions,
        normals=radial.astype(np.float32),
        uvs=uvs,
        indices=indices,
        joint_names=names or [f"j{i}" for i in range(len(parents))],
        parents=parents,
        joint_positions=joint_positions,
        skin_joints=nearest,
        skin_weights=weights / weights.sum(axis=1, keepdims=True),
    )


def chain(joint_count: int, height: float) -> tuple[np.ndarray, np.ndarray]:
    """Parents and rest positions of a straight vertical joint chain."""
    positions = np.zeros((joint_count, 3))
    positions[:, 1] = np.linspace(0.0, height, joint_count, endpoint=False)
    return np.arange(joint_count) - 1, positions


def swing(joint_count: int, frames: int, fps: float = 24.0, animated: np.ndarray | None = None) -> Animation:
    """Each joint rotates about its own fixed axis with a sinusoidal angle; the root walks."""
    times = np.arange(frames) / fps
    axes = np.stack([np.cos(np.arange(joint_count)), np.ones(joint_count), np.sin(np.arange(joint_count))], -1)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = 0.8 * np.sin(2 * np.pi * times[:, None] + np.arange(joint_count)[None])
    rotations = Rotation.from_rotvec((angles[..., None] * axes[None]).reshape(-1, 3)).as_quat()
    root = np.stack([0.05 * np.sin(4 * np.pi * times), 0.9 + 0.02 * np.cos(4 * np.pi * times), 0.4 * times], -1)
    return Animation(times, rotations.reshape(frames, joint_count, 4), root, animated)


def reference_fk(mesh: SkinnedMesh, rotations: np.ndarray, root: np.ndarray, animated: np.ndarray) -> np.ndarray:
    """World joint heads [F, J, 3] straight from the writer's inputs (scipy rotations)."""
    frames, joints = rotations.shape[:2]
    local = Rotation.from_quat(rotations.reshape(-1, 4)).as_matrix().reshape(frames, joints, 3, 3)
    local[:, ~animated] = np.eye(3)
    world_r = np.zeros_like(local)
    world_p = np.zeros((frames, joints, 3))
    for j, p in enumerate(mesh.parents):
        if p < 0:
            world_r[:, j], world_p[:, j] = local[:, j], root
        else:
            offset = mesh.joint_positions[j] - mesh.joint_positions[p]
            world_r[:, j] = world_r[:, p] @ local[:, j]
            world_p[:, j] = world_p[:, p] + world_r[:, p] @ offset
    return world_p


def gltf_json(glb: bytes) -> gl.GLTF2:
    """The GLB's structure as pygltflib loads it."""
    return gl.GLTF2.load_from_bytes(glb)


@pytest.fixture(scope="module")
def mesh() -> SkinnedMesh:
    return tube_mesh(40, 48, PARENTS, JOINTS, names=NAMES)


@pytest.fixture(scope="module")
def clip() -> Animation:
    return swing(len(NAMES), 30)


def test_static_body_is_valid(mesh: SkinnedMesh) -> None:
    report = assert_valid(write_glb(mesh))
    assert report["info"]["hasSkins"] and report["info"]["totalTriangleCount"] == len(mesh.indices)


def test_animated_body_is_valid(mesh: SkinnedMesh, clip: Animation) -> None:
    report = assert_valid(write_glb(mesh, clip, extras={"height_m": np.float32(1.75)}))
    assert report["info"]["animationCount"] == 1


def test_partial_animation_and_single_frame_are_valid(mesh: SkinnedMesh) -> None:
    animated = np.array([True, True, False, True, False])
    assert_valid(write_glb(mesh, swing(len(NAMES), 12, animated=animated)))
    assert_valid(write_glb(mesh, swing(len(NAMES), 1)))


def test_loads_in_trimesh_and_pygltflib(mesh: SkinnedMesh, clip: Animation) -> None:
    glb = write_glb(mesh, clip)
    scene = trimesh.load(io.BytesIO(glb), file_type="glb")
    (geometry,) = scene.geometry.values()
    assert len(geometry.faces) == len(mesh.indices)
    np.testing.assert_allclose(geometry.bounds, [mesh.positions.min(0), mesh.positions.max(0)], atol=1e-6)
    gltf = gltf_json(glb)
    assert gltf.asset.generator == "semantic-bodies"
    assert [gltf.nodes[j].name for j in gltf.skins[0].joints] == NAMES


def test_deterministic(mesh: SkinnedMesh, clip: Animation) -> None:
    extras = {"measurements": {"height": 1.75, "waist": 0.81}}
    assert write_glb(mesh, clip, extras) == write_glb(mesh, clip, dict(extras))


def test_accessor_component_types(mesh: SkinnedMesh) -> None:
    gltf = gltf_json(write_glb(mesh))
    primitive = gltf.meshes[0].primitives[0]
    joints, weights = gltf.accessors[primitive.attributes.JOINTS_0], gltf.accessors[primitive.attributes.WEIGHTS_0]
    assert (joints.componentType, joints.normalized) == (gl.UNSIGNED_BYTE, False)
    assert (weights.componentType, weights.normalized) == (gl.UNSIGNED_BYTE, True)
    assert gltf.accessors[primitive.indices].componentType == gl.UNSIGNED_SHORT
    ibm_view = gltf.bufferViews[gltf.accessors[gltf.skins[0].inverseBindMatrices].bufferView]
    assert ibm_view.target is None and ibm_view.byteStride is None


def test_uvs_in_the_unit_square_are_normalized_shorts(mesh: SkinnedMesh) -> None:
    glb = write_glb(mesh)
    gltf = gltf_json(glb)
    uvs = gltf.accessors[gltf.meshes[0].primitives[0].attributes.TEXCOORD_0]
    assert (uvs.componentType, uvs.normalized) == (gl.UNSIGNED_SHORT, True)
    assert gltf.bufferViews[uvs.bufferView].byteStride == 4
    read = read_glb_skinned(glb)["uvs"]
    assert np.abs(read - mesh.uvs).max() <= 0.5 / 65535 + 1e-9
    assert read.min() == 0.0 and read.max() == 1.0  # the tube's seam and rim land exactly


def test_uvs_outside_the_unit_square_stay_float(mesh: SkinnedMesh) -> None:
    tiled = replace(mesh, uvs=mesh.uvs * 2.0 - 0.25)  # tiling textures use coordinates outside [0, 1]
    glb = write_glb(tiled)
    assert_valid(glb)
    gltf = gltf_json(glb)
    assert gltf.accessors[gltf.meshes[0].primitives[0].attributes.TEXCOORD_0].componentType == gl.FLOAT
    np.testing.assert_array_equal(read_glb_skinned(glb)["uvs"], tiled.uvs)


def test_mesh_without_uvs_has_no_texcoord(mesh: SkinnedMesh, clip: Animation) -> None:
    glb = write_glb(replace(mesh, uvs=None), clip)
    assert_valid(glb)
    assert gltf_json(glb).meshes[0].primitives[0].attributes.TEXCOORD_0 is None
    assert read_glb_skinned(glb)["uvs"] is None
    assert len(write_glb(mesh, clip)) - len(glb) >= 4 * len(mesh.positions)  # the data, and its accessor


def _checker_png() -> bytes:
    squares = (np.add.outer(np.arange(64) // 8, np.arange(64) // 8) % 2 * 200 + 30).astype(np.uint8)
    return png(np.stack([squares, squares // 2, 255 - squares], axis=-1))


def test_base_color_texture_is_embedded_and_read_back(mesh: SkinnedMesh, clip: Animation) -> None:
    sampler = {"magFilter": 9729, "wrapS": 33071, "wrapT": 10497}
    texture = BaseColorTexture(_checker_png(), "image/png", sampler, (1.0, 0.9, 0.8, 1.0))
    glb = write_glb(replace(mesh, texture=texture), clip)
    report = assert_valid(glb)  # the validator decodes the image and checks its type
    image = next(r for r in report["info"]["resources"] if r["pointer"] == "/images/0")
    assert image["mimeType"] == "image/png" and (image["image"]["width"], image["image"]["height"]) == (64, 64)
    gltf = gltf_json(glb)
    assert gltf.materials[0].pbrMetallicRoughness.baseColorTexture.index == 0
    assert base_color_texture(glb) == texture  # bytes, type, sampler and factor, as given
    assert base_color_texture(write_glb(mesh)) is None
    transformed = gltf_json(glb)  # a texture transform (an extension) would be lost: the image is not taken
    transformed.materials[0].pbrMetallicRoughness.baseColorTexture.extensions = {"KHR_texture_transform": {"scale": [2, 2]}}
    transformed.extensionsUsed = ["KHR_texture_transform"]
    assert base_color_texture(b"".join(transformed.save_to_bytes())) is None
    with pytest.raises(ValueError, match="a texture needs uvs"):
        write_glb(replace(mesh, uvs=None, texture=texture))


def test_many_joints_use_unsigned_short_joints() -> None:
    parents, positions = chain(300, 1.0)
    glb = write_glb(tube_mesh(20, 16, parents, positions))
    assert_valid(glb)
    gltf = gltf_json(glb)
    assert gltf.accessors[gltf.meshes[0].primitives[0].attributes.JOINTS_0].componentType == gl.UNSIGNED_SHORT


def test_many_vertices_use_unsigned_int_indices() -> None:
    parents, positions = chain(4, 1.0)
    big = tube_mesh(280, 249, parents, positions)  # 281 * 250 = 70,250 vertices
    glb = write_glb(big)
    gltf = gltf_json(glb)
    assert gltf.accessors[gltf.meshes[0].primitives[0].indices].componentType == gl.UNSIGNED_INT
    np.testing.assert_array_equal(read_glb_skinned(glb)["indices"], big.indices)


def test_weights_quantised_rows_sum_exactly(mesh: SkinnedMesh) -> None:
    skeleton = read_glb_skinned(write_glb(mesh))
    raw = np.rint(skeleton["skin_weights"] * 255)
    assert np.all(raw.sum(axis=1) == 255)
    assert np.all(skeleton["skin_joints"][raw == 0] == 0)
    assert np.all(np.diff(raw, axis=1) <= 0)  # heaviest influence first
    np.testing.assert_allclose(
        np.sort(skeleton["skin_weights"], axis=1), np.sort(mesh.skin_weights, axis=1), atol=1.0 / 255
    )


def test_quantize_weights_merges_duplicates_and_zeroes_unused() -> None:
    joints = np.array([[3, 3, 1, 2], [0, 1, 2, 3], [4, 2, 1, 0]])
    weights = np.array([[0.25, 0.25, 0.5, 0.0], [1 / 3, 1 / 3, 1 / 3, 0.0], [0.999, 0.001, 0.0, 0.0]])
    out_joints, out_weights = quantize_weights(joints, weights)
    np.testing.assert_array_equal(out_weights.sum(axis=1), [255, 255, 255])
    np.testing.assert_array_equal(out_joints[0], [3, 1, 0, 0])  # tie keeps slot order
    np.testing.assert_array_equal(out_weights[0], [128, 127, 0, 0])
    np.testing.assert_array_equal(out_weights[1], [85, 85, 85, 0])
    np.testing.assert_array_equal(out_joints[2], [4, 0, 0, 0])


def test_reader_round_trip(mesh: SkinnedMesh) -> None:
    skeleton = read_glb_skinned(write_glb(mesh, extras={"height_m": 1.75}))
    np.testing.assert_array_equal(skeleton["positions"], mesh.positions)
    np.testing.assert_array_equal(skeleton["indices"], mesh.indices)
    np.testing.assert_array_equal(skeleton["parents"], PARENTS)
    assert skeleton["joint_names"] == NAMES and skeleton["extras"] == {"height_m": 1.75}
    assert skeleton["animation"] is None
    np.testing.assert_allclose(skeleton["rotations"], np.tile([0.0, 0.0, 0.0, 1.0], (len(NAMES), 1)))


def test_inverse_bind_matrices_undo_rest_pose(mesh: SkinnedMesh) -> None:
    glb = write_glb(mesh)
    rest = forward_kinematics_glb(glb)[0]
    np.testing.assert_allclose(rest, JOINTS, atol=2e-6)
    ibm = read_glb_skinned(glb)["inverse_bind_matrices"]
    np.testing.assert_allclose(ibm[:, :3, :3], np.tile(np.eye(3), (len(NAMES), 1, 1)))
    np.testing.assert_allclose(ibm[:, :3, 3], -rest, atol=1e-6)


@pytest.mark.parametrize("animated", [None, np.array([True, False, True, True, False])])
def test_forward_kinematics_matches_inputs(mesh: SkinnedMesh, animated: np.ndarray | None) -> None:
    clip = swing(len(NAMES), 30, animated=animated)
    glb = write_glb(mesh, clip)
    mask = np.ones(len(NAMES), bool) if animated is None else animated
    expected = reference_fk(mesh, clip.rotations, clip.root_translation, mask)
    np.testing.assert_allclose(forward_kinematics_glb(glb), expected, atol=1e-5)
    np.testing.assert_allclose(forward_kinematics_glb(glb, [3, 7]), expected[[3, 7]], atol=1e-5)
    channels = read_glb_skinned(glb)["animation"]["channels"]
    assert sorted(c["joint"] for c in channels if c["path"] == "rotation") == list(np.flatnonzero(mask))


def test_forward_kinematics_between_keys(mesh: SkinnedMesh, clip: Animation) -> None:
    glb = write_glb(mesh, clip)
    between = (clip.times[:-1] + clip.times[1:]) / 2
    rotations = np.stack(
        [Slerp(clip.times, Rotation.from_quat(clip.rotations[:, j]))(between).as_quat() for j in range(len(NAMES))], 1
    )
    root = np.stack([np.interp(between, clip.times, clip.root_translation[:, k]) for k in range(3)], -1)
    expected = reference_fk(mesh, rotations, root, np.ones(len(NAMES), bool))
    np.testing.assert_allclose(forward_kinematics_glb(glb, times=between), expected, atol=1e-5)


def test_full_size_body_fits_budget() -> None:
    """14,517 vertices / 26,756 triangles / 53 joints with a 4 s, 30 fps clip < 1.5 MB."""
    parents, positions = chain(53, 1.7)
    body = tube_mesh(113, 127, parents, positions, height=1.7)  # 114 * 128 vertices, trimmed below
    body.positions, body.normals, body.uvs = body.positions[:14517], body.normals[:14517], body.uvs[:14517]
    body.skin_joints, body.skin_weights = body.skin_joints[:14517], body.skin_weights[:14517]
    body.indices = body.indices[np.all(body.indices < 14517, axis=1)][:26756]
    assert len(body.indices) == 26756
    glb = write_glb(body, swing(53, 120, fps=30.0))
    assert_valid(glb)
    assert len(glb) < 1_500_000
    assert struct.unpack("<I", glb[8:12])[0] == len(glb)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"parents": np.array([-1, 0, 1, 4, 2])}, "parent index < child"),
        ({"skin_weights": np.zeros((1, 4))}, "shape"),
        ({"indices": np.array([[0, 1, 10**7]])}, "indices"),
    ],
)
def test_rejects_bad_input(mesh: SkinnedMesh, change: dict, message: str) -> None:
    bad = SkinnedMesh(**{**mesh.__dict__, **change})
    with pytest.raises(ValueError, match=message):
        write_glb(bad)


def test_rejects_non_increasing_times(mesh: SkinnedMesh, clip: Animation) -> None:
    with pytest.raises(ValueError, match="strictly increasing"):
        write_glb(mesh, Animation(clip.times[::-1].copy(), clip.rotations, clip.root_translation))
