"""Automatic measurements: plausible values, tape-measure girths, scaling laws, Jacobian, shape response."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull

from service.body.assets import load_assets
from service.body.definitions import define_measurements
from service.body.template import load_template


@pytest.fixture(scope="module")
def template():
    return load_template()


@pytest.fixture(scope="module")
def reference(small_model):
    return small_model.decode(np.zeros(small_model.k))


@pytest.fixture(scope="module")
def ms(template, reference):
    return define_measurements(template, reference)


def test_mean_body_is_plausible(ms, reference):
    v = ms.evaluate_dict(reference)
    assert 150 < v["height"] < 185
    assert 40 < v["weight"] < 110
    assert 70 < v["chest_girth"] < 130 and 55 < v["waist_girth"] < 120 and 75 < v["hip_girth"] < 130
    assert 0.4 < v["leg_length"] / v["height"] < 0.55
    assert v["shoulder_girth"] > v["chest_girth"]
    assert 25 < v["neck_girth"] < 50 and 40 < v["thigh_girth"] < 80 and 20 < v["upper_arm_girth"] < 45
    assert 40 < v["arm_length"] < 70 and 28 < v["shoulder_width"] < 50


def test_acromion_sits_outside_the_shoulder_joints(template):
    """Biacromial breadth spans the shoulder's lateral corners, beyond the glenohumeral joints; the
    highest vertex above each joint (the old landmark) lay on the trapezius slope, 1-3 cm inside.
    On MakeHuman's base mesh, where the trainer defines the tape."""
    base = load_assets().standing_base_vertices()
    ms = define_measurements(template, base)
    joints = np.array([base[template.joint_groups[f"joint-{s}-shoulder"]].mean(axis=0) for s in "lr"])
    assert np.all(np.abs(ms["shoulder_width"].points(base)[:, 0]) > np.abs(joints[:, 0]))
    assert ms.evaluate_dict(base)["shoulder_width"] > 100 * (joints[0, 0] - joints[1, 0])


@pytest.mark.parametrize("name", ["chest_girth", "waist_girth", "hip_girth", "thigh_girth", "shoulder_girth"])
def test_girth_matches_independent_plane_slice(ms, template, reference, name):
    """trimesh's plane section at the ring's height, the contours nearest the ring, convex hull."""
    m = ms[name]
    ring = m.points(reference)
    height = ring[:, 1].mean()
    mesh = trimesh.Trimesh(reference[: template.body_vertex_count], template.triangles, process=False)
    segments = trimesh.intersections.mesh_plane(mesh, plane_normal=[0, 1, 0], plane_origin=[0, height, 0])
    pts = segments.reshape(-1, 3)[:, [0, 2]]
    ring2 = ring[:, [0, 2]]
    lo, hi = ring2.min(axis=0) - 0.005, ring2.max(axis=0) + 0.005
    pts = pts[np.all((pts > lo) & (pts < hi), axis=1)]
    hull = ConvexHull(pts)
    perimeter = np.linalg.norm(np.diff(pts[np.r_[hull.vertices, hull.vertices[0]]], axis=0), axis=1).sum() * 100
    assert abs(perimeter - ms.evaluate(reference, [name])[0]) < 1.0


def test_scaling_laws(ms, reference):
    base = ms.evaluate_dict(reference)
    scaled = ms.evaluate_dict(reference * 1.1)
    for name, value in base.items():
        expected = value * (1.1**3 if name == "weight" else 1.1)
        assert scaled[name] == pytest.approx(expected, rel=1e-6), name


def test_jacobian_matches_finite_differences(ms, reference):
    """At a generic point (noise breaks the ties of the flat sole, where stature's min is not
    differentiable), central differences agree with the analytic Jacobian."""
    rng = np.random.default_rng(0)
    body = reference + rng.normal(size=reference.shape) * 1e-4
    direction = rng.normal(size=reference.shape) * 1e-3
    jac = ms.dense_jacobian(body)
    eps = 1e-5
    fd = (ms.evaluate(body + eps * direction) - ms.evaluate(body - eps * direction)) / (2 * eps)
    analytic = np.einsum("mvc,vc->m", jac, direction)
    np.testing.assert_allclose(analytic, fd, rtol=2e-2, atol=1e-6)


def test_measurements_follow_shape_changes(ms, reference, template):
    """A waist-only bulge increases the waist girth and leaves stature alone."""
    ring = ms["waist_girth"].points(reference)
    centre = ring.mean(axis=0)
    body = reference.copy()
    near = np.abs(body[:, 1] - centre[1]) < 0.08
    radial = body[near] - centre
    radial[:, 1] = 0
    body[near] += 0.1 * radial * (1 - np.abs(body[near, 1] - centre[1])[:, None] / 0.08)
    before, after = ms.evaluate_dict(reference), ms.evaluate_dict(body)
    assert after["waist_girth"] - before["waist_girth"] > 2.0
    assert abs(after["height"] - before["height"]) < 0.01


def test_rejects_other_topology(ms):
    with pytest.raises(ValueError, match="vertices"):
        ms.evaluate(np.zeros((100, 3)))


def test_definitions_round_trip(ms, tmp_path, reference):
    from service.body.measure import MeasurementSet

    ms.save(tmp_path / "m.npz")
    again = MeasurementSet.load(tmp_path / "m.npz")
    np.testing.assert_array_equal(again.evaluate(reference), ms.evaluate(reference))
    assert again.table() == ms.table()
