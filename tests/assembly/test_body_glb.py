"""Body GLB for every rig on the base mesh and on strongly deformed bodies: valid, loadable,
skeleton fitted to the body, rest pose skinning reproduces the input exactly, deterministic."""

from __future__ import annotations

import io

import numpy as np
import pygltflib as gl
import pytest
import trimesh
from gltf_validator import assert_valid
from scipy.spatial.transform import Rotation

from service.body.assets import BODY_VERTEX_COUNT
from service.assembly.body_glb import body_glb, body_mesh, vertex_normals
from service.body.template import load_template
from service.gltf import Animation, forward_kinematics_glb, read_glb_skinned
from service.rig import RIG_NAMES, load_rig

SPLIT_VERTICES = 14517
MAX_BYTES = 1_500_000


def standing(vertices: np.ndarray) -> np.ndarray:
    return vertices - np.array([0.0, vertices[:BODY_VERTEX_COUNT, 1].min(), 0.0])


def deformed(base: np.ndarray, height: float, width: float, seed: int) -> np.ndarray:
    """Base scaled in height and width about the floor plus a large smooth random warp (~4 cm)."""
    rng = np.random.default_rng(seed)
    body = base * [width, height, width]
    warp = np.zeros_like(body)
    for _ in range(6):
        k = rng.normal(0.0, 4.0, 3)  # wavelengths around 1.5 m
        warp += rng.normal(0.0, 0.02, 3) * np.sin(body @ k + rng.uniform(0, 2 * np.pi))[:, None]
    return standing(body + warp)


@pytest.fixture(scope="module")
def bodies() -> dict[str, np.ndarray]:
    base = standing(load_template().base_vertices)
    return {"base": base, "tall": deformed(base, 1.2, 0.9, 1), "short": deformed(base, 0.8, 1.15, 2)}


def floor_point(vertices: np.ndarray) -> np.ndarray:
    groups = load_template().joint_groups
    ankles = np.concatenate([groups["joint-l-ankle"], groups["joint-r-ankle"]])
    return vertices[ankles].mean(axis=0) * [1.0, 0.0, 1.0]


def world_rest_matrices(skeleton: dict) -> np.ndarray:
    """[J, 4, 4] world rest transforms from the file's local TRS (parents precede children)."""
    local = np.tile(np.eye(4), (len(skeleton["parents"]), 1, 1))
    local[:, :3, :3] = Rotation.from_quat(skeleton["rotations"]).as_matrix() * skeleton["scales"][:, None, :]
    local[:, :3, 3] = skeleton["translations"]
    world = np.empty_like(local)
    for j, parent in enumerate(skeleton["parents"]):
        world[j] = (skeleton["skeleton_parent_matrix"] if parent < 0 else world[parent]) @ local[j]
    return world


def rest_skinned(skeleton: dict) -> np.ndarray:
    """Linear blend skinning of the file's positions with its rest pose and IBMs."""
    skin = world_rest_matrices(skeleton) @ skeleton["inverse_bind_matrices"]  # [J, 4, 4]
    blend = np.einsum("vk,vkab->vab", skeleton["skin_weights"], skin[skeleton["skin_joints"]])
    points = np.concatenate([skeleton["positions"], np.ones((len(skeleton["positions"]), 1))], axis=1)
    return np.einsum("vab,vb->va", blend, points)[:, :3]


@pytest.mark.parametrize("body_name", ["base", "tall", "short"])
@pytest.mark.parametrize("rig_name", RIG_NAMES)
def test_body_glb(rig_name, body_name, bodies):
    vertices = bodies[body_name]
    rig = load_rig(rig_name)
    glb = body_glb(vertices, rig_name, extras={"body": body_name})
    assert glb == body_glb(vertices, rig_name, extras={"body": body_name})  # deterministic bytes
    assert len(glb) < MAX_BYTES
    assert_valid(glb)

    scene = trimesh.load(io.BytesIO(glb), file_type="glb")
    (mesh,) = scene.geometry.values()
    assert len(mesh.vertices) == SPLIT_VERTICES and len(mesh.faces) == len(load_template().split_triangles)
    gltf = gl.GLTF2.load_from_bytes(glb)
    assert gltf.accessors[gltf.meshes[0].primitives[0].attributes.POSITION].count == SPLIT_VERTICES
    assert gltf.scenes[0].extras == {"body": body_name}

    skeleton = read_glb_skinned(glb)
    split = load_template().split_vertex
    expected_positions = vertices[split]
    assert skeleton["joint_names"] == list(rig.bones)
    assert np.array_equal(skeleton["parents"], rig.parents)
    np.testing.assert_allclose(skeleton["positions"], expected_positions, atol=1e-6)
    np.testing.assert_allclose(skeleton["skin_weights"].sum(axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(skeleton["uvs"], load_template().split_uv, atol=0.5 / 65535 + 1e-9)  # normalized uint16
    assert np.abs(rest_skinned(skeleton) - vertices[split]).max() < 1e-5

    joints = forward_kinematics_glb(glb)[0]
    np.testing.assert_allclose(joints, rig.heads(vertices), atol=1e-5)
    np.testing.assert_allclose(joints[0], floor_point(vertices), atol=1e-5)  # root on the floor between the feet
    assert joints[1:, 1].min() > 0.0  # every other joint stands above the floor root


@pytest.mark.parametrize("rig_name", RIG_NAMES)
def test_joints_follow_the_body(rig_name, bodies):
    """Scaling the body by 1.1 about the floor origin scales every joint by 1.1."""
    body = bodies["tall"]
    small = forward_kinematics_glb(body_glb(body, rig_name))[0]
    large = forward_kinematics_glb(body_glb(body * 1.1, rig_name))[0]
    np.testing.assert_allclose(large, small * 1.1, atol=1e-5)


def test_normals_smooth_across_seams(bodies):
    """Split copies of one vertex share its normal (no visible seams); normals point outward."""
    template = load_template()
    mesh = body_mesh(bodies["short"], "cmu_mb")
    body = bodies["short"][:BODY_VERTEX_COUNT]
    normals = vertex_normals(body, template.quads)
    np.testing.assert_allclose(mesh.normals, normals[template.split_vertex], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=1e-6)
    by_triangles = vertex_normals(body, template.triangles)[template.split_vertex]
    agreement = np.sum(mesh.normals * by_triangles, axis=1)  # quad and triangle vector areas agree,
    assert np.median(agreement) > 0.999 and np.percentile(agreement, 1) > 0.9  # but on non-planar quads
    corners = body[template.triangles]
    face = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    # Outward: the divergence theorem gives 3 x volume > 0 for outward normals (~55 l body).
    areas = np.zeros(len(body))
    np.add.at(areas, template.triangles.ravel(), np.repeat(np.linalg.norm(face, axis=1) / 6, 3))
    assert np.sum(areas * np.sum(normals * body, axis=1)) / 3 > 0.03
    # Smooth normals agree with the faces around them.
    agree = np.einsum("tkc,tc->tk", normals[template.triangles], face) > 0
    assert agree.mean() > 0.99


def test_body_glb_with_animation(bodies):
    rig = load_rig("game_engine")
    frames = 5
    rotations = np.tile([0.0, 0.0, 0.0, 1.0], (frames, rig.joint_count, 1))
    rotations[:, rig.index("lowerarm_l")] = Rotation.from_euler("x", np.linspace(0, 1, frames)[:, None]).as_quat()
    root = np.zeros((frames, 3))
    root[:, 2] = np.linspace(0, 0.5, frames)
    glb = body_glb(bodies["base"], animation=Animation(np.arange(frames) / 24.0, rotations, root))
    assert_valid(glb)
    joints = forward_kinematics_glb(glb)
    np.testing.assert_allclose(joints[-1, 0], [0.0, 0.0, 0.5], atol=1e-6)


def test_rejects_bad_input(bodies):
    with pytest.raises(ValueError, match="19158"):
        body_glb(bodies["base"][:BODY_VERTEX_COUNT])
    bad = bodies["base"].copy()
    bad[5, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        body_glb(bad)


@pytest.mark.parametrize("corners", [3, 4])
def test_vertex_normals_sum_the_faces_around_each_vertex(corners):
    """Against the plain sum of vector areas on a random mesh whose valences vary widely (so the
    face table has several layers beyond its width), with an unused vertex (+Y)."""
    rng = np.random.default_rng(corners)
    vertices = rng.normal(size=(300, 3))
    faces = rng.integers(0, 299, (900, corners))  # vertex 299 is in no face
    faces[:40, 0] = 7  # one vertex in many faces
    corner = vertices[faces].astype(np.float32)
    if corners == 4:
        area = np.cross(corner[:, 2] - corner[:, 0], corner[:, 3] - corner[:, 1])
    else:
        area = np.cross(corner[:, 1] - corner[:, 0], corner[:, 2] - corner[:, 0])
    summed = np.zeros((len(vertices), 3))
    for k in range(corners):
        np.add.at(summed, faces[:, k], area)
    summed[299] = (0.0, 1.0, 0.0)
    expected = summed / np.linalg.norm(summed, axis=1, keepdims=True)
    np.testing.assert_allclose(vertex_normals(vertices, faces), expected, atol=1e-5)
