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
    # depth is the camera z (the plane's depth at the centroid pixel is close to the vertices' mean)
    assert render.depth[centroid[1], centroid[0]] == pytest.approx(z[0, 0].mean(), abs=0.05)
    assert render.depth[0, 0] == 0 and render.labels[0, 0] == 0 and render.rgb[centroid[1], centroid[0]].max() > 60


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
