"""`POST /rigs` on a live server: a mesh of another topology auto-rigged in the worker pool, its
GLB validator-clean, animated through the animation path; refusals as 422 problems; keys own rigs."""

from __future__ import annotations

import io
import os
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from gltf_validator import assert_valid
from live_server import REPO, LiveServer

from service.api.routers.animations import MESH_UPLOAD_BYTES
from service.assembly.autorig_eval import remeshed
from service.body.assets import BODY_VERTEX_COUNT, load_assets
from service.body.template import load_template
from service.datasets.encode import png
from service.gltf import BaseColorTexture, SkinnedMesh, base_color_texture, read_glb_skinned, write_glb

ALICE, BOB = {"Authorization": "Bearer alice-key"}, {"Authorization": "Bearer bob-key"}


def obj_bytes(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    return trimesh.Trimesh(vertices, faces, process=False).export(file_type="obj").encode()


@pytest.fixture(scope="module")
def mesh_obj() -> bytes:
    """The template remeshed to ~6k vertices (another topology), in centimetres."""
    vertices, faces = remeshed(load_assets().standing_base_vertices()[:BODY_VERTEX_COUNT],
                               load_template().triangles, 6_000)
    return obj_bytes(vertices * 100.0, faces)


@pytest.fixture(scope="module")
def server(small_model_dir, tmp_path_factory):
    base = tmp_path_factory.mktemp("rigs")
    env = {"BODIES_DATA": str(base / "data"), "BODIES_API_KEYS": "alice-key,bob-key",
           "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    os.environ.pop("BODIES_CLIPS", None)
    with LiveServer(small_model_dir, base / "server.log", env=env) as srv:
        yield srv


def wait_job(client: httpx.Client, job_id: str, timeout: float = 180.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/jobs/{job_id}", headers=ALICE).json()
        if job["status"] not in ("queued", "running"):
            return job
        time.sleep(0.25)
    pytest.fail(f"job {job_id} unfinished after {timeout} s")


def post_mesh(client: httpx.Client, name: str, data: bytes, **fields: str) -> httpx.Response:
    return client.post("/rigs", files={"file": (name, data)}, data=fields, headers=ALICE)


def test_a_mesh_is_rigged_served_and_animated(server, mesh_obj, mocap_dir):
    c = server.client
    r = post_mesh(c, "person.obj", mesh_obj, rig="mixamo")
    assert r.status_code == 202, r.text
    assert r.headers["location"] == f"/jobs/{r.json()['job_id']}" and r.json()["rig_id"] == r.json()["job_id"]
    assert r.json()["clip"]["units"] == "cm" and r.json()["clip"]["kind"] == "rig"
    job = wait_job(c, r.json()["job_id"])
    assert job["status"] == "done", job
    rig_id = job["rig_id"]
    assert job["links"]["result"] == f"/rigs/{rig_id}.glb" and job["result"]["media_type"] == "model/gltf-binary"
    glb = c.get(f"/rigs/{rig_id}.glb", headers=ALICE)
    assert glb.status_code == 200 and glb.headers["content-type"] == "model/gltf-binary"
    report = assert_valid(glb.content)
    assert report["info"]["animationCount"] == 0 and report["info"]["totalVertexCount"] > 5_000
    assert c.get(f"/rigs/{rig_id}.glb", headers={**ALICE, "If-None-Match": glb.headers["etag"]}).status_code == 304
    # Rigs belong to their key, as animation jobs do.
    assert c.get(f"/rigs/{rig_id}.glb", headers=BOB).json()["type"] == "/problems/rig-not-found"
    assert c.get(f"/jobs/{rig_id}", headers=BOB).status_code == 404
    assert c.post(f"/rigs/{rig_id}/animations", json={"clip": "walk"}, headers=BOB).status_code == 404
    # The same mesh again: the same key joins its done rig.
    again = post_mesh(c, "person.obj", mesh_obj, rig="mixamo")
    assert again.status_code == 200 and again.json()["rig_id"] == rig_id

    anim = c.post(f"/rigs/{rig_id}/animations", json={"clip": "walk", "end": 1.0}, headers=ALICE)
    assert anim.status_code == 202, anim.text
    done = wait_job(c, anim.json()["job_id"])
    assert done["status"] == "done", done
    assert done["rig_id"] == rig_id and done["links"]["body"] == f"/rigs/{rig_id}.glb"
    animated = c.get(done["links"]["result"], headers=ALICE)
    assert animated.status_code == 200
    assert assert_valid(animated.content)["info"]["animationCount"] == 1
    # A BVH upload, as for bodies, into NPZ poses of the rig's vertices.
    upload = c.post(f"/rigs/{rig_id}/animations", headers=ALICE, data={"format": "npz", "end": "0.5"},
                    files={"file": ("clip.bvh", (mocap_dir / "cmu_01_01.bvh").read_bytes())})
    assert upload.status_code == 202, upload.text
    npz = wait_job(c, upload.json()["job_id"])
    assert npz["status"] == "done" and npz["result"]["frames"] == 16, npz
    wrong = c.post(f"/rigs/{rig_id}/animations", json={"clip": "walk", "rig": "cmu_mb"}, headers=ALICE)
    assert wrong.status_code == 422 and wrong.json()["errors"][0]["field"] == "rig"


def test_a_textured_mesh_keeps_its_texture_coordinates(server, mesh_obj):
    """An OBJ with texture coordinates (a planar map here) comes back with them, rigged and animated."""
    mesh = trimesh.load(io.BytesIO(mesh_obj), file_type="obj", process=False)
    v = np.asarray(mesh.vertices)
    uv = (v[:, :2] - v[:, :2].min(axis=0)) / np.ptp(v[:, :2], axis=0)  # front projection, OpenGL's v up
    textured = trimesh.Trimesh(v, mesh.faces, visual=trimesh.visual.TextureVisuals(uv=uv), process=False)
    c = server.client
    r = post_mesh(c, "textured.obj", textured.export(file_type="obj").encode())
    assert r.status_code == 202 and r.json()["clip"]["texture_coordinates"] is True, r.text
    job = wait_job(c, r.json()["job_id"])
    assert job["status"] == "done", job
    glb = c.get(f"/rigs/{job['rig_id']}.glb", headers=ALICE).content
    assert_valid(glb)
    read = read_glb_skinned(glb)
    # each vertex's coordinates, found by its place (metres, feet on y = 0, centred in x and z)
    placed = v * 0.01 - [v[:, 0].mean() * 0.01, v[:, 1].min() * 0.01, v[:, 2].mean() * 0.01]
    distance, source = cKDTree(placed).query(read["positions"])
    assert distance.max() < 1e-5
    np.testing.assert_allclose(read["uvs"], np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1)[source], atol=1e-4)
    anim = c.post(f"/rigs/{job['rig_id']}/animations", json={"clip": "walk", "end": 0.5}, headers=ALICE)
    done = wait_job(c, anim.json()["job_id"])
    assert done["status"] == "done", done
    assert read_glb_skinned(c.get(done["links"]["result"], headers=ALICE).content)["uvs"].shape == read["uvs"].shape


def test_a_textured_glb_comes_back_with_its_image(server, mesh_obj):
    """A GLB with a base colour image: the rig's GLB and its animations carry the same image."""
    mesh = trimesh.load(io.BytesIO(mesh_obj), file_type="obj", process=False)
    v = np.asarray(mesh.vertices) * 0.01
    uv = (v[:, :2] - v[:, :2].min(axis=0)) / np.ptp(v[:, :2], axis=0)
    image = BaseColorTexture(png(np.full((16, 16, 3), 200, np.uint8)), "image/png", {"wrapT": 10497, "wrapS": 10497})
    upload = write_glb(SkinnedMesh(
        positions=v.astype(np.float32), normals=mesh.vertex_normals.astype(np.float32), uvs=uv,
        indices=np.asarray(mesh.faces), joint_names=["root"], parents=np.array([-1]), joint_positions=np.zeros((1, 3)),
        skin_joints=np.zeros((len(v), 4), int), skin_weights=np.tile([1.0, 0, 0, 0], (len(v), 1)), texture=image))
    c = server.client
    r = post_mesh(c, "textured.glb", upload)
    assert r.status_code == 202, r.text
    job = wait_job(c, r.json()["job_id"])
    assert job["status"] == "done", job
    assert base_color_texture(c.get(f"/rigs/{job['rig_id']}.glb", headers=ALICE).content) == image
    anim = c.post(f"/rigs/{job['rig_id']}/animations", json={"clip": "walk", "end": 0.5}, headers=ALICE)
    done = wait_job(c, anim.json()["job_id"])
    assert done["status"] == "done", done
    assert base_color_texture(c.get(done["links"]["result"], headers=ALICE).content) == image


def test_meshes_that_cannot_be_read_are_refused_before_queuing(server):
    c = server.client
    cases = [(("junk.ply", b"ply\nformat nonsense\n"), {}, "rig-refused", "file"),
             (("person.stl", b"solid x\n"), {}, "invalid-request", "file"),
             (("tiny.obj", obj_bytes(np.eye(3) * 1e-5, [[0, 1, 2]])), {}, "rig-refused", "file"),
             (("person.obj", b"v 0 0 0\n"), {"rig": "blender"}, "invalid-request", "rig")]
    for file, fields, slug, field in cases:
        r = post_mesh(c, *file, **fields)
        assert r.status_code == 422 and r.json()["type"] == f"/problems/{slug}", (file[0], r.text)
        assert r.json()["errors"][0]["field"] == field
    assert "units" in post_mesh(c, "tiny.obj", obj_bytes(np.eye(3) * 1e-5, [[0, 1, 2]])).json()["detail"]
    assert c.post("/rigs", json={"file": "x"}, headers=ALICE).status_code == 415
    too_large = c.post("/rigs", headers={**ALICE, "Content-Type": "multipart/form-data; boundary=x"},
                       content=b"-" * (MESH_UPLOAD_BYTES + 1))
    assert too_large.status_code == 413 and too_large.json()["errors"][0]["max"] == MESH_UPLOAD_BYTES
    sphere = trimesh.creation.icosphere(subdivisions=8)  # 1.3M triangles: over the limit
    r = post_mesh(c, "ball.ply", sphere.export(file_type="ply"), units="m")
    assert r.status_code == 422 and "triangles" in r.json()["detail"], r.text


@pytest.mark.parametrize("name, mesh, words", [
    ("box.obj", trimesh.creation.box((0.4, 1.7, 0.3)), "human skeleton"),
    ("sheet.obj", trimesh.Trimesh([[0, 0, 0], [0.5, 0, 0], [0, 1.7, 0]], [[0, 1, 2]]), "encloses no volume")])
def test_what_the_rigger_refuses_fails_the_job_with_a_422_problem(server, name, mesh, words):
    c = server.client
    r = post_mesh(c, name, obj_bytes(mesh.vertices, mesh.faces))
    assert r.status_code == 202, r.text
    job = wait_job(c, r.json()["job_id"])
    assert job["status"] == "failed" and job["error"]["status"] == 422, job
    assert job["error"]["type"] == "/problems/rig-refused" and words in job["error"]["detail"]
    assert job["error"]["errors"][0]["field"] == "file"
    glb = c.get(f"/rigs/{job['rig_id']}.glb", headers=ALICE)
    assert glb.status_code == 409 and glb.json()["type"] == "/problems/rig-unavailable"
    assert c.post(f"/rigs/{job['rig_id']}/animations", json={"clip": "walk"}, headers=ALICE).status_code == 409


def test_unknown_rigs_are_404(server):
    c = server.client
    assert c.get(f"/rigs/{'0' * 32}.glb", headers=ALICE).json()["type"] == "/problems/rig-not-found"
    assert c.post(f"/rigs/{'0' * 32}/animations", json={"clip": "walk"}, headers=ALICE).status_code == 404


def test_animation_jobs_are_not_rigs(server):
    """An animation's id does not serve as a rig's (the kinds stay apart)."""
    c = server.client
    body = c.post("/bodies", json={"measurements": {"height": 170}}, headers=ALICE).json()["id"]
    job = c.post(f"/bodies/{body}/animations", json={"clip": "walk", "end": 0.2}, headers=ALICE).json()
    assert c.get(f"/rigs/{job['job_id']}.glb", headers=ALICE).status_code == 404
    assert Path(job["links"]["result"]).suffix == ".glb" and "rig_id" not in job
