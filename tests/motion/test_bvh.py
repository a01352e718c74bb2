"""BVH reader/writer: parsing features, errors with line numbers, units and axes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.geometry import quat
from service.motion import orientation
from service.motion.io.bvh_read import BvhError, BvhLimits, parse_bvh
from service.motion.io.bvh_write import write_bvh
from service.motion.ops import end_site_positions, forward_kinematics, reorient, rest_positions
from service.motion.skeleton import Motion

MOCAP = Path(__file__).resolve().parents[3] / "shared/data/mocap"
needs_mocap = pytest.mark.skipif(not MOCAP.is_dir(), reason=f"mocap test data not found at {MOCAP}")

# Line numbers matter: the error tests below refer to them.
SIMPLE = """\
HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Chest
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.04
0 90 0 0 0 0 0 0 0
1 90 0 90 0 0 0 0 0
"""
FIXED = {"units": "cm", "up": "Y", "forward": "Z"}


def lines_of(text: str) -> list[str]:
    return text.splitlines()


def edit(line: int, new: str | None, text: str = SIMPLE) -> str:
    """Replace (or delete, for None) the 1-based ``line``."""
    rows = lines_of(text)
    rows[line - 1 : line] = [] if new is None else [new]
    return "\n".join(rows) + "\n"


def fk(motion: Motion) -> np.ndarray:
    return forward_kinematics(motion)[0]


@pytest.fixture(scope="module")
def cmu() -> Motion:
    if not MOCAP.is_dir():
        pytest.skip(f"mocap test data not found at {MOCAP}")
    return parse_bvh((MOCAP / "cmu_01_01.bvh").read_bytes())


# --------------------------------------------------------------------------- basics


def test_simple_forward_kinematics_by_hand() -> None:
    m = parse_bvh(SIMPLE, **FIXED)
    assert m.names == ["Hips", "Chest"] and m.parents.tolist() == [-1, 0]
    assert m.frame_time == pytest.approx(0.04) and m.scale == 0.01
    np.testing.assert_allclose(m.offsets, [[0, 0, 0], [0, 0.1, 0]])
    pos, rot = forward_kinematics(m)
    np.testing.assert_allclose(pos[1], [[0.01, 0.9, 0], [-0.09, 0.9, 0]], atol=1e-12)
    tips = end_site_positions(m, pos, rot)
    np.testing.assert_allclose(tips[1][1], [-0.14, 0.9, 0], atol=1e-12)
    np.testing.assert_allclose(rest_positions(m), [[0, 0, 0], [0, 0.1, 0]])


@pytest.mark.parametrize("order", ["XYZ", "ZXY", "YZX", "ZYX"])
def test_any_channel_order_is_intrinsic(order: str) -> None:
    channels = " ".join(f"{a}rotation" for a in order)
    text = edit(5, f"CHANNELS 6 Xposition {channels} Yposition Zposition")
    text = edit(19, "0 10 -20 30 90 0 0 0 0", text)
    m = parse_bvh(text, **FIXED)
    expected = Rotation.from_euler(order, [10, -20, 30], degrees=True).as_quat()
    assert quat.angle(m.rotations[0, 0], expected) < 1e-12
    np.testing.assert_allclose(m.root_positions[0], [0, 0.9, 0])


def test_partial_channels_and_non_root_positions() -> None:
    text = edit(5, "CHANNELS 2 Yposition Zrotation")
    text = edit(9, "CHANNELS 4 Xrotation Xposition Zposition Yposition", text)
    text = edit(19, "90 0 30 1 2 3", text)
    text = edit(20, "80 90 0 4 5 6", text)
    m = parse_bvh(text, **FIXED)
    np.testing.assert_allclose(m.root_positions, [[0, 0.9, 0], [0, 0.8, 0]])
    np.testing.assert_allclose(m.translations[1], [[0.01, 0.03, 0.02], [0.04, 0.06, 0.05]])
    pos = fk(m)
    np.testing.assert_allclose(pos[1, 1], [-0.06, 0.84, 0.05], atol=1e-12)  # Rz(90) (4, 6, 5) cm
    again = parse_bvh(write_bvh(m), **{**FIXED, "units": "m"})
    np.testing.assert_allclose(fk(again), pos, atol=1e-9)


def test_tabs_crlf_scientific_one_frame_bom_blank_lines() -> None:
    text = "\ufeff" + edit(17, "Frames:\t1", edit(20, None))
    text = text.replace("  ", "\t").replace("\n", "\r\n")
    text = text.replace("0 90 0 0 0 0 0 0 0", "\t0.0e0  9.0E+01 0 -0 0 0\t0 0 0  \r\n\r\n")
    m = parse_bvh(text.encode("utf-8"), **FIXED)
    assert m.num_frames == 1
    np.testing.assert_allclose(fk(m), fk(parse_bvh(SIMPLE, **FIXED))[:1])


def test_str_and_bytes_and_names_with_spaces() -> None:
    text = edit(6, "  JOINT Left Upper Arm")
    assert parse_bvh(text, **FIXED).names == ["Hips", "Left Upper Arm"]
    np.testing.assert_array_equal(fk(parse_bvh(text, **FIXED)), fk(parse_bvh(text.encode(), **FIXED)))


def test_deep_chain_does_not_recurse() -> None:
    depth = 1500
    joints = "".join(f"JOINT j{i}\n{{\nOFFSET 0 1 0\nCHANNELS 1 Zrotation\n" for i in range(depth))
    text = (
        "HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\nCHANNELS 3 Xposition Yposition Zposition\n"
        + joints + "}\n" * (depth + 1)
        + "MOTION\nFrames: 1\nFrame Time: 0.1\n" + " ".join(["0"] * (depth + 3)) + "\n"
    )
    m = parse_bvh(text, limits=BvhLimits(max_joints=depth + 1), **FIXED)
    assert m.num_joints == depth + 1
    np.testing.assert_allclose(fk(m)[0, -1], [0, depth * 0.01, 0], atol=1e-9)


def test_write_rejects_what_it_cannot_express() -> None:
    m = parse_bvh(SIMPLE, **FIXED)
    with pytest.raises(ValueError, match="permutation"):
        write_bvh(m, order="XYZX")
    with pytest.raises(ValueError, match="up="):
        write_bvh(m, up="X")
    m.names[1] = "bad\tname"
    with pytest.raises(ValueError, match="joint names"):
        write_bvh(m)


def test_motion_validates_topological_order() -> None:
    with pytest.raises(ValueError, match="topologically"):
        Motion(["a", "b"], np.array([-1, 1]), np.zeros((2, 3)), 0.1, np.zeros((1, 3)), quat.identity((1, 2)))


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("text", "line", "fragment"),
    [
        (edit(15, None), 15, "unbalanced braces"),  # root never closed: found at MOTION
        (edit(15, "}\n}"), 16, "unbalanced braces"),
        (edit(13, None), 15, "expected '}' closing joint 'Hips' (opened at line 2)"),
        (edit(13, "JOINT Neck"), 13, "expected '}' closing the End Site"),
        (edit(20, "1 90 0 90 0 0 0 0"), 20, "expected 9 values"),
        (edit(19, "0 90 0 x 0 0 0 0 0"), 19, "expected a number, found 'x'"),
        (edit(20, "1 90 0 90 0 nan 0 0 0"), 20, "non-finite"),
        (edit(19, "0 90 0 inf 0 0 0 0 0"), 19, "non-finite"),
        (edit(8, "OFFSET 0 ten 0"), 8, "expected a number"),
        (edit(8, "OFFSET 0 nan 0"), 8, "must be finite"),
        (edit(18, "Frame Time: 0"), 18, "frame time must be positive"),
        (edit(18, "Frame Time: -0.1"), 18, "frame time must be positive"),
        (edit(18, "Frame Rate: 30"), 18, "Frame Time"),
        (edit(17, "Frames: 3"), 20, "3 frames declared but only 2"),
        (edit(17, "Frames: 1"), 20, "more data rows"),
        (edit(17, "Frames: two"), 17, "whole number of frames"),
        (edit(15, "}\nROOT Other\n{\nOFFSET 0 0 0\n}"), 16, "several roots"),
        (edit(6, "JOINT Hips"), 6, "named twice (first at line 2)"),
        (edit(9, "CHANNELS 3 Zrotation Wrotation Yrotation"), 9, "unknown channel 'Wrotation'"),
        (edit(9, "CHANNELS 4 Zrotation Xrotation Yrotation"), 10, "declares 4 channels but lists 3"),
        (edit(1, None), 1, "expected 'HIERARCHY'"),
        ("\n".join(lines_of(SIMPLE)[:15]) + "\n", 15, "missing MOTION"),
        (edit(4, "CHANNELS 3 Zrotation Xrotation Yrotation", edit(8, None)), 6, "'Chest' has no OFFSET"),
    ],
)
def test_errors_name_the_line(text: str, line: int, fragment: str) -> None:
    with pytest.raises(BvhError) as caught:
        parse_bvh(text, **FIXED)
    assert caught.value.line == line, str(caught.value)
    assert fragment in str(caught.value)
    assert f"line {line}" in str(caught.value)


def test_limits_are_checked_before_numbers() -> None:
    with pytest.raises(BvhError, match="larger than") as caught:
        parse_bvh(SIMPLE, limits=BvhLimits(max_bytes=100))
    assert caught.value.line is None
    garbage = edit(17, "Frames: 5000000", edit(19, "not numbers at all"))
    with pytest.raises(BvhError, match="exceed the limit") as caught:
        parse_bvh(garbage)
    assert caught.value.line == 17
    with pytest.raises(BvhError, match="more than 1 joints") as caught:
        parse_bvh(SIMPLE, limits=BvhLimits(max_joints=1))
    assert caught.value.line == 6


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="units"):
        parse_bvh(SIMPLE, units="furlong")
    with pytest.raises(ValueError, match="perpendicular"):
        parse_bvh(SIMPLE, up="Y", forward="-Y")
    with pytest.raises(ValueError, match="axis"):
        parse_bvh(SIMPLE, up="W")


# --------------------------------------------------------------------------- real files


@needs_mocap
@pytest.mark.parametrize(
    ("name", "frames", "rest_height"), [("cmu_01_01.bvh", 2752, 1.448), ("cmu_131_01.bvh", 994, 1.370)]
)
def test_cmu_files(name: str, frames: int, rest_height: float) -> None:
    m = parse_bvh((MOCAP / name).read_bytes())
    assert (m.num_joints, m.num_frames) == (31, frames)
    assert m.frame_time == pytest.approx(1 / 120, rel=1e-3)
    assert (m.source_units, m.up_axis, m.forward_axis, m.facing_source) == ("cmu", "+Y", "+Z", "feet")
    assert m.scale == pytest.approx(0.0564, rel=1e-3)
    rest = rest_positions(m)
    tips = np.array([rest[j] + site for j, site in m.end_sites.items()])
    height = np.ptp(np.vstack([rest, tips])[:, 1])
    # CMU rest skeletons stop at the head joint's end site: shorter than the
    # subject (hips are ~1 m high), but well inside the human range.
    assert height == pytest.approx(rest_height, abs=0.01)
    pos = fk(m)
    assert 0.9 < pos[0, 0, 1] < 1.05  # hip height on the first frame
    assert np.all(np.isfinite(pos))
    # The character's left is +X and its toes point +Z.
    assert m.names[2].startswith("Left") and m.names[7].startswith("Right")
    assert rest[2, 0] > 0 > rest[7, 0]
    toe = m.names.index("LeftToeBase") if "LeftToeBase" in m.names else m.names.index("LeftToe")
    assert rest[toe, 2] + m.end_sites[toe][2] > rest[toe - 1, 2] + 0.05


@needs_mocap
def test_sinusoidal_xyz_chain() -> None:
    m = parse_bvh((MOCAP / "sinusoidal.bvh").read_bytes(), units="m")
    assert m.names[:3] == ["base", "child1", "child2"] and m.facing_source == "default"
    raw = np.loadtxt((MOCAP / "sinusoidal.bvh").read_text().split("Frame Time:")[1].splitlines()[1:])
    expected = Rotation.from_euler("XYZ", raw[:, 3:6], degrees=True).as_quat()
    assert np.all(quat.angle(m.rotations[:, 0], expected) < 1e-12)
    np.testing.assert_allclose(m.root_positions, raw[:, :3])


@needs_mocap
@pytest.mark.parametrize("units", ["m", "dm", "cm", "mm", "inch", "cmu"])
def test_round_trip_and_unit_detection(cmu: Motion, units: str) -> None:
    clip = _shorter(cmu)
    again = parse_bvh(write_bvh(clip, units=units))
    assert again.source_units == units
    assert again.names == clip.names
    np.testing.assert_allclose(fk(again), fk(clip), atol=1e-6)


@needs_mocap
def test_units_override(cmu: Motion) -> None:
    m = parse_bvh((MOCAP / "cmu_01_01.bvh").read_bytes(), units="cm")
    assert m.source_units == "cm" and m.scale == 0.01
    np.testing.assert_allclose(m.root_positions[0], cmu.root_positions[0] * 0.01 / cmu.scale)


@needs_mocap
@pytest.mark.parametrize("order", ["XYZ", "YXZ", "ZXY"])
def test_write_orders_and_file(cmu: Motion, order: str, tmp_path: Path) -> None:
    clip = _shorter(cmu)
    text = write_bvh(clip, tmp_path / "clip.bvh", order=order)
    assert (tmp_path / "clip.bvh").read_text() == text
    assert f"CHANNELS 3 {' '.join(a + 'rotation' for a in order)}" in text
    np.testing.assert_allclose(fk(parse_bvh(text)), fk(clip), atol=1e-6)


@needs_mocap
def test_z_up_variant_is_detected_and_gives_same_fk(cmu: Motion) -> None:
    text = write_bvh(cmu, units="cmu", up="Z")
    head = text.split("MOTION")[0]
    assert "OFFSET 1.36306 -0.83929 -1.79463" in head  # LeftUpLeg: Y-up (x, y, z) -> (x, -z, y)
    zup = parse_bvh(text)
    assert (zup.up_axis, zup.forward_axis, zup.source_units) == ("+Z", "-Y", "cmu")
    np.testing.assert_allclose(fk(zup), fk(cmu), atol=1e-5)
    np.testing.assert_allclose(zup.root_positions[0], cmu.root_positions[0], atol=1e-6)


# File axes as (up, forward) seen from canonical: the rotation canonical -> file.
FACINGS = {
    ("+Y", "-Z"): quat.from_axis_angle([0, 1, 0], np.pi),
    ("+Y", "+X"): quat.from_axis_angle([0, 1, 0], np.pi / 2),
    ("+Y", "-X"): quat.from_axis_angle([0, 1, 0], -np.pi / 2),
    ("+Z", "+X"): quat.multiply(
        quat.from_axis_angle([0, 0, 1], np.pi / 2), quat.from_axis_angle([1, 0, 0], np.pi / 2)
    ),
    ("-Y", "+Z"): quat.from_axis_angle([0, 0, 1], np.pi),
}


@needs_mocap
@pytest.mark.parametrize(("axes", "rotation"), FACINGS.items(), ids=[f"{u}{f}" for u, f in FACINGS])
def test_detects_up_and_facing(cmu: Motion, axes: tuple[str, str], rotation: np.ndarray) -> None:
    clip = _shorter(cmu)
    text = write_bvh(reorient(clip, rotation), units="cm")
    m = parse_bvh(text)
    assert (m.up_axis, m.forward_axis, m.source_units, m.facing_source) == (*axes, "cm", "feet")
    np.testing.assert_allclose(fk(m), fk(clip), atol=1e-6)
    overridden = parse_bvh(text, units="cm", up=axes[0], forward=axes[1])
    assert overridden.facing_source == "override"
    np.testing.assert_allclose(fk(overridden), fk(clip), atol=1e-6)


def _shorter(m: Motion, frames: int = 60) -> Motion:
    return Motion(
        names=m.names,
        parents=m.parents,
        offsets=m.offsets,
        frame_time=m.frame_time,
        root_positions=m.root_positions[:frames],
        rotations=m.rotations[:frames],
        end_sites=m.end_sites,
    )


# --------------------------------------------------------------------------- facing fallbacks

STICK = """\
HIERARCHY
ROOT Hips
{{
OFFSET 0 0 0
CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
JOINT {left}Leg
{{ OFFSET {lx} -5 0 CHANNELS 3 Zrotation Yrotation Xrotation
JOINT {left}Foot
{{ OFFSET 0 -40 0 CHANNELS 3 Zrotation Yrotation Xrotation
End Site
{{ OFFSET 0 -45 0 }}
}}
}}
JOINT {right}Leg
{{ OFFSET {rx} -5 0 CHANNELS 3 Zrotation Yrotation Xrotation
JOINT {right}Foot
{{ OFFSET 0 -40 0 CHANNELS 3 Zrotation Yrotation Xrotation
End Site
{{ OFFSET 0 -45 0 }}
}}
}}
JOINT Spine
{{ OFFSET 0 10 0 CHANNELS 3 Zrotation Yrotation Xrotation
JOINT Head
{{ OFFSET 0 50 0 CHANNELS 3 Zrotation Yrotation Xrotation
End Site
{{ OFFSET 0 20 0 }}
}}
JOINT {left}Hand
{{ OFFSET {lx}0 40 0 CHANNELS 3 Zrotation Yrotation Xrotation
End Site
{{ OFFSET 0 0 0 }}
}}
JOINT {right}Hand
{{ OFFSET {rx}0 40 0 CHANNELS 3 Zrotation Yrotation Xrotation
End Site
{{ OFFSET 0 0 0 }}
}}
}}
}}
MOTION
Frames: 1
Frame Time: 0.033333
0 95 0 {zeros}
"""


@pytest.mark.parametrize(
    ("left", "right", "lx", "forward", "source"),
    [
        ("Left", "Right", "1", "+Z", "names"),
        ("L_", "R_", "-1", "-Z", "names"),
        ("A", "B", "1", "+Z", "default"),
    ],
)
def test_facing_without_feet_uses_names(left: str, right: str, lx: str, forward: str, source: str) -> None:
    """Straight stick legs give no toe direction: names decide left and right."""
    rx = "-1" if lx == "1" else "1"
    text = STICK.format(left=left, right=right, lx=lx, rx=rx, zeros=" ".join(["0"] * 27))
    m = parse_bvh(text)
    assert (m.source_units, m.up_axis, m.forward_axis, m.facing_source) == ("cm", "+Y", forward, source)
    rest = rest_positions(m)
    if source == "names":
        assert rest[m.names.index(f"{left}Leg"), 0] > 0  # the character's left ends on +X


@pytest.mark.parametrize(
    ("name", "side"),
    [
        *[(n, "left") for n in ("LeftArm", "LHipJoint", "lShldr", "Bip01 L Thigh", "hand.L")],
        *[(n, "right") for n in ("mixamorig:RightHand", "upperarm_r", "RHipJoint")],
        *[(n, None) for n in ("LowerBack", "Root", "Leg", "Spine")],
    ],
)
def test_side_names(name: str, side: str | None) -> None:
    found = {s for s, pattern in (("left", orientation._LEFT), ("right", orientation._RIGHT)) if pattern.search(name)}
    assert found == ({side} if side else set())
