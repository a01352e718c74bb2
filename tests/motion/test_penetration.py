"""Arms kept out of the torso and thighs: both CMU clips onto 152/48, 190/88 and 170/115 (cm/kg).

Measured on every forearm and hand vertex that is clear of the torso and thighs at rest (not only
the support points the correction checks): per frame the deepest penetration of either arm into
the torso or thigh solids (`service.motion.penetration`), before (correction off) and after.
"""

from __future__ import annotations

import numpy as np
import pytest

from service.assembly.targets import target_from_body
from service.body.assets import BODY_VERTEX_COUNT
from service.geometry import quat
from service.motion.anatomy import analyse_skeleton
from service.motion.io.bvh_read import parse_bvh
from service.motion.match import match_skeleton
from service.motion.penetration import (_CLEARANCE, _Stack, _probe, _reach_table, _solid_frames, depths,
                                        solid_of)
from service.motion.retarget import RetargetOptions, retarget
from service.motion.skeleton import children, subtree
from service.motion.skinning import skin_points
from service.rig.rig import load_rig

BODIES = {"152/48": {"height": 152.0, "weight": 48.0}, "190/88": {"height": 190.0, "weight": 88.0},
          "170/115": {"height": 170.0, "weight": 115.0}}
P99_LIMIT_M = 0.01  # on 170/115 (the figure); the other bodies are reported


@pytest.fixture(scope="module")
def bodies(small_model) -> dict[str, np.ndarray]:
    return {name: small_model.decode(small_model.solve(t).weights) for name, t in BODIES.items()}


def every_arm_vertex(vertices: np.ndarray, rig, target) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per arm: every forearm and hand vertex clear of the solids at rest, with dense weights."""
    body = vertices[:BODY_VERTEX_COUNT]
    parents = np.asarray(rig.parents)
    anatomy = analyse_skeleton(parents, target.rest, dict(enumerate(target.tails)))
    joints, weights = np.asarray(rig.skin_joints[:BODY_VERTEX_COUNT]), np.asarray(rig.skin_weights[:BODY_VERTEX_COUNT])
    dominant = joints[np.arange(len(joints)), np.argmax(weights, axis=1)]
    kids = children(parents)
    out = []
    for side in ("l", "r"):
        members = np.flatnonzero(np.isin(dominant, subtree(kids, anatomy.chains[f"forearm_{side}"].joints[0])))
        members = members[np.all([s.depth(body[members], 0.01) == 0 for s in target.solids], axis=0)]
        dense = np.zeros((len(members), len(parents)))
        np.add.at(dense, (np.repeat(np.arange(len(members)), joints.shape[1]), joints[members].ravel()),
                  weights[members].ravel())
        out.append((body[members], dense / dense.sum(axis=1, keepdims=True)))
    return out


def _deepest_per_frame(clip, target, arms) -> np.ndarray:
    return np.max([depths(skin_points(p, w, target.rest, clip.world_rotations, clip.positions), clip.world_rotations,
                          clip.positions, target.rest, list(target.solids)).max(axis=1) for p, w in arms], axis=0)


@pytest.mark.slow
@pytest.mark.parametrize("body", list(BODIES))
@pytest.mark.parametrize("clip", ["cmu_01_01.bvh", "cmu_131_01.bvh"])
def test_arm_penetration_before_and_after(mocap_dir, bodies, clip, body):
    motion = parse_bvh((mocap_dir / clip).read_bytes())
    rig = load_rig("game_engine")
    target = target_from_body(bodies[body], rig)
    mapping = match_skeleton(motion, rig.bones, rig.parents, target.rest, target.tails)
    arms = every_arm_vertex(bodies[body], rig, target)
    before = _deepest_per_frame(retarget(motion, mapping, target, RetargetOptions(penetration=False)), target, arms)
    after_clip = retarget(motion, mapping, target, RetargetOptions())
    after = _deepest_per_frame(after_clip, target, arms)
    print(f"\n{clip} onto {body}: arm penetration p99 {np.percentile(before, 99) * 1e3:.1f} -> "
          f"{np.percentile(after, 99) * 1e3:.1f} mm, max {before.max() * 1e3:.1f} -> {after.max() * 1e3:.1f} mm")
    assert np.percentile(after, 99) <= max(np.percentile(before, 99), 0.002)  # never worse
    if body == "170/115":
        assert np.percentile(after, 99) <= P99_LIMIT_M
    assert np.all(np.isfinite(after_clip.rotations))


def test_solid_depth_of_a_cylinder():
    """A cylinder of radius 0.1 about +Y: depth is 0.1 - r inside, 0 outside and past its ends."""
    angle = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    ring = np.stack([0.1 * np.cos(angle), np.zeros_like(angle), 0.1 * np.sin(angle)], axis=1)
    surface = np.concatenate([ring + [0.0, y, 0.0] for y in np.linspace(0.0, 1.0, 41)])
    solid = solid_of(0, np.zeros(3), np.array([0.0, 1.0, 0.0]), surface)
    points = np.array([[0.03, 0.5, 0.0], [0.0, 0.5, -0.08], [0.2, 0.5, 0.0], [0.0, 1.2, 0.0], [0.0, -0.1, 0.0]])
    np.testing.assert_allclose(solid.depth(points), [0.07, 0.02, 0.0, 0.0, 0.0], atol=2e-3)


@pytest.mark.parametrize("clip", ["cmu_01_01.bvh", "cmu_131_01.bvh"])
def test_culled_probe_finds_every_deepest_point(mocap_dir, bodies, clip):
    """The correction's probe skips clusters of arm points it can prove clear of every solid: per
    frame it must report exactly the deepest of all checked points (every point in every solid,
    grown by the clearance), and leave out only frames where none is inside."""
    motion = parse_bvh((mocap_dir / clip).read_bytes())
    rig = load_rig("game_engine")
    target = target_from_body(bodies["170/115"], rig)
    mapping = match_skeleton(motion, rig.bones, rig.parents, target.rest, target.tails)
    clip_ = retarget(motion, mapping, target, RetargetOptions(penetration=False))
    solids = list(target.solids)
    stack = _Stack.of(solids, target.rest, _CLEARANCE)
    for arm in target.arms:
        world, positions = clip_.world_rotations, clip_.positions
        skinned = skin_points(arm.points, arm.weights, target.rest, world, positions)
        every = np.max([s.depth(np.matmul(skinned - positions[:, s.bone, None], quat.to_matrix(world[:, s.bone]))
                                + target.rest[s.bone], _CLEARANCE) for s in solids], axis=0).max(axis=1)
        frames, depth, _, point, _ = _probe(arm, world[:, arm.used], positions[:, arm.used],
                                            *_solid_frames(world, positions, stack), stack,
                                            _reach_table(arm, stack, _CLEARANCE), _CLEARANCE)
        assert np.all(every[np.setdiff1d(np.arange(len(world)), frames)] == 0)
        np.testing.assert_allclose(depth, every[frames], atol=2e-5)
        assert every.max() > 0.01  # the clip does go in
        rows = np.flatnonzero(depth > 0)
        assert np.min(np.linalg.norm(skinned[frames[rows]] - point[rows, None], axis=2), axis=1).max() < 1e-5
