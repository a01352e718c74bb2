"""Retargeting CMU clips onto three very different bodies, measured on the EMITTED glTF.

Every figure comes from forward kinematics of the GLB that `animate_body` wrote (node TRS and
animation channels as a viewer reads them), compared with forward kinematics of the source BVH at
the same instants. Clips are cut to their first 20 s (600 frames at 30 fps) to keep this fast.
"""

from __future__ import annotations

import io
import re

import numpy as np
import pytest

from gltf_validator import assert_valid
from service.assembly.animate import MAX_NPZ_FRAMES, AnimationOptions, animate_body
from service.assembly.targets import RigAnalysisError, target_from_body
from service.errors import InputRejected
from service.gltf.reader import forward_kinematics_glb, read_glb_skinned
from service.geometry import quat
from service.motion.anatomy import MatchError
from service.motion.io.bvh_read import BvhError, parse_bvh
from service.motion.match import match_skeleton
from service.motion.ops import forward_kinematics
from service.motion.retarget import RetargetOptions, retarget
from service.rig.rig import load_rig

BODIES = {
    "short_light": {"height": 150.0, "weight": 45.0},
    "tall": {"height": 190.0, "weight": 80.0},
    "heavy": {"height": 170.0, "weight": 120.0},
}
SECONDS = 20.0
FPS = 30.0
SOURCE_FPS = 120.0
# game_engine bone -> (source bone per clip); left/right filled in below.
TARGET_BONES = {
    "upperarm": ("upperarm_{s}", "lowerarm_{s}"),
    "forearm": ("lowerarm_{s}", "hand_{s}"),
    "thigh": ("thigh_{s}", "calf_{s}"),
    "shin": ("calf_{s}", "foot_{s}"),
    "spine": ("spine_01", "spine_03"),
    "spine_lower": ("spine_01", "spine_02"),
    "spine_upper": ("spine_02", "spine_03"),
}
SOURCE_BONES = {
    "cmu_01_01.bvh": {
        "upperarm": ("{S}Arm", "{S}ForeArm"), "forearm": ("{S}ForeArm", "{S}Hand"),
        "thigh": ("{S}UpLeg", "{S}Leg"), "shin": ("{S}Leg", "{S}Foot"), "spine": ("LowerBack", "Spine1"),
        "spine_lower": ("LowerBack", "Spine"), "spine_upper": ("Spine", "Spine1"),
    },
    "cmu_131_01.bvh": {
        "upperarm": ("{S}Shoulder", "{S}Elbow"), "forearm": ("{S}Elbow", "{S}Wrist"),
        "thigh": ("{S}Hip", "{S}Knee"), "shin": ("{S}Knee", "{S}Ankle"), "spine": ("lowerback", "Chest2"),
        "spine_lower": ("lowerback", "Chest"), "spine_upper": ("Chest", "Chest2"),
    },
}
CALIBRATION_FRAME = {"cmu_01_01.bvh": True, "cmu_131_01.bvh": False}
MEAN_LIMIT_DEG, P99_LIMIT_DEG = 2.0, 5.0
FLOOR_TOLERANCE_M = 0.01
MAX_SPEED_DEG_S = 2000.0

_CACHE: dict = {}


@pytest.fixture(scope="module")
def bodies(small_model) -> dict[str, np.ndarray]:
    return {name: small_model.decode(small_model.solve(targets).weights) for name, targets in BODIES.items()}


def _clip(mocap_dir, clip: str) -> bytes:
    return (mocap_dir / clip).read_bytes()


def _animated(mocap_dir, bodies, clip: str, body: str) -> bytes:
    key = (clip, body)
    if key not in _CACHE:
        # contact "off": the leg angles exactly as the source's (with contact the legs are the IK's,
        # measured in test_contact.py)
        result = animate_body(bodies[body], "game_engine", _clip(mocap_dir, clip),
                              AnimationOptions(end=SECONDS, contact="off"))
        _CACHE[key] = result
    return _CACHE[key]


def _pairs(clip: str):
    for bone, (a, b) in TARGET_BONES.items():
        sides = ("l", "r") if "{s}" in a else ("",)
        for s in sides:
            side_word = {"l": "Left", "r": "Right", "": ""}[s]
            sa, sb = (n.format(S=side_word) for n in SOURCE_BONES[clip][bone])
            yield f"{bone}_{s}" if s else bone, (a.format(s=s), b.format(s=s)), (sa, sb)


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _glb_world(skeleton: dict) -> tuple[np.ndarray, np.ndarray]:
    """World rotations [F, J, 4] and positions [F, J, 3] from the GLB's sampled local poses."""
    animation = skeleton["animation"]
    local_t, local_r = animation["translations"], animation["rotations"]
    parents = skeleton["parents"]
    frames, count = local_r.shape[:2]
    rot = np.empty((frames, count, 4))
    pos = np.empty((frames, count, 3))
    for j in range(count):
        p = parents[j]
        if p < 0:
            rot[:, j], pos[:, j] = local_r[:, j], local_t[:, j]
        else:
            rot[:, j] = quat.multiply(rot[:, p], local_r[:, j])
            pos[:, j] = pos[:, p] + quat.rotate(rot[:, p], local_t[:, j])
    return rot, pos


def _lowest_skinned_y(skeleton: dict) -> float:
    """Lowest vertex height over the clip, skinned from the GLB's own weights and bind matrices."""
    rot, pos = _glb_world(skeleton)
    ibm = skeleton["inverse_bind_matrices"]  # pure translations here
    bind = -ibm[:, :3, 3]
    r1 = quat.to_matrix(rot)[:, :, 1, :]  # [F, J, 3]
    # y of joint j applied to v: pos_j.y + r1_j . (v - bind_j) = A_j . [v, 1]
    a = np.concatenate([r1, (pos[..., 1] - np.einsum("fjc,jc->fj", r1, bind))[..., None]], axis=-1)
    vertices = skeleton["positions"]
    dense = np.zeros((len(vertices), rot.shape[1]))
    np.add.at(dense, (np.repeat(np.arange(len(vertices)), 4), skeleton["skin_joints"].ravel()),
              skeleton["skin_weights"].ravel())
    used = np.flatnonzero(dense.any(axis=0))
    homogeneous = np.concatenate([vertices, np.ones((len(vertices), 1))], axis=1)
    m = np.einsum("vj,vc->jcv", dense[:, used], homogeneous).reshape(4 * len(used), -1)
    return float((a[:, used].reshape(len(a), -1) @ m).min())


@pytest.mark.parametrize("body", list(BODIES))
@pytest.mark.parametrize("clip", list(SOURCE_BONES))
def test_emitted_animation_follows_the_source(mocap_dir, bodies, clip, body):
    result = _animated(mocap_dir, bodies, clip, body)
    data = result.data
    skeleton = read_glb_skinned(data)
    names = skeleton["joint_names"]
    extras = skeleton["extras"]["animation"]
    assert extras["skipped_calibration_frame"] == CALIBRATION_FRAME[clip]
    times = skeleton["animation"]["times"]
    motion = parse_bvh(_clip(mocap_dir, clip))
    first = 1 if CALIBRATION_FRAME[clip] else 0
    seconds = min(SECONDS, (motion.num_frames - 1 - first) / SOURCE_FPS)
    assert result.frames == len(times) == int(np.floor(seconds * FPS + 1e-6)) + 1
    assert times[0] == 0.0 and abs(times[-1] - result.duration_s) < 1e-4

    # Bone directions: emitted glTF vs source BVH at the same instants.
    fk = forward_kinematics_glb(data)
    frames = first + np.rint(times * SOURCE_FPS).astype(int)
    src_pos, _ = forward_kinematics(motion)
    src_pos = src_pos[frames]
    figures = {}
    for label, (ta, tb), (sa, sb) in _pairs(clip):
        t_dir = fk[:, names.index(tb)] - fk[:, names.index(ta)]
        s_dir = src_pos[:, motion.names.index(sb)] - src_pos[:, motion.names.index(sa)]
        angles = _angles(t_dir, s_dir)
        figures[label] = (float(angles.mean()), float(np.percentile(angles, 99)))
    print(f"\n{clip} onto {body}: " + ", ".join(f"{k} {m:.3f}/{p:.3f}" for k, (m, p) in figures.items()))
    for label, (mean, p99) in figures.items():
        assert mean <= MEAN_LIMIT_DEG and p99 <= P99_LIMIT_DEG, (label, mean, p99)

    # No NaN, unit quaternions, no flips.
    for channel in skeleton["animation"]["channels"]:
        values = channel["values"]
        assert np.all(np.isfinite(values))
        if channel["path"] == "rotation":
            assert np.abs(np.linalg.norm(values, axis=1) - 1.0).max() < 1e-5
    # Angular speed: under the limit on every joint, unless the source joint itself turns faster
    # (cmu_131_01's right wrist flicks 130 deg in 1/15 s around source frame 236); then no faster.
    local = skeleton["animation"]["rotations"]
    speed = (np.degrees(quat.angle(local[:-1], local[1:])) / np.diff(times)[:, None]).max(axis=0)
    src_local = motion.rotations[frames]
    src_speed = (np.degrees(quat.angle(src_local[:-1], src_local[1:])) / np.diff(times)[:, None]).max(axis=0)
    for j, name in enumerate(names):
        source = result.mapping.get(name)
        allowed = MAX_SPEED_DEG_S
        if source is not None:
            allowed = max(allowed, 1.05 * src_speed[motion.names.index(source)])
        assert speed[j] < allowed, (name, speed[j], source)
    fastest = int(np.argmax(speed))
    print(f"  fastest joint {names[fastest]} {speed[fastest]:.0f} deg/s (its source joint: "
          f"{src_speed[motion.names.index(result.mapping[names[fastest]])]:.0f} deg/s)")

    # Lowest skinned point over the clip on the floor.
    lowest = _lowest_skinned_y(skeleton)
    print(f"  lowest skinned point over the clip: {lowest * 100:.3f} cm")
    assert abs(lowest) <= FLOOR_TOLERANCE_M


def test_glb_is_valid(mocap_dir, bodies):
    assert_valid(_animated(mocap_dir, bodies, "cmu_01_01.bvh", "short_light").data)


def test_meaningless_names_give_the_same_animation(mocap_dir, bodies, tmp_path):
    text = (mocap_dir / "cmu_131_01.bvh").read_text()
    counter = iter(range(1000))
    anonymous = re.sub(r"^(\s*(?:ROOT|JOINT)\s+)(.+?)\s*$", lambda m: f"{m.group(1)}n{next(counter) * 37 % 101}",
                       text, flags=re.MULTILINE)
    path = tmp_path / "anonymous.bvh"
    path.write_text(anonymous)
    options = AnimationOptions(end=4.0)
    original = animate_body(bodies["tall"], "game_engine", text.encode(), options)
    renamed = animate_body(bodies["tall"], "game_engine", path.read_bytes(), options)
    index = {n: i for i, n in enumerate(parse_bvh(text).names)}
    anon_names = parse_bvh(path.read_bytes()).names
    assert {t: (s and anon_names[index[s]]) for t, s in original.mapping.items()} == renamed.mapping
    np.testing.assert_allclose(forward_kinematics_glb(renamed.data), forward_kinematics_glb(original.data), atol=1e-6)


def test_npz_poses(mocap_dir, bodies):
    options = AnimationOptions(end=3.0, format="npz")
    result = animate_body(bodies["heavy"], "game_engine", _clip(mocap_dir, "cmu_131_01.bvh"), options)
    assert result.media_type == "application/x-npz" and result.frames == 91
    npz = np.load(io.BytesIO(result.data))
    assert npz["vertices"].shape == (91, 13380, 3) and npz["vertices"].dtype == np.float32
    assert npz["joints"].shape == (91, 53, 3) and list(npz["joint_names"])[:2] == ["Root", "pelvis"]
    np.testing.assert_allclose(npz["times"], np.arange(91) / 30.0)
    assert abs(float(npz["vertices"][..., 1].min())) <= FLOOR_TOLERANCE_M
    glb = animate_body(bodies["heavy"], "game_engine", _clip(mocap_dir, "cmu_131_01.bvh"), AnimationOptions(end=3.0))
    np.testing.assert_allclose(npz["joints"], forward_kinematics_glb(glb.data), atol=1e-4)


def test_time_range_rate_and_in_place(mocap_dir, bodies):
    clip = _clip(mocap_dir, "cmu_131_01.bvh")
    options = AnimationOptions(fps=60.0, start=1.0, end=3.0, in_place=True)
    result = animate_body(bodies["tall"], "game_engine", clip, options)
    assert result.frames == 121 and result.fps == 60.0 and abs(result.duration_s - 2.0) < 1e-9
    skeleton = read_glb_skinned(result.data)
    root = next(c for c in skeleton["animation"]["channels"] if c["path"] == "translation")
    assert root["joint"] == 0
    assert np.ptp(root["values"][:, [0, 2]], axis=0).max() < 1e-6  # no horizontal root motion
    moving = animate_body(bodies["tall"], "game_engine", clip, AnimationOptions(fps=60.0, start=1.0, end=3.0))
    root = next(c for c in read_glb_skinned(moving.data)["animation"]["channels"] if c["path"] == "translation")
    assert np.ptp(root["values"][:, [0, 2]], axis=0).max() > 0.05
    fingers = [c for c in skeleton["animation"]["channels"] if skeleton["joint_names"][c["joint"]].startswith("index")]
    assert not fingers  # unmatched joints carry no channel: they keep their rest pose


def test_progress_and_errors(mocap_dir, bodies):
    seen: list[float] = []
    animate_body(bodies["short_light"], "game_engine", _clip(mocap_dir, "cmu_131_01.bvh"), AnimationOptions(end=1.0),
                 progress=seen.append)
    assert seen[0] == 0.0 and seen[-1] == 1.0 and seen == sorted(seen)
    vertices = bodies["short_light"]
    with pytest.raises(BvhError):
        animate_body(vertices, "game_engine", b"HIERARCHY\nROOT x\n{\n", AnimationOptions())
    with pytest.raises(MatchError):
        animate_body(vertices, "game_engine", _clip(mocap_dir, "sinusoidal.bvh"), AnimationOptions())
    clip = _clip(mocap_dir, "cmu_131_01.bvh")
    for bad in (AnimationOptions(format="fbx"), AnimationOptions(fps=0.0), AnimationOptions(start=100.0),
                AnimationOptions(start=2.0, end=1.0), AnimationOptions(format="npz", fps=MAX_NPZ_FRAMES)):
        with pytest.raises(ValueError):
            animate_body(vertices, "game_engine", clip, bad)


@pytest.mark.parametrize("rig_name", ["default", "mixamo", "cmu_mb"])
def test_other_rigs(mocap_dir, bodies, rig_name):
    """Twist-split bones (default) and other hierarchies follow the source bones too."""
    motion = parse_bvh(_clip(mocap_dir, "cmu_131_01.bvh"))
    rig = load_rig(rig_name)
    target = target_from_body(bodies["heavy"], rig)
    mapping = match_skeleton(motion, rig.bones, rig.parents, target.rest, target.tails)
    raw = RetargetOptions(fps=None, end=4.0, contact=False, penetration=False)
    clip = retarget(motion, mapping, target, raw)
    src_pos, _ = forward_kinematics(motion)
    src_pos = src_pos[: len(clip.times)]
    for role in ("upperarm_l", "forearm_r", "thigh_l", "shin_r", "spine"):
        t_chain, s_chain = mapping.target.chains[role].joints, mapping.source.chains[role].joints
        angles = _angles(clip.positions[:, t_chain[-1]] - clip.positions[:, t_chain[0]],
                         src_pos[:, s_chain[-1]] - src_pos[:, s_chain[0]])
        assert angles.mean() < 1.0 and angles.max() < 3.0, (rig_name, role, angles.mean(), angles.max())
    assert np.abs(np.linalg.norm(clip.rotations, axis=-1) - 1).max() < 1e-9


def test_elbows_and_knees_bend_as_hinges(mocap_dir, bodies):
    """CMU elbows and knees have one degree of freedom: the rig's must turn about its own rest
    hinge (no twist at the joint), which the rest correction's hinge alignment guarantees."""
    motion = parse_bvh(_clip(mocap_dir, "cmu_01_01.bvh"))
    rig = load_rig("game_engine")
    target = target_from_body(bodies["short_light"], rig)
    mapping = match_skeleton(motion, rig.bones, rig.parents, target.rest, target.tails)
    clip = retarget(motion, mapping, target, RetargetOptions(end=SECONDS))
    for upper, lower, end in (("upperarm_l", "lowerarm_l", "hand_l"), ("thigh_r", "calf_r", "foot_r")):
        a, b, c = (rig.index(n) for n in (upper, lower, end))
        hinge = np.cross(target.rest[b] - target.rest[a], target.rest[c] - target.rest[b])
        hinge /= np.linalg.norm(hinge)
        local = quat.multiply(quat.conjugate(clip.world_rotations[:, a]), clip.world_rotations[:, b])
        bent = quat.angle(quat.identity(), local) > np.radians(10)
        axes = local[bent, :3] / np.linalg.norm(local[bent, :3], axis=1, keepdims=True)
        assert np.degrees(np.arccos(np.clip(np.abs(axes @ hinge), 0, 1))).max() < 1.0, upper


def test_bad_input_is_input_rejected_and_a_broken_rig_is_not(mocap_dir, bodies):
    """Client mistakes are `InputRejected` (a 4xx); the server's own rig failing its analysis on a
    body is a defect: it used to be swallowed (the sole points silently dropped), now it raises."""
    assert issubclass(BvhError, InputRejected) and issubclass(MatchError, InputRejected)
    clip = _clip(mocap_dir, "cmu_131_01.bvh")
    for bad in (AnimationOptions(format="fbx"), AnimationOptions(start=100.0), AnimationOptions(start=2.0, end=1.0)):
        with pytest.raises(InputRejected):
            animate_body(bodies["tall"], "game_engine", clip, bad)
    collapsed = np.zeros_like(bodies["tall"])  # every joint on one point: no biped to find
    with pytest.raises(RigAnalysisError, match="game_engine") as caught:
        target_from_body(collapsed, "game_engine")
    assert not isinstance(caught.value, ValueError)
    assert isinstance(caught.value.__cause__, MatchError)
    target = target_from_body(bodies["tall"], "game_engine")
    assert target.sole_points is not None and len(target.sole_points) > 10
