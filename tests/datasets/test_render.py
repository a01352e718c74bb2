"""The rasteriser against the camera model, and the renders against the keypoints."""

from __future__ import annotations

import io
import json
import tarfile

import numpy as np
import pytest

from service.datasets.cameras import extrinsics, intrinsics, project

pytest.importorskip("moderngl")


def _png(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.array(Image.open(io.BytesIO(data)))


def test_a_triangle_lands_where_the_camera_model_projects_it():
    from service.render.rasterizer import Rasterizer

    w, h = 64, 48
    tri = np.array([[-0.2, 0.9, 0.0], [0.3, 1.0, 0.0], [0.0, 1.3, 0.0]])
    raster = Rasterizer(w, h, np.array([[0, 1, 2]]), np.array([5, 5, 5]), (1.0, 1.0, 1.0))
    k = intrinsics(60.0, w, h)
    rotations, translations = extrinsics(np.array([[30.0, 10.0, 3.0]]), np.array([[0.0, 1.0, 0.0]]))
    render = raster.render(tri, [(k, rotations[0], translations[0, 0])])[0]
    raster.release()
    uv, z = project(tri[None], k, rotations, translations)
    centroid = np.rint(uv[0, 0].mean(axis=0)).astype(int)
    assert render.labels[centroid[1], centroid[0]] == 5
    covered = np.argwhere(render.labels == 5)
    lo, hi = uv[0, 0].min(axis=0), uv[0, 0].max(axis=0)
    assert (covered[:, 1] >= lo[0] - 1).all() and (covered[:, 1] <= hi[0] + 1).all()
    assert (covered[:, 0] >= lo[1] - 1).all() and (covered[:, 0] <= hi[1] + 1).all()
    # depth is the camera z in mm (the plane's depth at the centroid pixel is close to the vertices' mean)
    assert render.depth_mm.dtype == np.uint16
    assert render.depth_mm[centroid[1], centroid[0]] / 1000.0 == pytest.approx(z[0, 0].mean(), abs=0.05)
    assert render.depth_mm[0, 0] == 0 and render.labels[0, 0] == 0 and render.rgb[centroid[1], centroid[0]].max() > 60


def test_cameras_drawn_as_tiles_of_one_framebuffer_match_cameras_drawn_alone():
    """Tiles do not bleed into each other (a camera close enough that the body leaves its view),
    and more cameras than tiles are drawn in turns; only float rounding of the tile offset differs."""
    from service.body.template import load_template
    from service.render.rasterizer import Rasterizer

    template = load_template()
    vertices = template.base_vertices[: template.triangles.max() + 1]
    vertices = vertices - vertices.mean(axis=0)
    labels = np.arange(len(vertices)) % 20 + 1
    w, h = 96, 64
    k = intrinsics(80.0, w, h)
    rotations, translations = extrinsics(np.array([[30.0, 10.0, 0.8], [120, 5, 2.8], [-60, 15, 0.6], [180, 0, 3.0],
                                                   [10, 0, 2.0]]), np.zeros((1, 3)))
    cameras = [(k, rotations[c], translations[0, c]) for c in range(5)]
    tiled = Rasterizer(w, h, template.triangles, labels, (0.8, 0.6, 0.5), cameras=4).render(vertices, cameras)
    single = Rasterizer(w, h, template.triangles, labels, (0.8, 0.6, 0.5))
    assert (tiled[0].depth_mm[0] > 0).any()  # the body leaves the first view at its edge
    for got, camera in zip(tiled, cameras):
        alone = single.render(vertices, [camera])[0]
        assert np.array_equal(got.depth_mm > 0, alone.depth_mm > 0)
        assert np.abs(got.depth_mm.astype(int) - alone.depth_mm).max() <= 1
        assert np.mean(got.labels == alone.labels) > 0.999
        assert np.abs(got.rgb.astype(int) - alone.rgb).max() <= 2


@pytest.mark.slow
def test_visible_keypoints_fall_inside_the_silhouette_of_their_part(local_run, small_plan):
    """Each visible joint's pixel in the segmentation render shows its part (or the part of a
    joint next to it: a knee sits on the border of thigh and shin)."""
    from service.datasets.frames import Context

    neighbours = Context.load(small_plan).parts.neighbours
    hits = total = 0
    for shard in sorted(local_run.glob("small-*.tar")):
        with tarfile.open(shard) as tar:
            members = {m.name: tar.extractfile(m).read() for m in tar.getmembers()}
        for key in sorted({n.split(".")[0] for n in members})[::4]:
            with np.load(io.BytesIO(members[f"{key}.npz"])) as z:
                uv, visible = z["keypoints2d"], z["visible"]
            for c in range(uv.shape[0]):
                seg = _png(members[f"{key}.cam{c}.seg.png"])
                px = np.rint(uv[c]).astype(int)
                for j in np.flatnonzero(visible[c]):
                    total += 1
                    hits += int(seg[px[j, 1], px[j, 0]]) in neighbours[j]
    assert total > 1000
    assert hits / total >= 0.98, f"{hits}/{total}"


@pytest.mark.slow
def test_depth_is_millimetres_and_agrees_with_the_joints(local_run):
    with tarfile.open(local_run / "small-000000.tar") as tar:
        meta = json.loads(tar.extractfile("000000000.json").read())
        depth = _png(tar.extractfile("000000000.cam0.depth.png").read())
        with np.load(io.BytesIO(tar.extractfile("000000000.npz").read())) as z:
            joints = z["joints3d"]
    assert depth.dtype == np.uint16
    cam = meta["cameras"][0]
    z_joints = (np.array(cam["R"]) @ joints.T).T[:, 2] + cam["t"][2]
    surface = depth[depth > 0] / 1000.0
    # the body's visible surface lies within the joints' depth span, widened by the body's half-depth
    assert z_joints.min() - 0.35 < surface.min() and surface.max() < z_joints.max() + 0.35
    assert abs(cam["distance_m"] - z_joints[1]) < 0.3  # the camera aims at the hips from its distance
