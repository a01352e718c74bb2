"""Skeleton matching: graph + rest geometry, never names (CMU MotionBuilder and 3ds Max files)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from service.body.assets import load_assets
from service.cli.motion import match_command
from service.motion.anatomy import MatchError, analyse_skeleton
from service.motion.io.bvh_read import parse_bvh
from service.motion.match import match_skeleton
from service.motion.ops import rest_positions
from service.rig.rig import RIG_NAMES, load_rig

# game_engine joint -> source joint, for the two CMU conventions.
EXPECTED = {
    "cmu_01_01.bvh": {
        "pelvis": "Hips", "spine_01": "LowerBack", "spine_02": "Spine", "spine_03": "Spine1",
        "neck_01": "Neck1", "head": "Head",
        "clavicle_l": "LeftShoulder", "upperarm_l": "LeftArm", "lowerarm_l": "LeftForeArm", "hand_l": "LeftHand",
        "clavicle_r": "RightShoulder", "upperarm_r": "RightArm", "lowerarm_r": "RightForeArm", "hand_r": "RightHand",
        "thigh_l": "LeftUpLeg", "calf_l": "LeftLeg", "foot_l": "LeftFoot", "ball_l": "LeftToeBase",
        "thigh_r": "RightUpLeg", "calf_r": "RightLeg", "foot_r": "RightFoot", "ball_r": "RightToeBase",
        "Root": None, "index_01_l": None, "thumb_03_r": None,
    },
    "cmu_131_01.bvh": {
        "pelvis": "Hips", "spine_01": "lowerback", "spine_02": "Chest", "spine_03": "Chest2",
        "neck_01": "lowerneck", "head": "Head",
        "clavicle_l": "LeftCollar", "upperarm_l": "LeftShoulder", "lowerarm_l": "LeftElbow", "hand_l": "LeftWrist",
        "clavicle_r": "RightCollar", "upperarm_r": "RightShoulder", "lowerarm_r": "RightElbow", "hand_r": "RightWrist",
        "thigh_l": "LeftHip", "calf_l": "LeftKnee", "foot_l": "LeftAnkle", "ball_l": "LeftToe",
        "thigh_r": "RightHip", "calf_r": "RightKnee", "foot_r": "RightAnkle", "ball_r": "RightToe",
        "Root": None, "middle_02_l": None,
    },
}
CLIPS = tuple(EXPECTED)
_JOINT_LINE = re.compile(r"^(\s*(?:ROOT|JOINT)\s+)(.+?)\s*$", re.MULTILINE)


@pytest.fixture(scope="module")
def reference_body() -> np.ndarray:
    return load_assets().standing_base_vertices()


def _match(motion, rig_name: str, body: np.ndarray):
    rig = load_rig(rig_name)
    return match_skeleton(motion, rig.bones, rig.parents, rig.heads(body), rig.tails(body))


def renamed(text: str, rename) -> str:
    """BVH text with every joint name replaced by `rename(index, name)`."""
    counter = iter(range(10_000))
    return _JOINT_LINE.sub(lambda m: m.group(1) + rename(next(counter), m.group(2)), text)


def _by_index(mapping) -> dict[str, int | None]:
    return {t: (None if s is None else mapping.source_names.index(s)) for t, s in mapping.joints.items()}


@pytest.mark.parametrize("clip", CLIPS)
def test_cmu_conventions_map_onto_game_engine(mocap_dir, reference_body, clip):
    mapping = _match(parse_bvh((mocap_dir / clip).read_bytes()), "game_engine", reference_body)
    for target, source in EXPECTED[clip].items():
        assert mapping.joints[target] == source, (target, mapping.joints[target], source)
    assert mapping.roles["pelvis"] == "hips" and mapping.roles["spine_03"] == "chest"
    assert mapping.roles["lowerarm_l"] == "forearm_l" and mapping.roles["calf_r"] == "shin_r"


@pytest.mark.parametrize("clip", CLIPS)
def test_meaningless_names_give_the_same_mapping(mocap_dir, reference_body, tmp_path, clip):
    text = (mocap_dir / clip).read_text()
    path = tmp_path / "renamed.bvh"
    path.write_text(renamed(text, lambda i, name: f"j{(i * 7919) % 10007:05d}"))
    original = _match(parse_bvh(text), "game_engine", reference_body)
    anonymous = _match(parse_bvh(path.read_bytes()), "game_engine", reference_body)
    assert anonymous.source_names != original.source_names
    assert _by_index(anonymous) == _by_index(original)
    assert not any(anonymous.confirmed.values())  # no alias can confirm a meaningless name


def test_left_and_right_come_from_geometry_not_names(mocap_dir, reference_body):
    """Swap every Left/Right in the names: the mapping still follows the +X = left geometry."""
    text = (mocap_dir / "cmu_01_01.bvh").read_text()
    swap = {"Left": "Right", "Right": "Left", "L": "R", "R": "L"}

    def mirror(i, name):
        return re.sub(r"Left|Right|^L|^R", lambda m: swap[m.group(0)], name)

    original = _match(parse_bvh(text), "game_engine", reference_body)
    mirrored = _match(parse_bvh(renamed(text, mirror)), "game_engine", reference_body)
    assert mirrored.joints["upperarm_l"] == "RightArm" and mirrored.joints["thigh_r"] == "LeftUpLeg"
    assert _by_index(mirrored) == _by_index(original)


@pytest.mark.parametrize("rig_name", RIG_NAMES)
@pytest.mark.parametrize("clip", CLIPS)
def test_every_rig_gets_every_limb(mocap_dir, reference_body, rig_name, clip):
    mapping = _match(parse_bvh((mocap_dir / clip).read_bytes()), rig_name, reference_body)
    for side in "lr":
        for role in ("upperarm", "forearm", "thigh", "shin", "hand", "foot"):
            owners = mapping.target.chains[f"{role}_{side}"].owners
            assert owners and all(mapping.joints[mapping.target_names[j]] for j in owners), (rig_name, role, side)
    assert mapping.joints[mapping.target_names[mapping.target.hips]] == "Hips"


def test_twist_split_bones_share_one_source_bone(mocap_dir, reference_body):
    """MakeHuman's default rig splits arms and legs in two bones each: both follow one CMU bone."""
    mapping = _match(parse_bvh((mocap_dir / "cmu_01_01.bvh").read_bytes()), "default", reference_body)
    chains = mapping.target_chains()
    assert chains["upperarm_l"] == ["upperarm01.L", "upperarm02.L", "lowerarm01.L"]
    assert chains["forearm_l"] == ["lowerarm01.L", "lowerarm02.L", "wrist.L"]
    assert chains["thigh_r"] == ["upperleg01.R", "upperleg02.R", "lowerleg01.R"]
    assert mapping.joints["upperarm01.L"] == mapping.joints["upperarm02.L"] == "LeftArm"
    assert mapping.joints["lowerleg01.R"] == mapping.joints["lowerleg02.R"] == "RightLeg"
    assert mapping.joints["head"] == "Head" and mapping.joints["jaw"] is None


def test_minimal_skeleton_without_end_sites_or_clavicles(reference_body):
    """A hand-written biped: no clavicles, no hip bones, no end sites, no fingers."""
    joints = [  # name, parent, offset (m)
        ("a", None, (0, 0.95, 0)), ("b", "a", (0, 0.25, 0)), ("c", "b", (0, 0.25, 0)), ("d", "c", (0, 0.12, 0)),
        ("e", "c", (0.2, 0, 0)), ("f", "e", (0.28, 0, 0)), ("g", "f", (0.25, 0, 0)), ("h", "g", (0.08, 0, 0)),
        ("i", "c", (-0.2, 0, 0)), ("k", "i", (-0.28, 0, 0)), ("m", "k", (-0.25, 0, 0)), ("n", "m", (-0.08, 0, 0)),
        ("o", "a", (0.1, -0.05, 0)), ("p", "o", (0, -0.42, 0)), ("q", "p", (0, -0.42, 0)), ("s", "q", (0, -0.06, 0.14)),
        ("t", "a", (-0.1, -0.05, 0)), ("u", "t", (0, -0.42, 0)), ("v", "u", (0, -0.42, 0)),
        ("w", "v", (0, -0.06, 0.14)),
    ]
    motion = parse_bvh(_bvh_text(joints), units="m")
    mapping = _match(motion, "game_engine", reference_body)
    expected = {"pelvis": "a", "spine_03": "c", "head": "d", "upperarm_l": "e", "lowerarm_l": "f", "hand_l": "g",
                "upperarm_r": "i", "thigh_l": "o", "calf_l": "p", "foot_l": "q", "thigh_r": "t", "foot_r": "v"}
    for target, source in expected.items():
        assert mapping.joints[target] == source, (target, mapping.joints[target])
    assert mapping.joints["clavicle_l"] is None  # the source has no clavicle: it stays at rest


def _bvh_text(joints) -> str:
    children: dict[str | None, list] = {}
    for name, parent, offset in joints:
        children.setdefault(parent, []).append((name, offset))
    lines = ["HIERARCHY"]

    def emit(name, offset, depth, root):
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if root else 'JOINT'} {name}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {offset[0]} {offset[1]} {offset[2]}")
        lines.append(f"{pad}  CHANNELS {6 if root else 3} " + ("Xposition Yposition Zposition " if root else "")
                     + "Zrotation Xrotation Yrotation")
        for child, child_offset in children.get(name, []):
            emit(child, child_offset, depth + 1, False)
        lines.append(pad + "}")

    (root, offset), = children[None]
    emit(root, (0, 0, 0), 0, True)
    width = 6 + 3 * (len(joints) - 1)
    lines += ["MOTION", "Frames: 2", "Frame Time: 0.0333333"]
    lines += [" ".join(["0", "0.95", "0"] + ["0"] * (width - 3))] * 2
    return "\n".join(lines) + "\n"


def test_not_a_biped(mocap_dir):
    motion = parse_bvh((mocap_dir / "sinusoidal.bvh").read_bytes())
    with pytest.raises(MatchError):
        analyse_skeleton(motion.parents, rest_positions(motion))
    assert issubclass(MatchError, ValueError)


def test_analysis_is_kept_by_content(reference_body):
    """The rig on a body is analysed by the target, then by the match: the second call hands back
    the first's (read-only) result for an equal skeleton, a new one for a moved joint."""
    rig = load_rig("game_engine")
    heads, tails = rig.heads(reference_body), rig.tails(reference_body)
    first = analyse_skeleton(rig.parents, heads, dict(enumerate(tails)))
    assert analyse_skeleton(list(rig.parents), heads.copy(), dict(enumerate(tails.copy()))) is first
    with pytest.raises(ValueError):
        first.rest[0, 0] = 1.0
    heads[0, 0] += 1e-9  # the caller's arrays stay its own: changing one is another skeleton
    moved = analyse_skeleton(rig.parents, heads, dict(enumerate(tails)))
    assert moved is not first and moved.rest[0, 0] == heads[0, 0] and first.rest[0, 0] != heads[0, 0]
    assert {r: c.joints for r, c in moved.chains.items()} == {r: c.joints for r, c in first.chains.items()}
    with pytest.raises(MatchError):  # failures are not kept: every call raises
        analyse_skeleton(rig.parents, np.zeros_like(heads))
    with pytest.raises(MatchError):
        analyse_skeleton(rig.parents, np.zeros_like(heads))


def test_match_command_prints_the_mapping(mocap_dir):
    text = match_command(str(mocap_dir / "cmu_131_01.bvh"), "game_engine")
    assert "rig game_engine: 53 joints" in text
    assert re.search(r"^upperarm_l\s+upperarm_l\s+LeftShoulder", text, re.MULTILINE)
    assert re.search(r"^\s+thigh_r\s+RightHip > RightKnee", text, re.MULTILINE)
    assert "unmatched target joints" in text and "source chains:" in text
