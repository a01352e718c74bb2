"""Per-frame ground contact on both CMU clips onto bodies 152/48, 190/88 and 170/115 (cm/kg).

Figures are measured on every foot vertex of the body (skinned with the rig's own weights, as the
GLB plays), not on the sole candidates the contact step uses: over the frames with a planted foot,
its lowest point's median height and its lowest vertex's slide per frame; over every frame, the
lowest point of any foot.
"""

from __future__ import annotations

import numpy as np
import pytest

from service.assembly.animate import AnimationOptions, animate_body
from service.assembly.targets import target_from_body
from service.body.assets import BODY_VERTEX_COUNT
from service.geometry import quat
from service.gltf.reader import read_glb_skinned
from service.motion.contact import _hysteresis, footing
from service.motion.io.bvh_read import parse_bvh
from service.motion.match import match_skeleton
from service.motion.retarget import RetargetOptions, retarget
from service.motion.skeleton import children, subtree
from service.motion.skinning import skin_points
from service.rig.rig import load_rig

BODIES = {"152/48": {"height": 152.0, "weight": 48.0}, "190/88": {"height": 190.0, "weight": 88.0},
          "170/115": {"height": 170.0, "weight": 115.0}}
CLIPS = ("cmu_01_01.bvh", "cmu_131_01.bvh")
MEDIAN_LIMIT_M, SLIDE_LIMIT_M, BELOW_LIMIT_M = 0.005, 0.005, -0.005
_CACHE: dict = {}


@pytest.fixture(scope="module")
def bodies(small_model) -> dict[str, np.ndarray]:
    return {name: small_model.decode(small_model.solve(t).weights) for name, t in BODIES.items()}


def foot_vertices(vertices: np.ndarray, rig, target, anatomy) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per foot: rest positions of the body vertices skinned to it and their dense weights."""
    kids = children(target.parents)
    joints = np.asarray(rig.skin_joints[:BODY_VERTEX_COUNT])
    weights = np.asarray(rig.skin_weights[:BODY_VERTEX_COUNT])
    out = []
    for side in ("l", "r"):
        idx = np.flatnonzero(np.isin(joints, subtree(kids, anatomy.chains[f"foot_{side}"].joints[0])).any(axis=1))
        dense = np.zeros((len(idx), len(target.parents)))
        np.add.at(dense, (np.repeat(np.arange(len(idx)), joints.shape[1]), joints[idx].ravel()), weights[idx].ravel())
        out.append((vertices[:BODY_VERTEX_COUNT][idx], dense / dense.sum(axis=1, keepdims=True)))
    return out


def _run(mocap_dir, bodies, clip: str, body: str, contact: bool):
    key = (clip, body, contact)
    if key not in _CACHE:
        motion = parse_bvh((mocap_dir / clip).read_bytes())
        rig = load_rig("game_engine")
        target = target_from_body(bodies[body], rig)
        mapping = match_skeleton(motion, rig.bones, rig.parents, target.rest, target.tails)
        # penetration off: it turns the arms out of the thighs, which the leg IK moves
        result = retarget(motion, mapping, target, RetargetOptions(contact=contact, penetration=False))
        feet = [skin_points(p, w, target.rest, result.world_rotations, result.positions)
                for p, w in foot_vertices(bodies[body], rig, target, mapping.target)]
        _CACHE[key] = (motion, mapping, result, feet)
    return _CACHE[key]


@pytest.mark.slow
@pytest.mark.parametrize("body", list(BODIES))
@pytest.mark.parametrize("clip", CLIPS)
def test_planted_feet_neither_float_nor_slide(mocap_dir, bodies, clip, body):
    _, _, result, feet = _run(mocap_dir, bodies, clip, body, True)
    on = footing(feet, result.contacts)
    _, _, _, feet_off = _run(mocap_dir, bodies, clip, body, False)
    off = footing(feet_off, result.contacts)  # the same contact frames, one lift per clip
    print(f"\n{clip} onto {body}: contact frames {on['contact_share']:.0%}; median lowest "
          f"{on['contact_median_lowest_m'] * 1e3:.2f} mm (off: {off['contact_median_lowest_m'] * 1e3:.1f}), slide max "
          f"{on['contact_slide_max_m'] * 1e3:.2f} p99 {on['contact_slide_p99_m'] * 1e3:.2f} mm (off: "
          f"{off['contact_slide_max_m'] * 1e3:.1f} / {off['contact_slide_p99_m'] * 1e3:.1f}), lowest "
          f"{on['lowest_m'] * 1e3:.2f} mm (off: {off['lowest_m'] * 1e3:.2f})")
    assert on["contact_share"] > 0.5  # walking clips: a foot is down most of the time
    assert abs(on["contact_median_lowest_m"]) <= MEDIAN_LIMIT_M
    assert on["contact_slide_max_m"] <= SLIDE_LIMIT_M
    assert on["lowest_m"] >= BELOW_LIMIT_M
    assert off["contact_median_lowest_m"] > 0.02  # without it the body floats (the source's toe glitch)


@pytest.mark.slow
@pytest.mark.parametrize("clip", CLIPS)
def test_contact_leaves_arms_and_spine_alone(mocap_dir, bodies, clip):
    """Only the legs are constrained: every other joint's world rotation is the same with contact off."""
    _, mapping, on, _ = _run(mocap_dir, bodies, clip, "170/115", True)
    _, _, off, _ = _run(mocap_dir, bodies, clip, "170/115", False)
    rig = load_rig("game_engine")
    kids = children(np.asarray(rig.parents))
    legs = {j for s in ("l", "r") for j in subtree(kids, mapping.target.chains[f"thigh_{s}"].joints[0])}
    others = [j for j in range(len(rig.bones)) if j not in legs]
    assert np.degrees(quat.angle(on.world_rotations[:, others], off.world_rotations[:, others])).max() < 1e-6
    # and the hips only move vertically
    hips = mapping.target.hips
    assert np.abs(on.positions[:, hips, [0, 2]] - off.positions[:, hips, [0, 2]]).max() < 1e-9


def test_hysteresis():
    on = np.array([0, 1, 0, 0, 0, 0, 1, 0], bool)
    off = np.array([1, 0, 0, 1, 0, 0, 0, 1], bool)
    assert _hysteresis(on, off).tolist() == [False, True, True, False, False, False, True, False]


def test_contact_option_in_the_glb(mocap_dir, bodies):
    clip = (mocap_dir / "cmu_131_01.bvh").read_bytes()
    auto = read_glb_skinned(animate_body(bodies["152/48"], "game_engine", clip, AnimationOptions(end=2.0)).data)
    off = read_glb_skinned(animate_body(bodies["152/48"], "game_engine", clip,
                                        AnimationOptions(end=2.0, contact="off")).data)
    assert auto["extras"]["animation"]["contact"] == "auto" and off["extras"]["animation"]["contact"] == "off"
    assert sum(auto["extras"]["animation"]["contact_frames"]) > 0
    with pytest.raises(ValueError):
        animate_body(bodies["152/48"], "game_engine", clip, AnimationOptions(contact="on"))


@pytest.mark.slow
def test_in_place_feet_stay_on_the_floor_without_fighting_the_fixed_root(mocap_dir, bodies):
    """In place the root does not travel, so planted feet glide back: only their height is held."""
    motion = parse_bvh((mocap_dir / "cmu_131_01.bvh").read_bytes())
    rig = load_rig("game_engine")
    target = target_from_body(bodies["170/115"], rig)
    mapping = match_skeleton(motion, rig.bones, rig.parents, target.rest, target.tails)
    options = RetargetOptions(in_place=True, penetration=False)
    result = retarget(motion, mapping, target, options)
    off = retarget(motion, mapping, target, RetargetOptions(in_place=True, contact=False, penetration=False))
    feet = [skin_points(p, w, target.rest, result.world_rotations, result.positions)
            for p, w in foot_vertices(bodies["170/115"], rig, target, mapping.target)]
    figures = footing(feet, result.contacts)
    assert abs(figures["contact_median_lowest_m"]) <= MEDIAN_LIMIT_M and figures["lowest_m"] >= BELOW_LIMIT_M
    assert np.abs(np.diff(result.root_translation[:, [0, 2]], axis=0)).max() < 1e-9
    hips = mapping.target.hips  # the hips keep the source's height path up to the floor offset
    assert np.abs(result.positions[:, hips, [0, 2]] - off.positions[:, hips, [0, 2]]).max() < 1e-9
