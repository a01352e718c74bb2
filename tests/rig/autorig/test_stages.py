"""Auto-rigging stages on simple shapes and on the hm08 base mesh without its rig."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from service.body.assets import BODY_VERTEX_COUNT, load_assets
from service.body.template import load_template
from service.rig.autorig import NoInterior, embed_human
from service.rig.autorig.heat import INFLUENCES, bone_heat, cotangent_laplacian, is_manifold
from service.rig.autorig.medial import interior_graph
from service.rig.autorig.refine import symmetrise
from service.rig.autorig.skeleton import HUMAN, compressed
from service.rig.autorig.transfer import apply_transfer, fit_transfer
from service.rig.autorig.volume import signed_volume


@pytest.fixture(scope="module")
def base():
    return load_assets().standing_base_vertices()[:BODY_VERTEX_COUNT], load_template().triangles


def test_volume_of_a_sphere_and_with_a_hole():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    vol = signed_volume(sphere.vertices, sphere.faces, spacing=0.02)
    inside = (vol.distance > 0).sum() * vol.spacing**3
    assert inside == pytest.approx(sphere.volume, rel=0.03)
    assert vol.sample(np.array([[0.0, 0.0, 0.0]]))[0] == pytest.approx(0.5, abs=0.02)
    # A hole (20 faces removed) misleads the parity along one axis only: the vote still holds.
    holed = signed_volume(sphere.vertices, sphere.faces[20:], spacing=0.02)
    assert np.mean((holed.distance > 0) == (vol.distance > 0)) > 0.995


def test_no_interior_for_an_open_sheet():
    sheet = trimesh.creation.box().vertices[[0, 1, 2, 3]] * [1, 1, 0]
    with pytest.raises(NoInterior):
        interior_graph(signed_volume(sheet, np.array([[0, 1, 2], [1, 3, 2]]), spacing=0.05))


def test_compressed_skeleton_is_pinocchios():
    kept, chains = compressed(HUMAN)
    assert [HUMAN.names[j] for j in kept] == ["hips", "shoulders", "head_top", "hand_tip_l", "toe_l", "hand_tip_r", "toe_r"]
    assert [HUMAN.names[j] for j in chains[2]] == ["upperarm_l", "elbow_l", "wrist_l", "hand_tip_l"]


def test_transfer_round_trip():
    rng = np.random.default_rng(0)
    simple = HUMAN.positions[None] + rng.normal(0, 0.01, (3, len(HUMAN.names), 3))
    points = simple[:, [4, 10, 20]] + [0.01, 0.02, -0.03]
    t = fit_transfer(simple[:1], HUMAN, np.ones(1), points[:1])
    np.testing.assert_allclose(apply_transfer(t, simple[0], HUMAN, 1.0), points[0], atol=1e-12)


def test_embedding_of_the_base_mesh(base):
    vertices, faces = base
    embedded = embed_human(vertices, faces)
    error = np.linalg.norm(embedded.joints - HUMAN.positions, axis=1)
    # The given skeleton is this mesh's rig: the raw embedding (before any fitted offset) lands near it.
    assert np.median(error) < 0.05, dict(zip(HUMAN.names, np.round(error, 3)))
    assert set(embedded.timings) == {"distance_field", "interior_graph", "embedding", "refinement"}
    left, right = embedded.joints[HUMAN.index("elbow_l")], embedded.joints[HUMAN.index("elbow_r")]
    assert left[0] > 0 > right[0]  # left is +x on a mesh facing +Z


def test_bone_heat_weights(base):
    vertices, faces = base
    assert is_manifold(faces)
    lap, mass = cotangent_laplacian(vertices, faces)
    assert abs(lap.sum()) < 1e-6 and mass.diagonal().sum() == pytest.approx(
        trimesh.Trimesh(vertices, faces).area, rel=1e-6)
    embedded = embed_human(vertices, faces)
    chain = [HUMAN.index(n) for n in ("upperarm_l", "elbow_l", "wrist_l", "hand_tip_l")]
    heads, tails = embedded.joints[chain[:-1]], embedded.joints[chain[1:]]
    joints, weights = bone_heat(vertices, faces, heads, tails, embedded.volume)
    assert joints.shape == weights.shape == (len(vertices), INFLUENCES)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-9)
    assert np.all(np.diff(weights, axis=1) <= 1e-12)
    # The elbow's neighbourhood blends the upper arm and the forearm.
    near = np.linalg.norm(vertices - embedded.joints[chain[1]], axis=1) < 0.06
    assert np.all(np.isin(joints[near, 0], [0, 1])) and np.mean(weights[near, 1] > 0.1) > 0.5


def test_symmetrise_mirrors_pairs_and_leaves_a_posed_limb():
    rng = np.random.default_rng(3)
    noisy = HUMAN.positions + rng.normal(0.0, 0.01, HUMAN.positions.shape)
    out = symmetrise(noisy, HUMAN, 0.0, tolerance=0.1)
    mirrored = out[HUMAN.mirror] * [-1.0, 1.0, 1.0]
    np.testing.assert_allclose(out, mirrored, atol=1e-12)  # exact mirror images, midline on x = 0
    # One wrist 30 cm off its mirror image: that arm (its elbow and shoulder joint too) is left alone.
    posed = noisy.copy()
    posed[HUMAN.index("wrist_l"), 1] += 0.3
    out = symmetrise(posed, HUMAN, 0.0, tolerance=0.1)
    for name in ("upperarm_l", "elbow_l", "wrist_l", "hand_tip_l"):
        np.testing.assert_array_equal(out[HUMAN.index(name)], posed[HUMAN.index(name)])
    assert np.allclose(out[HUMAN.index("knee_l")], out[HUMAN.index("knee_r")] * [-1.0, 1.0, 1.0])


def test_refined_base_mesh_is_symmetric_and_reaches_the_tips(base):
    vertices, faces = base
    joints = embed_human(vertices, faces).joints
    np.testing.assert_allclose(joints, joints[HUMAN.mirror] * [-1.0, 1.0, 1.0] + [2 * vertices[:, 0].mean(), 0, 0],
                               atol=1e-9)
    # The leaves reach the hand's and the foot's ends (less the insets), not where the graph stops.
    for leaf, axis, extreme in (("hand_tip_l", 1, vertices[vertices[:, 0] > 0.3, 1].min()),
                                ("toe_l", 2, vertices[vertices[:, 1] < 0.05, 2].max())):
        assert abs(joints[HUMAN.index(leaf), axis] - extreme) < 0.04, (leaf, joints[HUMAN.index(leaf)], extreme)
