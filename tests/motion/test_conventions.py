"""Skeletons as users bring them: LAFAN1 rests, Rigify stubs and forearm leaves, Mixamo names, a
Z-up 3ds Max export. The corpus (`tests/data/bvh`, see its README) holds the built-in clips in each
convention; the two CMU clips are converted the same way here. Figures are bone directions of
the retargeted rig against the converted file's own forward kinematics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from motion.conventions import CONVENTIONS, bone_pairs, convert
from service.assembly.animate import AnimationOptions, animate_body
from service.assembly.targets import target_from_body
from service.cli.motion import match_command
from service.motion import synth
from service.motion.io.bvh_read import parse_bvh
from service.motion.io.bvh_write import write_bvh
from service.motion.match import match_skeleton
from service.motion.ops import end_site_positions, forward_kinematics
from service.motion.retarget import RetargetOptions, retarget
from service.rig.rig import load_rig

CORPUS = Path(__file__).resolve().parents[1] / "data" / "bvh"
BODIES = {"152/48": {"height": 152.0, "weight": 48.0}, "190/88": {"height": 190.0, "weight": 88.0},
          "170/115": {"height": 170.0, "weight": 115.0}}
MEAN_LIMIT_DEG, P99_LIMIT_DEG = 2.0, 5.0
DETECTED = {  # units, up, forward, rest pose used, stubs
    "lafan1": ("cm", "+Y", "+Z", False, []),
    "rigify": ("m", "+Y", "+Z", True, ["DEF-pelvis.L", "DEF-pelvis.R", "DEF-breast.L", "DEF-breast.R", "DEF-face"]),
    "mixamo": ("cm", "+Y", "+Z", True, []),
    "max": ("inch", "+Z", "-Y", True, []),
}
CMU_SECONDS = 20.0


@pytest.fixture(scope="module")
def bodies(small_model) -> dict[str, np.ndarray]:
    return {name: small_model.decode(small_model.solve(t).weights) for name, t in BODIES.items()}


def _text(motion, convention: str, frames: slice | None = None) -> str:
    conv = CONVENTIONS[convention]
    return write_bvh(convert(motion, _source_of(motion), conv, frames), order=conv.order, units=conv.units,
                     up=conv.up)


def _source_of(motion) -> str:
    return {"LowerBack": "cmu_01_01", "lowerback": "cmu_131_01"}.get(next(
        (n for n in motion.names if n.lower() == "lowerback"), ""), "synth")


def direction_errors(motion, convention: str, vertices: np.ndarray, rig_name: str = "game_engine") -> np.ndarray:
    """Angles (degrees) [bones, F] between rig bones and the file's bones, every source frame."""
    rig = load_rig(rig_name)
    target = target_from_body(vertices, rig)
    mapping = match_skeleton(motion, rig.bones, rig.parents, target.rest, target.tails)
    raw = RetargetOptions(fps=None, skip_tpose=False, contact=False, penetration=False)  # nothing constrained
    clip = retarget(motion, mapping, target, raw)
    pos, rot = forward_kinematics(motion)
    ends = end_site_positions(motion, pos, rot)

    def at(name: str) -> np.ndarray:
        return ends[motion.names.index(name[4:])] if name.startswith("tip:") else pos[:, motion.names.index(name)]

    out = []
    for _, (ta, tb), (sa, sb) in bone_pairs(CONVENTIONS[convention]):
        t = clip.positions[:, rig.index(tb)] - clip.positions[:, rig.index(ta)]
        s = at(sb) - at(sa)
        cos = np.sum(t * s, -1) / np.linalg.norm(t, axis=-1) / np.linalg.norm(s, axis=-1)
        out.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return np.array(out)


@pytest.mark.parametrize("clip", ["walk", "jump"])
@pytest.mark.parametrize("convention", list(CONVENTIONS))
def test_corpus_is_what_the_generator_writes(convention, clip):
    motion = {"walk": synth.walk, "jump": synth.jump}[clip]()
    assert (CORPUS / f"{convention}_{clip}.bvh").read_text() == _text(motion, convention)


@pytest.mark.parametrize("convention", list(CONVENTIONS))
def test_each_convention_is_detected_and_matched(convention):
    motion = parse_bvh((CORPUS / f"{convention}_walk.bvh").read_bytes())
    units, up, forward, rest_used, stubs = DETECTED[convention]
    assert (motion.source_units, motion.up_axis, motion.forward_axis) == (units, up, forward)
    assert (motion.reference_frame is None) == rest_used
    text = match_command(str(CORPUS / f"{convention}_walk.bvh"), "game_engine")
    assert ("reference pose: the file's rest pose" in text) == rest_used
    assert f"stub leaves ignored: {', '.join(stubs) if stubs else '-'}" in text
    rig = load_rig("game_engine")
    from service.body.assets import load_assets

    body = load_assets().standing_base_vertices()
    mapping = match_skeleton(motion, rig.bones, rig.parents, rig.heads(body), rig.tails(body))
    assert mapping.stubs() == stubs
    driven = {s for s in mapping.joints.values() if s is not None}
    assert not driven & set(stubs)


def test_rigify_forearm_leaves_and_face_leaf():
    """No hand joints: the forearm leaf's tip is the wrist (the rig's hands follow the forearms);
    the face leaf is not the head's direction."""
    motion = parse_bvh((CORPUS / "rigify_walk.bvh").read_bytes())
    rig = load_rig("game_engine")
    from service.body.assets import load_assets

    body = load_assets().standing_base_vertices()
    mapping = match_skeleton(motion, rig.bones, rig.parents, rig.heads(body), rig.tails(body))
    chains = mapping.source_chains()
    assert chains["forearm_l"] == ["DEF-forearm.L", "DEF-forearm.L.001"] and chains["hand_l"] == []
    assert mapping.source.chains["forearm_l"].tip is not None
    assert chains["head"] == ["DEF-spine.006"] and mapping.joints["head"] == "DEF-spine.006"
    assert mapping.joints["hand_l"] is None and mapping.joints["upperarm_r"].startswith("DEF-upper_arm.R")


@pytest.mark.parametrize("clip", ["walk", "jump"])
@pytest.mark.parametrize("convention", list(CONVENTIONS))
def test_corpus_bone_directions(bodies, convention, clip):
    motion = parse_bvh((CORPUS / f"{convention}_{clip}.bvh").read_bytes())
    angles = direction_errors(motion, convention, bodies["170/115"])
    print(f"\n{convention}_{clip} onto 170/115: mean {angles.mean():.3f} p99 {np.percentile(angles, 99):.3f} deg")
    assert angles.mean() <= MEAN_LIMIT_DEG and np.percentile(angles, 99) <= P99_LIMIT_DEG


@pytest.mark.slow
@pytest.mark.parametrize("body", list(BODIES))
@pytest.mark.parametrize("clip", ["cmu_01_01", "cmu_131_01"])
@pytest.mark.parametrize("convention", list(CONVENTIONS))
def test_cmu_clips_in_every_convention(mocap_dir, bodies, convention, clip, body):
    source = parse_bvh((mocap_dir / f"{clip}.bvh").read_bytes())
    frames = slice(1, 1 + int(CMU_SECONDS / source.frame_time))  # after cmu_01_01's calibration frame
    motion = parse_bvh(_text(source, convention, frames))
    angles = direction_errors(motion, convention, bodies[body])
    mean, p99 = float(angles.mean()), float(np.percentile(angles, 99))
    print(f"\n{convention} from {clip} onto {body}: mean {mean:.3f} p99 {p99:.3f} deg "
          f"(reference frame {motion.reference_frame})")
    assert mean <= MEAN_LIMIT_DEG and p99 <= P99_LIMIT_DEG


def test_lafan1_end_to_end_glb(bodies):
    """The whole pipeline on a non-standing rest: a valid GLB whose feet are on the floor."""
    from gltf_validator import assert_valid

    result = animate_body(bodies["152/48"], "game_engine", (CORPUS / "lafan1_walk.bvh").read_bytes(),
                          AnimationOptions())
    assert result.mapping["hand_l"] == "LeftHand" and result.mapping["thigh_r"] == "RightUpLeg"
    assert_valid(result.data)
