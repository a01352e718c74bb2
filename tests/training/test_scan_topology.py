"""Scan sets of their own topology: a small remeshed population trains, serves and animates.

The fixture remeshes the mean of a few bodies of the small model (MakeHuman topology) to ~4k
vertices once (`fast-simplification`) and maps every body through the same correspondence (each
new vertex a fixed barycentric point of the mean's surface), so the scans share one topology that
is not MakeHuman's; they are written as OBJ files in millimetres. Because each scan is a MakeHuman
body, its artist rig and tape give the ground truth the transferred rig and tape are checked against.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest
import trimesh
from gltf_validator import assert_valid
from live_server import REPO, LiveServer

from service.assembly.autorig_eval import remeshed
from service.assembly.scan_bodies import load_scan_topology
from service.assembly.scan_topology import limb_warnings, scan_topology
from service.body.assets import BODY_VERTEX_COUNT, load_assets
from service.body.definitions import define_measurements
from service.body.model import BodyModel
from service.body.template import load_template
from service.rig.autorig.specs import AUTORIG_RIGS, rig_spec
from service.rig.rig import load_rig
from service.rig.surface_rig import closest_points, surface_combination
from service.training.scans import ScanError, load_scans, signed_volume
from service.training.train import TrainConfig, train

SCANS = 6
VERTICES = 4000
BVH = "mixamo_walk.bvh"


@pytest.fixture(scope="module")
def population(small_model, tmp_path_factory):
    """(scan folder, MakeHuman bodies [N, 19158, 3], scan bodies [N, V, 3], faces [F, 3])."""
    rng = np.random.default_rng(11)
    bodies = small_model.decode(rng.standard_normal((SCANS, small_model.k)) * 0.8)
    triangles = load_template().triangles
    mean = bodies.mean(axis=0)[:BODY_VERTEX_COUNT]
    vertices, faces = remeshed(mean, triangles, VERTICES)
    tri, bary = closest_points(mean, triangles, vertices)  # one correspondence for every body
    scans = np.einsum("npkc,pk->npc", bodies[:, tri], bary)
    folder = tmp_path_factory.mktemp("remeshed")
    for i, scan in enumerate(scans):
        trimesh.Trimesh(scan * 1000.0, faces, process=False).export(folder / f"scan_{i:02d}.obj")
    return folder, bodies, scans, faces


@pytest.fixture(scope="module")
def scan_model_dir(population, tmp_path_factory):
    folder = population[0]
    out = tmp_path_factory.mktemp("scan_model") / "model"
    manifest = train(out, TrainConfig(scans=str(folder), samples=300, test_targets=0, trees=2, depth=4, min_leaf=30,
                                      report=False), topology=scan_topology)
    assert manifest["topology"]["vertices"] == len(population[2][0]) and manifest["topology"]["warnings"] == []
    return out


def test_scans_of_another_topology_bring_their_shared_faces(population, tmp_path):
    folder, _, scans, faces = population
    bodies, names, read = load_scans(folder)
    assert bodies.shape == scans.shape and len(names) == SCANS
    assert np.array_equal(read, faces) or np.array_equal(read, faces[:, ::-1])
    np.testing.assert_allclose(bodies[0, :, 1].min(), 0.0, atol=1e-9)  # mm detected, feet on the floor
    assert signed_volume(bodies[0], read) > 0
    for i, scan in enumerate(scans[:3]):  # wound inward: turned outward on reading
        trimesh.Trimesh(scan, faces[:, ::-1], process=False).export(tmp_path / f"inward_{i}.ply")
    _, _, turned = load_scans(tmp_path)
    assert signed_volume(scans[0], turned) > 0
    for path in tmp_path.iterdir():
        path.unlink()
    for path in sorted(folder.iterdir()):
        (tmp_path / path.name).write_bytes(path.read_bytes())
    mesh = trimesh.load(tmp_path / "scan_03.obj", process=False, maintain_order=True)
    trimesh.Trimesh(mesh.vertices, np.roll(mesh.faces, 1, axis=0), process=False).export(tmp_path / "scan_03.obj")
    with pytest.raises(ScanError, match="scan_03.obj: other faces"):
        load_scans(tmp_path)


def test_a_scan_set_of_its_own_topology_needs_the_topology_step(population, tmp_path):
    with pytest.raises(ScanError, match="own topology"):
        train(tmp_path / "m", TrainConfig(scans=str(population[0]), samples=50, test_targets=0, trees=1, depth=2,
                                          report=False))


def test_surface_combinations_reproduce_points_with_positive_chords(population):
    _, _, scans, faces = population
    mean = scans.mean(axis=0)
    levels = np.array([0.95, 1.1, 1.25])  # points on the trunk's axis: each the centre of its slice
    inside = np.stack([mean[np.abs(mean[:, 1] - y) < 0.02].mean(axis=0) for y in levels])
    idx, w, offset = surface_combination(mean, faces, inside, np.tile([0.0, 1.0, 0.0], (len(inside), 1)))
    np.testing.assert_allclose(np.einsum("pkc,pk->pc", mean[idx], w) + offset, inside, atol=1e-9)
    assert (w >= -1e-12).all() and np.allclose(offset, 0.0)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)


def test_every_body_carries_its_skeleton_near_the_artist_rig(population, scan_model_dir):
    """Joints placed from each scan's own vertices against MakeHuman's rig on the same body."""
    _, bodies, scans, _ = population
    topology = load_scan_topology(scan_model_dir)
    assert sorted(topology.rigs) == sorted(AUTORIG_RIGS)
    rig = topology.rig("game_engine")
    artist = load_rig("game_engine")
    compared = rig_spec("game_engine").skinned
    error = np.linalg.norm(rig.heads(scans) - artist.heads(bodies), axis=2)[:, compared]
    assert np.mean(error) < 0.03 and np.percentile(error, 90) < 0.06
    # The skeleton follows the body: the spread of the error over bodies is smaller than the error.
    assert np.mean(np.std(error, axis=0)) < 0.01
    np.testing.assert_allclose(rig.skin_weights.sum(axis=1), 1.0, atol=1e-9)


def test_a_misplaced_crotch_is_flagged_by_the_leg_lengths(population, scan_model_dir):
    """The failure seen on 5,000-vertex remeshes (thighs crossing below the crotch, the pelvis
    15 cm low) shortens the thighs; `limb_warnings` names them."""
    mean = population[2].mean(axis=0)
    rig = load_scan_topology(scan_model_dir).rig("game_engine")
    heads, tails = rig.heads(mean), rig.tails(mean)
    stature = float(np.ptp(mean[:, 1]))
    assert limb_warnings(rig.bones, heads, tails, stature) == []
    for side in "lr":
        heads[rig.bones.index(f"thigh_{side}"), 1] -= 0.15
    assert [w.split()[0] for w in limb_warnings(rig.bones, heads, tails, stature)] == ["thigh_l", "thigh_r"]


def test_transferred_measurements_follow_makehuman_s_tape(population, scan_model_dir):
    _, bodies, scans, _ = population
    model = BodyModel.load(scan_model_dir)
    assert model.measurements.vertex_count == scans.shape[1]
    tape = define_measurements(load_template(), load_assets().standing_base_vertices())
    ours, theirs = model.measurements.evaluate(scans), tape.evaluate(bodies)
    gap = np.abs(ours - theirs).mean(axis=0)
    limits = {"height": 0.5, "weight": 2.0, "waist_girth": 2.0, "thigh_girth": 2.0, "upper_arm_girth": 2.0,
              "neck_girth": 3.0}
    for name, limit in limits.items():
        assert gap[model.names.index(name)] < limit, (name, gap[model.names.index(name)])
    assert gap.max() < 8.0  # every measurement within the transfer's documented error
    # Differences between bodies carry over even where the level is off: correlation over bodies.
    for j, name in enumerate(model.names):
        if np.std(theirs[:, j]) > 1.0:
            assert np.corrcoef(ours[:, j], theirs[:, j])[0, 1] > 0.8, name


def test_bodies_make_writes_a_scan_model_body_that_measures_back(scan_model_dir, tmp_path, capsys):
    """`bodies make` on a scan model: its own topology (OBJ) or its carried rig (GLB); `bodies
    measure` reads the OBJ back with the model's transferred tape."""
    from service.cli.main import main

    request = ["make", "--model", str(scan_model_dir), "--measurements", '{"height": 172, "waist_girth": 84}']
    assert main([*request, "-o", str(tmp_path / "body.obj")]) == 0
    made = json.loads(capsys.readouterr().out)
    assert main([*request, "--rig", "cmu_mb", "-o", str(tmp_path / "body.glb")]) == 0
    capsys.readouterr()
    assert_valid((tmp_path / "body.glb").read_bytes())
    assert main([*request, "--rig", "default", "-o", str(tmp_path / "x.glb")]) == 2  # MakeHuman's own rig
    capsys.readouterr()
    assert main(["measure", str(tmp_path / "body.obj"), "--model", str(scan_model_dir)]) == 0
    measured = json.loads(capsys.readouterr().out)
    for name in ("height", "waist_girth", "hip_girth", "weight"):
        assert measured[name] == pytest.approx(made["achieved"][name], abs=0.05), name


@pytest.fixture(scope="module")
def server(scan_model_dir, tmp_path_factory):
    base = tmp_path_factory.mktemp("scan_server")
    env = {"BODIES_DATA": str(base / "data"), "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    os.environ.pop("BODIES_CLIPS", None)
    with LiveServer(scan_model_dir, base / "server.log", env=env) as srv:
        yield srv


def _wait_job(client, job_id: str, timeout: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"/jobs/{job_id}").json()
        if job["status"] not in ("queued", "running"):
            return job
        time.sleep(0.25)
    pytest.fail(f"job {job_id} unfinished after {timeout} s")


def test_scan_model_serves_bodies_and_animations(server, scan_model_dir):
    """POST /bodies, the GLB with each auto-rig, and a BVH clip animating it (validator-clean)."""
    client = server.client
    info = client.get("/model").json()
    assert info["rigs"] == sorted(AUTORIG_RIGS)
    model = BodyModel.load(scan_model_dir)
    height = float(np.mean(model.ranges["height"]))
    r = client.post("/bodies", json={"measurements": {"height": height}, "rig": "mixamo"})
    assert r.status_code == 201, r.text
    body = r.json()
    assert abs(body["achieved"]["height"] - height) < 0.5
    glbs = {rig: client.get(body["links"]["glb"], params={"rig": rig}) for rig in AUTORIG_RIGS}
    assert all(g.status_code == 200 for g in glbs.values()) and len({g.content for g in glbs.values()}) == 3
    assert_valid(glbs["game_engine"].content)  # cmu_mb: the CLI test; mixamo: the animation below
    refused = client.post("/bodies", json={"measurements": {"height": height}, "rig": "default"})
    assert refused.status_code == 422 and refused.json()["errors"][0]["field"] == "rig"
    clip = (REPO / "tests" / "data" / "bvh" / BVH).read_bytes()
    a = client.post(f"{body['links']['self']}/animations", files={"file": (BVH, clip)}, data={"end": "1.0"})
    assert a.status_code == 202, a.text
    job = _wait_job(client, a.json()["job_id"])
    assert job["status"] == "done", job["error"]
    assert job["links"]["body"] == body["links"]["self"] and job["rig"] == "mixamo"
    animation = client.get(job["links"]["result"])
    assert animation.status_code == 200
    report = assert_valid(animation.content)
    assert report["info"]["animationCount"] == 1
