"""Motion benchmark: BVH parse, skeleton match, retarget speed and end-to-end animation, one core.

`run(model_path, mocap_dir)` is called by `bench/run.py` (section `motion`); it can also run on
its own: `python -m bench.motion [--model DIR] [--mocap DIR]`. Retarget speed is measured at the
source rate (every frame retargeted, fps=None) and at the default 30 fps output; "frames/s"
counts retargeted frames, excluding glTF writing. Quality figures (bone direction error on the
emitted GLB, floor contact) are measured too, so the speed never comes at their expense.
"""

from __future__ import annotations

import argparse
import io
import json
import time
from pathlib import Path

import numpy as np

CLIPS = ("cmu_01_01.bvh", "cmu_131_01.bvh")
RIG = "game_engine"
# target bone (game_engine) -> source bone, per clip convention
_BONES = {
    "cmu_01_01.bvh": {("upperarm_l", "lowerarm_l"): ("LeftArm", "LeftForeArm"),
                      ("lowerarm_r", "hand_r"): ("RightForeArm", "RightHand"),
                      ("thigh_l", "calf_l"): ("LeftUpLeg", "LeftLeg"), ("calf_r", "foot_r"): ("RightLeg", "RightFoot"),
                      ("spine_01", "spine_03"): ("LowerBack", "Spine1")},
    "cmu_131_01.bvh": {("upperarm_l", "lowerarm_l"): ("LeftShoulder", "LeftElbow"),
                       ("lowerarm_r", "hand_r"): ("RightElbow", "RightWrist"),
                       ("thigh_l", "calf_l"): ("LeftHip", "LeftKnee"),
                       ("calf_r", "foot_r"): ("RightKnee", "RightAnkle"),
                       ("spine_01", "spine_03"): ("lowerback", "Chest2")},
}

# hips and chest joints per clip, for the trunk chord (informative)
_TRUNK = {"cmu_01_01.bvh": ("Hips", "Spine1"), "cmu_131_01.bvh": ("Hips", "Chest2")}


def _best(fn, repeats: int) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def _vertices(model_path: str | None) -> tuple[np.ndarray, str]:
    if model_path:
        try:
            from service.body.model import BodyModel

            model = BodyModel.load(model_path)
            return model.decode(np.zeros(model.k)), f"mean body of {model_path}"
        except (OSError, ValueError, KeyError):
            pass
    from service.body.assets import load_assets

    return load_assets().standing_base_vertices(), "MakeHuman base mesh"


def _direction_error(data: bytes, motion, clip: str, first: int) -> dict:
    from service.gltf.reader import forward_kinematics_glb, read_glb_skinned
    from service.motion.ops import forward_kinematics

    skeleton = read_glb_skinned(data)
    names, times = skeleton["joint_names"], skeleton["animation"]["times"]
    fk = forward_kinematics_glb(data)
    src, _ = forward_kinematics(motion)
    src = src[first + np.rint(times / motion.frame_time).astype(int)]
    angles = []
    for (ta, tb), (sa, sb) in _BONES[clip].items():
        t = fk[:, names.index(tb)] - fk[:, names.index(ta)]
        s = src[:, motion.names.index(sb)] - src[:, motion.names.index(sa)]
        cos = np.sum(t * s, -1) / np.linalg.norm(t, axis=-1) / np.linalg.norm(s, axis=-1)
        angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    angles = np.concatenate(angles)
    hips, chest = _TRUNK[clip]
    t = fk[:, names.index("spine_03")] - fk[:, names.index("pelvis")]
    s = src[:, motion.names.index(chest)] - src[:, motion.names.index(hips)]
    cos = np.sum(t * s, -1) / np.linalg.norm(t, axis=-1) / np.linalg.norm(s, axis=-1)
    trunk = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    return {"bone_angle_mean_deg": float(angles.mean()), "bone_angle_p99_deg": float(np.percentile(angles, 99)),
            # Not a bone: the rig's pelvis bone (hip centre -> lumbar spine) has no CMU counterpart.
            "hips_to_chest_chord_mean_deg": float(trunk.mean())}


def _clip_figures(vertices: np.ndarray, path: Path, repeats: int) -> dict:
    from service.assembly.animate import AnimationOptions, animate_body
    from service.motion.io.bvh_read import parse_bvh
    from service.motion.match import match_skeleton
    from service.assembly.targets import target_from_body
    from service.motion.retarget import RetargetOptions, retarget
    from service.rig.rig import load_rig

    data = path.read_bytes()
    parse_s, motion = _best(lambda: parse_bvh(data), repeats)
    rig = load_rig(RIG)
    target_s, target = _best(lambda: target_from_body(vertices, rig), repeats)
    match_s, mapping = _best(lambda: match_skeleton(motion, rig.bones, rig.parents, target.rest, target.tails), repeats)
    native_s, native = _best(lambda: retarget(motion, mapping, target, RetargetOptions(fps=None)), repeats)
    out30_s, out30 = _best(lambda: retarget(motion, mapping, target, RetargetOptions()), repeats)
    glb_s, glb = _best(lambda: animate_body(vertices, RIG, data, AnimationOptions()), max(1, repeats // 2))
    npz_opts = AnimationOptions(end=min(10.0, native.times[-1]), format="npz")
    npz_s, npz = _best(lambda: animate_body(vertices, RIG, data, npz_opts), 1)
    first = 1 if native.skipped_tpose else 0
    return {
        "source_frames": motion.num_frames,
        "source_joints": motion.num_joints,
        "target_joints": len(target.names),
        "parse_ms": parse_s * 1e3,
        "parse_frames_per_s": motion.num_frames / parse_s,
        "target_from_body_ms": target_s * 1e3,
        "match_ms": match_s * 1e3,
        "retarget_native_frames": len(native.times),
        "retarget_native_ms": native_s * 1e3,
        "retarget_native_frames_per_s": len(native.times) / native_s,
        "retarget_30fps_frames": len(out30.times),
        "retarget_30fps_ms": out30_s * 1e3,
        "retarget_30fps_output_frames_per_s": len(out30.times) / out30_s,
        "retarget_30fps_source_frames_per_s": (motion.num_frames - first) / out30_s,
        "animate_glb_ms": glb_s * 1e3,
        "animate_glb_bytes": len(glb.data),
        "animate_npz_10s_ms": npz_s * 1e3,
        "animate_npz_10s_bytes": len(npz.data),
        "skipped_calibration_frame": bool(native.skipped_tpose),
        "root_scale": native.scale,
        "lowest_vertex_first_10s_cm": 100.0 * float(np.load(io.BytesIO(npz.data))["vertices"][..., 1].min()),
        **_direction_error(glb.data, motion, path.name, first),
    }


def run(model_path: str | None, mocap_dir: str | Path, repeats: int = 5) -> dict:
    """Figures per clip (see module doc), on one core."""
    from threadpoolctl import threadpool_limits

    vertices, body = _vertices(model_path)
    results: dict = {"body": body, "rig": RIG}
    with threadpool_limits(1):
        for clip in CLIPS:
            path = Path(mocap_dir) / clip
            if path.is_file():
                results[clip.removesuffix(".bvh")] = _clip_figures(vertices, path, repeats)
        results["parse_100k_frames"] = _parse_long(Path(mocap_dir) / CLIPS[0])
    return results


def _parse_long(path: Path, frames: int = 100_000) -> dict:
    """Parse time of a 100,000-frame file of the 31-joint CMU skeleton (its motion rows repeated).
    That file is 72 MB, over the reader's default 64 MiB limit, which is raised for this figure."""
    from service.motion.io.bvh_read import BvhLimits, parse_bvh

    text = path.read_text()
    head, motion = text.split("MOTION", 1)
    rows = [r for r in motion.strip().splitlines()[2:] if r.strip()]
    body = "\n".join((rows * (frames // len(rows) + 1))[:frames])
    frame_time = motion.strip().splitlines()[1]
    data = f"{head}MOTION\nFrames: {frames}\n{frame_time}\n{body}\n".encode()
    limits = BvhLimits(max_bytes=len(data) + 1)
    seconds, motion_out = _best(lambda: parse_bvh(data, limits=limits), 3)
    return {"frames": motion_out.num_frames, "joints": motion_out.num_joints, "megabytes": round(len(data) / 1e6, 1),
            "seconds": seconds}


def main() -> int:
    root = Path(__file__).resolve().parents[1]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(root / "model_store" / "default"))
    p.add_argument("--mocap", default=str(root.parent / "shared" / "data" / "mocap"))
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    print(json.dumps(run(args.model, args.mocap, args.repeats), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
