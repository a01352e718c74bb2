"""Auto-rigged meshes through our rigs, the GLB writer, the retargeter and the mesh loader."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh
from gltf_validator import assert_valid

from service.assembly.animate import AnimationOptions
from service.assembly.autorig_eval import remeshed
from service.assembly.autorigged import (AUTORIG_RIGS, animate_rigged, load_rig_npz, rig_mesh, rig_npz, rigged_glb,
                                        rigged_target)
from service.assembly.mesh_input import MAX_TRIANGLES, load_mesh
from service.body.assets import BODY_VERTEX_COUNT, load_assets
from service.body.template import load_template
from service.errors import InputRejected
from service.datasets.encode import png
from service.gltf import BaseColorTexture, SkinnedMesh, base_color_texture, read_glb_skinned, write_glb
from service.rig.autorig.skeleton import HUMAN
from service.rig.autorig.specs import load_transfers, rig_spec
from service.rig.rig import load_rig


@pytest.fixture(scope="module")
def base():
    return load_assets().standing_base_vertices()[:BODY_VERTEX_COUNT], load_template().triangles


@pytest.fixture(scope="module")
def small(base):
    """The template remeshed to ~8k vertices: another topology."""
    return remeshed(*base, 8_000)


def test_transfers_match_skeleton_and_rigs():
    data = load_transfers()
    assert tuple(data["skeleton"]) == HUMAN.names
    for name in AUTORIG_RIGS:
        assert tuple(data["rigs"][name]["bones"]) == load_rig(name).bones
        spec = rig_spec(name)
        assert spec.skinned.sum() >= 16 and not spec.skinned[0]


@pytest.mark.parametrize("rig", AUTORIG_RIGS)
def test_every_rig_on_the_base_mesh_is_valid_gltf(base, rig):
    vertices, faces = base
    rigged = rig_mesh(vertices, faces, rig)
    artist = load_rig(rig)
    assert rigged.bones == artist.bones and np.array_equal(rigged.parents, artist.parents)
    np.testing.assert_allclose(rigged.skin_weights.sum(axis=1), 1.0, atol=1e-9)
    assert rigged.heads[0, 1] == pytest.approx(0.0)  # floor root
    # Not fitted on this mesh (population bodies were): its joints still land near the artist's.
    error = np.linalg.norm(rigged.heads - artist.heads(load_assets().standing_base_vertices()), axis=1)
    assert np.median(error[rig_spec(rig).skinned]) < 0.04
    glb = rigged_glb(vertices, faces, rigged)
    assert_valid(glb)
    assert read_glb_skinned(glb)["uvs"] is None  # no made-up texture coordinates


def test_remeshed_template_rigged_animated_valid(small, mocap_dir):
    vertices, faces = small
    assert 7_500 < len(vertices) < 8_500
    rigged = rig_mesh(vertices, faces, "game_engine")
    clip = animate_rigged(vertices, faces, rigged, (mocap_dir / "cmu_01_01.bvh").read_bytes(), AnimationOptions(end=2.0))
    assert clip.frames == 61 and clip.mapping["upperarm_l"] == "LeftArm"
    report = assert_valid(clip.data)
    assert report["info"]["animationCount"] == 1
    poses = animate_rigged(vertices, faces, rigged, (mocap_dir / "cmu_01_01.bvh").read_bytes(),
                           AnimationOptions(end=1.0, format="npz"))
    frames = np.load(io.BytesIO(poses.data))["vertices"]
    assert frames.shape == (31, len(vertices), 3) and np.all(np.isfinite(frames))
    assert frames[:, :, 1].min() > -0.03  # the feet stay on the floor
    # The arms are kept out of the body as on a generated body: the target has their points and solids.
    target = rigged_target(vertices, rigged)
    assert target.arms is not None and len(target.arms) == 2 and len(target.solids) >= 4


def test_not_a_humanoid_is_rejected():
    box = trimesh.creation.box((0.4, 1.7, 0.3))
    with pytest.raises(InputRejected, match="no embedding of the 26-joint human skeleton"):
        rig_mesh(box.vertices - [0, -0.85, 0], box.faces)
    with pytest.raises(InputRejected, match="rig must be one of"):
        rig_mesh(box.vertices, box.faces, "default")


@pytest.mark.parametrize("fmt", ["obj", "ply", "glb"])
@pytest.mark.parametrize("scale, units", [(1.0, "m"), (100.0, "cm"), (1000.0, "mm")])
def test_mesh_input_detects_units_and_axes(base, fmt, scale, units):
    vertices, faces = base
    z_up_facing_x = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # new = R @ old
    data = trimesh.Trimesh(vertices @ z_up_facing_x.T * scale, faces, process=False).export(file_type=fmt)
    mesh = load_mesh(data.encode() if isinstance(data, str) else data, fmt)
    assert (mesh.units, mesh.up, mesh.front) == (units, "+z", "+x")
    expected = vertices - [vertices[:, 0].mean(), 0.0, vertices[:, 2].mean()]
    np.testing.assert_allclose(np.sort(mesh.vertices, axis=0), np.sort(expected, axis=0), atol=1e-5)


def _textured_template(scale: float = 1.0) -> trimesh.Trimesh:
    """The hm08 template as an artist would export it: vertices split at its UV seams (14,517 of
    them over 13,380 positions), texture coordinates in OpenGL's convention."""
    template = load_template()
    vertices = load_assets().standing_base_vertices()[template.split_vertex] * scale
    uv = np.asarray(template.split_uv, np.float64)
    return trimesh.Trimesh(vertices, template.split_triangles, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1)))


@pytest.mark.parametrize("fmt", ["obj", "glb"])
def test_mesh_input_keeps_texture_coordinates(fmt):
    data = _textured_template(100.0).export(file_type=fmt)
    mesh = load_mesh(data.encode() if isinstance(data, str) else data, fmt)
    template = load_template()
    assert len(mesh.vertices) == BODY_VERTEX_COUNT and len(mesh.faces) == len(template.split_triangles)
    texture = mesh.texture
    assert texture.uvs.shape == (len(template.split_uv), 2)
    np.testing.assert_array_equal(texture.vertex[texture.faces], mesh.faces)  # the same triangles, split
    # every corner of every triangle keeps its coordinates (glTF's convention again), on both sides of a seam
    corners = np.asarray(template.split_uv, np.float64)[template.split_triangles]
    np.testing.assert_allclose(texture.uvs[texture.faces], corners, atol=1e-6)
    assert load_mesh(trimesh.Trimesh(mesh.vertices, mesh.faces).export(file_type="ply"), "ply").texture is None


def test_mesh_input_leaves_out_coordinates_of_several_materials():
    """Parts with their own materials: joined, their coordinates are packed into an atlas of
    trimesh's that no texture of the user's fits, so none are kept (and a note says why)."""
    body = _textured_template()
    first, second = body.copy(), body.copy()
    first.update_faces(np.arange(len(body.faces)) < len(body.faces) // 2)
    second.update_faces(np.arange(len(body.faces)) >= len(body.faces) // 2)
    for part, colour in ((first, [200, 150, 120, 255]), (second, [90, 60, 40, 255])):
        part.visual = trimesh.visual.TextureVisuals(
            uv=part.visual.uv, material=trimesh.visual.material.PBRMaterial(baseColorFactor=colour))
    mesh = load_mesh(trimesh.Scene([first, second]).export(file_type="glb"), "glb")
    assert mesh.texture is None and any("2 materials" in note for note in mesh.notes)
    assert len(mesh.vertices) == BODY_VERTEX_COUNT  # the geometry itself is whole


def _textured_glb(texture: BaseColorTexture) -> bytes:
    """The seam-split template as a GLB with a base colour image: one joint holds it all."""
    body = _textured_template()
    uv = np.asarray(body.visual.uv)
    mesh = SkinnedMesh(positions=np.asarray(body.vertices, np.float32), normals=body.vertex_normals.astype(np.float32),
                       uvs=np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1), indices=np.asarray(body.faces),
                       joint_names=["root"], parents=np.array([-1]), joint_positions=np.zeros((1, 3)),
                       skin_joints=np.zeros((len(uv), 4), int), skin_weights=np.tile([1.0, 0, 0, 0], (len(uv), 1)),
                       texture=texture)
    return write_glb(mesh)


@pytest.mark.slow
def test_a_textured_glb_is_rigged_with_its_image(mocap_dir):
    squares = (np.add.outer(np.arange(32) // 4, np.arange(32) // 4) % 2 * 180 + 40).astype(np.uint8)
    image = BaseColorTexture(png(np.stack([squares, squares, squares // 2], axis=-1)), "image/png",
                             {"magFilter": 9728, "minFilter": 9728, "wrapS": 33071, "wrapT": 33071},
                             (0.9, 0.8, 0.7, 1.0))
    mesh = load_mesh(_textured_glb(image), "glb")
    assert mesh.texture.image == image  # the file's bytes, sampler and factor, undecoded
    rigged = rig_mesh(mesh.vertices, mesh.faces)
    glb = rigged_glb(mesh.vertices, mesh.faces, rigged, mesh.texture)
    assert assert_valid(glb)["info"]["hasTextures"]
    assert base_color_texture(glb) == image
    stored = load_rig_npz(rig_npz(mesh.vertices, mesh.faces, rigged, mesh.texture))[3]  # what a rig job keeps
    assert stored.image == image and np.array_equal(stored.uvs, mesh.texture.uvs)
    animated = animate_rigged(mesh.vertices, mesh.faces, rigged, (mocap_dir / "cmu_01_01.bvh").read_bytes(),
                              AnimationOptions(end=0.5), stored)
    assert base_color_texture(animated.data) == image
    # an OBJ's images live in files beside it (not uploaded): coordinates only
    assert load_mesh(_textured_template().export(file_type="obj").encode(), "obj").texture.image is None


@pytest.mark.slow
def test_rigged_glb_keeps_texture_coordinates_and_closed_seams(mocap_dir):
    data = _textured_template().export(file_type="obj").encode()
    mesh = load_mesh(data, "obj")
    rigged = rig_mesh(mesh.vertices, mesh.faces)
    texture = mesh.texture
    glb = rigged_glb(mesh.vertices, mesh.faces, rigged, texture)
    assert_valid(glb)
    read = read_glb_skinned(glb)
    assert len(read["positions"]) == len(texture.uvs)
    assert np.abs(read["uvs"] - texture.uvs).max() <= 0.5 / 65535 + 1e-9
    np.testing.assert_array_equal(read["indices"], texture.faces)
    # the copies of a vertex on either side of a seam move together: same place, same skin
    np.testing.assert_allclose(read["positions"], mesh.vertices[texture.vertex], atol=1e-6)
    joints, weights = rigged.skin_joints[texture.vertex], rigged.skin_weights[texture.vertex]
    assert np.all(np.rint(read["skin_weights"] * 255).sum(axis=1) == 255)
    heaviest = np.take_along_axis(joints, np.argmax(weights, axis=1)[:, None], axis=1)[:, 0]
    assert np.mean(read["skin_joints"][:, 0] == heaviest) > 0.99  # ties in quantisation aside
    animated = animate_rigged(mesh.vertices, mesh.faces, rigged, (mocap_dir / "cmu_01_01.bvh").read_bytes(),
                              AnimationOptions(end=1.0), texture)
    assert_valid(animated.data)
    assert read_glb_skinned(animated.data)["uvs"].shape == texture.uvs.shape


def test_mesh_input_errors(base):
    vertices, faces = base
    obj = trimesh.Trimesh(vertices * 2.4, faces, process=False).export(file_type="obj").encode()  # 4 units tall
    with pytest.raises(InputRejected, match="cannot tell the units"):
        load_mesh(obj, "obj")
    assert load_mesh(obj, "obj", units="dm").units == "dm"
    with pytest.raises(InputRejected, match="mesh format must be one of"):
        load_mesh(obj, "stl")
    with pytest.raises(InputRejected, match="cannot read|holds no triangle"):
        load_mesh(b"solid nonsense", "ply")
    with pytest.raises(InputRejected, match="must be different axes"):
        load_mesh(obj, "obj", units="dm", up="+y", front="-y")
    many = trimesh.creation.icosphere(subdivisions=8)  # 655,360 triangles
    assert len(many.faces) > MAX_TRIANGLES
    with pytest.raises(InputRejected, match="over the limit of 500,000"):
        load_mesh(many.export(file_type="ply"), "ply")


@pytest.mark.slow
def test_cli_rig(tmp_path, small):
    vertices, faces = small
    src = tmp_path / "scan.obj"
    src.write_text(trimesh.Trimesh(vertices * 100, faces, process=False).export(file_type="obj"))
    out = tmp_path / "rigged.glb"
    run = subprocess.run([sys.executable, "-m", "service", "rig", str(src), "--rig", "mixamo", "-o", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout)
    assert summary["units"] == "cm" and set(summary["stages_s"]) >= {"embedding", "skinning"}
    assert_valid(out.read_bytes())
    bad = subprocess.run([sys.executable, "-m", "service", "rig", str(tmp_path / "none.obj"), "-o", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "no such file" in bad.stderr


def test_non_manifold_mesh_takes_robust_laplacian(base):
    """A fin (a third triangle on one edge) makes the surface non-manifold: the skin still comes out."""
    from service.rig.autorig.heat import is_manifold

    vertices, faces = base
    a, b = faces[0, 0], faces[0, 1]
    fin_vertex = vertices[[a, b]].mean(axis=0) + [0.0, 0.0, 0.02]
    v = np.vstack([vertices, fin_vertex])
    f = np.vstack([faces, [[a, b, len(vertices)]]])
    assert not is_manifold(f)
    rigged = rig_mesh(v, f, "game_engine")
    np.testing.assert_allclose(rigged.skin_weights.sum(axis=1), 1.0, atol=1e-9)
    assert np.isfinite(rigged.skin_weights).all()
    assert_valid(rigged_glb(v, f, rigged))
