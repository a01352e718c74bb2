"""The built-in clip library: clips that parse, look like human motion and stand on the floor."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from service.cli.motion import clips_command
from service.geometry import quat
from service.motion import synth
from service.motion.io.bvh_read import parse_bvh
from service.motion.library import ClipLibrary, CorruptIndexError, build_library
from service.motion.ops import end_site_positions, forward_kinematics
from service.motion.synth import BUILTIN_IDS


@pytest.fixture(scope="module")
def library(tmp_path_factory) -> ClipLibrary:
    d = tmp_path_factory.mktemp("clips")
    build_library(d)
    return ClipLibrary(d)


@pytest.fixture(scope="module")
def parsed(library) -> dict:
    out = {}
    for entry in library.list():
        motion = parse_bvh(library.get(entry["id"]))
        pos, rot = forward_kinematics(motion)
        out[entry["id"]] = (motion, pos, rot, end_site_positions(motion, pos, rot))
    return out


def _foot_points(motion, pos, rot, ends, side: str) -> np.ndarray:
    """Ball, toe tip and heel of one foot: [F, 3, 3]."""
    j = {n: i for i, n in enumerate(motion.names)}
    ankle = j[f"{side}Foot"]
    heel = pos[:, ankle] + quat.rotate(rot[:, ankle], synth.HEEL)
    return np.stack([pos[:, j[f"{side}ToeBase"]], ends[j[f"{side}ToeBase"]], heel], axis=1)


def test_lists_builtin_clips(library):
    entries = library.list()
    assert [e["id"] for e in entries][:5] == list(BUILTIN_IDS)
    assert len(entries) >= 5
    for e in entries:
        assert set(e) >= {"id", "name", "duration_s", "fps", "joints", "frames"}
        assert e["fps"] == 30.0 and 20 <= e["joints"] <= 25 and 2.0 <= e["duration_s"] <= 5.0
        assert e["frames"] == round(e["duration_s"] * e["fps"])
        assert e["builtin"]


def test_clips_parse_in_the_canonical_frame(parsed):
    for cid, (motion, pos, *_rest) in parsed.items():
        assert motion.source_units == "m" and motion.up_axis == "+Y" and motion.forward_axis == "+Z", cid
        assert np.allclose(motion.axis_rotation, quat.identity()), cid
        assert 0.85 < motion.root_positions[0, 1] < 1.0, cid  # hips ~0.95 m
        assert np.all(np.isfinite(pos)), cid


def test_feet_reach_and_never_sink_into_the_floor(parsed):
    for cid, (motion, pos, rot, ends) in parsed.items():
        for side in ("Left", "Right"):
            points = _foot_points(motion, pos, rot, ends, side)
            lowest = points[..., 1].min(axis=1)  # [F]
            assert lowest.min() > -0.01, f"{cid}: {side} foot {lowest.min():.3f} m below the floor"
            assert lowest.min() < 0.01, f"{cid}: {side} foot never reaches the floor"
            planted = lowest < 0.005
            ball = points[:, 0, [0, 2]]
            both = planted[1:] & planted[:-1] & (points[1:, 0, 1] < 0.005) & (points[:-1, 0, 1] < 0.005)
            speed = np.linalg.norm(np.diff(ball, axis=0), axis=1) * 30.0
            assert speed[both].max(initial=0.0) < 0.05, f"{cid}: the planted {side} foot slides"


def test_gaits_alternate_legs_and_counter_swing_arms(parsed):
    for cid in ("walk", "run"):
        motion, pos, rot, ends = parsed[cid]
        j = {n: i for i, n in enumerate(motion.names)}
        rel = pos[:, :, 2] - pos[:, :1, 2]  # forward offset from the pelvis
        left_leg, right_leg = rel[:, j["LeftFoot"]], rel[:, j["RightFoot"]]
        assert np.corrcoef(left_leg, right_leg)[0, 1] < -0.5, cid
        left_hand = ends[j["LeftHand"]][:, 2] - pos[:, 0, 2]
        right_hand = ends[j["RightHand"]][:, 2] - pos[:, 0, 2]
        assert np.corrcoef(left_hand, right_leg)[0, 1] > 0.5, f"{cid}: left arm must swing with the right leg"
        assert np.corrcoef(right_hand, left_leg)[0, 1] > 0.5, cid
        assert pos[-1, 0, 2] - pos[0, 0, 2] > 2.0, f"{cid}: moves forwards (+Z)"
    walk = parsed["walk"]
    lowest = np.minimum(*(_foot_points(*walk, s)[..., 1].min(axis=1) for s in ("Left", "Right")))
    assert lowest.max() < 0.01, "walking always has a foot on the floor"
    run = parsed["run"]
    lowest = np.minimum(*(_foot_points(*run, s)[..., 1].min(axis=1) for s in ("Left", "Right")))
    assert lowest.max() > 0.03, "running has flight phases"
    jump = parsed["jump"]
    assert jump[1][:, 0, 1].max() > jump[1][0, 0, 1] + 0.15, "the jump leaves the floor"


def test_looping_clips_wrap_smoothly(library, parsed):
    for e in library.list():
        if not e["loop"]:
            continue
        motion = parsed[e["id"]][0]
        rot = motion.rotations[:, 1:]  # all but the root (its yaw is part of the pose too, but it travels)
        step = quat.angle(rot[1:], rot[:-1]).max()
        wrap = quat.angle(rot[0], rot[-1]).max()
        assert wrap < 1.5 * step + 1e-6, f"{e['id']}: last frame does not lead into the first"


def test_build_is_deterministic(tmp_path, library):
    build_library(tmp_path)
    for cid in BUILTIN_IDS:
        assert (tmp_path / f"{cid}.bvh").read_bytes() == library.get(cid)


def test_auto_build_and_unknown_ids(tmp_path):
    lib = ClipLibrary(tmp_path / "lib")
    assert lib.ids()[:5] == list(BUILTIN_IDS)
    for bad in ("nope", "../walk", "", "WALK", "walk.bvh"):
        with pytest.raises(KeyError):
            lib.get(bad)


def test_import_validates_and_reports(tmp_path, library, mocap_dir):
    src = tmp_path / "src"
    src.mkdir()
    shutil.copy(mocap_dir / "cmu_01_01.bvh", src / "CMU 01_01.bvh")
    (src / "walk.bvh").write_bytes(library.get("walk"))  # a built-in id: renamed
    text = library.get("idle").decode().splitlines()
    text[5] = "  OFFSET 0 zero 0"
    (src / "broken.bvh").write_text("\n".join(text) + "\n")
    (src / "notes.txt").write_text("not a clip")
    lib = ClipLibrary(tmp_path / "lib")
    reports = {r["file"].rsplit("/", 1)[-1]: r for r in lib.import_dir(src)}
    assert set(reports) == {"CMU 01_01.bvh", "walk.bvh", "broken.bvh"}
    assert reports["broken.bvh"]["status"] == "invalid" and reports["broken.bvh"]["line"] == 6
    assert "line 6" in reports["broken.bvh"]["error"]
    assert reports["CMU 01_01.bvh"] == {**reports["CMU 01_01.bvh"], "status": "imported", "id": "cmu-01_01"}
    assert reports["walk.bvh"]["id"] == "walk-1"
    entries = {e["id"]: e for e in lib.list()}
    assert entries["cmu-01_01"]["frames"] == 2752 and entries["cmu-01_01"]["joints"] == 31
    assert not entries["cmu-01_01"]["builtin"] and entries["walk"]["builtin"]
    assert lib.get("cmu-01_01") == (mocap_dir / "cmu_01_01.bvh").read_bytes()
    again = {r["file"].rsplit("/", 1)[-1]: r["status"] for r in lib.import_dir(src)}
    assert again == {"CMU 01_01.bvh": "unchanged", "walk.bvh": "unchanged", "broken.bvh": "invalid"}


def test_clips_command(tmp_path, capsys, library):
    lib_dir = str(tmp_path / "lib")
    assert clips_command("build", None, lib_dir) == 0
    out = capsys.readouterr().out
    assert all(cid in out for cid in BUILTIN_IDS)
    assert clips_command("list", None, lib_dir) == 0
    assert clips_command("import", None, lib_dir) == 2
    assert clips_command("import", str(tmp_path / "missing"), lib_dir) == 2
    src = tmp_path / "src"
    src.mkdir()
    (src / "bad.bvh").write_text("HIERARCHY\nROOT Hips\n{\n")
    assert clips_command("import", str(src), lib_dir) == 1
    assert "bad.bvh" in capsys.readouterr().err
    (src / "bad.bvh").unlink()
    (src / "good.bvh").write_bytes(library.get("jump"))
    assert clips_command("import", str(src), lib_dir) == 0
    assert "good" in ClipLibrary(lib_dir).ids()
    assert clips_command("frobnicate", None, lib_dir) == 2


def test_read_only_library_serves_what_is_there(tmp_path, library, monkeypatch):
    lib_dir = tmp_path / "ro"
    lib_dir.mkdir()
    (lib_dir / "walk.bvh").write_bytes(library.get("walk"))
    lib = ClipLibrary(lib_dir)

    def refuse(self):
        raise PermissionError("read-only file system")

    monkeypatch.setattr(ClipLibrary, "build", refuse)
    assert lib.ids() == ["walk"] and lib.get("walk") == library.get("walk")


@pytest.mark.parametrize("corrupt", ['{"cmu-01_01": {"name": "trunc', "[]", '{"walk": 3}', "\xff\xfe junk"])
def test_corrupt_index_is_reported_and_never_overwritten(tmp_path, library, mocap_dir, capsys, corrupt):
    """A corrupt library.json used to read as {}: the next write kept only the new entries."""
    lib_dir = tmp_path / "lib"
    src = tmp_path / "src"
    src.mkdir()
    shutil.copy(mocap_dir / "cmu_01_01.bvh", src / "CMU 01_01.bvh")
    ClipLibrary(lib_dir).import_dir(src)
    index = lib_dir / "library.json"
    index.write_bytes(corrupt.encode("latin-1"))
    lib = ClipLibrary(lib_dir)
    (src / "more.bvh").write_bytes(library.get("jump"))
    for action in (lib.list, lib.build, lambda: lib.import_dir(src)):
        with pytest.raises(CorruptIndexError, match="library.json") as caught:
            action()
        assert caught.value.path == index
    assert not (lib_dir / "more.bvh").exists()
    assert clips_command("list", None, str(lib_dir)) == 2
    assert str(index) in capsys.readouterr().err
    assert index.read_bytes() == corrupt.encode("latin-1")  # nothing rewrote it
