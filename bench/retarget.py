"""Retargeting benchmark: speed with ground contact on and off, and the figures of issue 12.

`run(model_path, mocap_dir)` is called by `bench/run.py` (section `retarget`); on its own:
`python -m bench.retarget [--model DIR] [--mocap DIR]`. For both CMU clips onto bodies 152/48,
190/88 and 170/115 (cm/kg, solved by the model): output frames per second on one core at 30 fps
(best of `repeats`, CPU time). The issue's figure is the retarget itself: `retarget(motion, mapping, target,
options)` on a parsed clip, its skeleton match and the rig placed on the body, exactly the call an
animation job makes (`service.assembly.animate`: contact "auto" is `RetargetOptions()`, the
default here), with nothing constrained, contact and leg IK on, and contact plus the arms kept out
of the body (the default). `job_frames_per_s` adds what the job computes before it per request
(the rig on the body, `target_from_body`, and the match): everything from parsed clip and body
vertices to the frames, short of parsing the BVH and encoding the GLB; `fixed_ms` splits it
into what a dataset sequence pays once per body and per window: the rig on the body, the match
(its skeleton analyses are kept by content, so a clip's and a body's are computed once) and the
retarget of a 240-frame window. Then the contact figures on
every foot vertex (median lowest point of planted feet, their slide per frame, the lowest point
over the clip); arm penetration into torso and thighs before and after; and bone directions per
skeleton convention (the clips converted by the test corpus's converter, nothing constrained).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CLIPS = ("cmu_01_01", "cmu_131_01")
BODIES = {"152/48": (152.0, 48.0), "190/88": (190.0, 88.0), "170/115": (170.0, 115.0)}
RIG = "game_engine"
WINDOW = 240  # output frames of a dataset sequence's window (`bench.dataset`)


def _best(fn, repeats: int) -> tuple[float, object]:
    """Best of `repeats` CPU times of this process (one thread): on the shared machine, wall time
    also counts the other tenants' work (steal), which CPU time does not."""
    best, out = np.inf, None
    for _ in range(repeats):
        start = time.process_time()
        out = fn()
        best = min(best, time.process_time() - start)
    return best, out


def _clip_body(motion, vertices: np.ndarray, repeats: int) -> dict:
    from service.assembly.targets import target_from_body
    from service.motion.contact import footing
    from service.motion.skinning import skin_points
    from service.motion.match import match_skeleton
    from service.motion.retarget import RetargetOptions, retarget
    from service.rig.rig import load_rig

    rig = load_rig(RIG)

    def job():  # as `animate_body` does, from the parsed clip on
        target = target_from_body(vertices, rig)
        mapping = match_skeleton(motion, target.names, target.parents, target.rest, target.tails)
        return retarget(motion, mapping, target, RetargetOptions())

    job_s, _ = _best(job, repeats)
    target_s, target = _best(lambda: target_from_body(vertices, rig), repeats)
    match_s, mapping = _best(lambda: match_skeleton(motion, rig.bones, rig.parents, target.rest, target.tails), repeats)
    window_s, _ = _best(lambda: retarget(motion, mapping, target, RetargetOptions(end=(WINDOW - 1) / 30.0)), repeats)
    full_s, full = _best(lambda: retarget(motion, mapping, target, RetargetOptions()), repeats)
    on_s, on = _best(lambda: retarget(motion, mapping, target, RetargetOptions(penetration=False)), repeats)
    off_s, off = _best(lambda: retarget(motion, mapping, target, RetargetOptions(contact=False, penetration=False)),
                       repeats)
    sys.path.insert(0, str(ROOT / "tests"))
    from motion.test_contact import foot_vertices  # the contact tests' measure, so both report the same

    feet = foot_vertices(vertices, rig, target, mapping.target)
    figures = {}
    for name, clip in (("contact_on", on), ("contact_off", off)):
        skinned = [skin_points(p, w, target.rest, clip.world_rotations, clip.positions) for p, w in feet]
        figures[name] = {(k[:-2] + "_mm" if k.endswith("_m") else k): (v * 1e3 if k.endswith("_m") else v)
                         for k, v in footing(skinned, on.contacts).items()}
    def moved(roles: tuple[str, ...], a_clip, b_clip) -> np.ndarray:  # bone direction change, degrees
        out = []
        for role in (f"{r}_{s}" for r in roles for s in ("l", "r")):
            a, b = mapping.target.chains[role].joints[0], mapping.target.chains[role].joints[-1]
            d_a, d_b = (c.positions[:, b] - c.positions[:, a] for c in (a_clip, b_clip))
            cos = np.sum(d_a * d_b, -1) / np.linalg.norm(d_a, axis=-1) / np.linalg.norm(d_b, axis=-1)
            out.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
        return np.concatenate(out)

    legs, arms = moved(("thigh", "shin"), on, off), moved(("upperarm", "forearm"), full, on)
    frames = len(on.times)
    return {"output_frames": frames, "contact_on_frames_per_s": frames / on_s,
            "contact_off_frames_per_s": frames / off_s,
            "contact_and_penetration_on_frames_per_s": frames / full_s, "job_frames_per_s": frames / job_s,
            "fixed_ms": {"target_from_body": target_s * 1e3, "match_skeleton": match_s * 1e3,
                         f"retarget_{WINDOW}_frames": window_s * 1e3},
            **figures, "leg_bones_moved_by_ik_mean_deg": float(legs.mean()),
            "leg_bones_moved_by_ik_p99_deg": float(np.percentile(legs, 99)),
            "arm_bones_moved_out_of_the_body_mean_deg": float(arms.mean()),
            "arm_bones_moved_out_of_the_body_p99_deg": float(np.percentile(arms, 99)),
            **_penetration(vertices, rig, target, off, full)}


def _penetration(vertices: np.ndarray, rig, target, before, after) -> dict:
    """p99 and max over frames of the deepest forearm / hand vertex in the torso or thighs (mm)."""
    sys.path.insert(0, str(ROOT / "tests"))
    from motion.test_penetration import _deepest_per_frame, every_arm_vertex

    arms = every_arm_vertex(vertices, rig, target)
    out = {}
    for name, clip in (("before", before), ("after", after)):
        deepest = _deepest_per_frame(clip, target, arms)
        out[f"arm_penetration_{name}_p99_mm"] = float(np.percentile(deepest, 99) * 1e3)
        out[f"arm_penetration_{name}_max_mm"] = float(deepest.max() * 1e3)
    return out


def _conventions(motion, clip: str, vertices: np.ndarray) -> dict:
    sys.path.insert(0, str(ROOT / "tests"))
    from motion.conventions import CONVENTIONS, convert
    from motion.test_conventions import direction_errors
    from service.motion.io.bvh_read import parse_bvh
    from service.motion.io.bvh_write import write_bvh

    out = {}
    frames = slice(1, 1 + int(20.0 / motion.frame_time))
    for name, conv in CONVENTIONS.items():
        text = write_bvh(convert(motion, clip, conv, frames), order=conv.order, units=conv.units, up=conv.up)
        converted = parse_bvh(text)
        angles = direction_errors(converted, name, vertices)
        out[name] = {"bone_angle_mean_deg": float(angles.mean()),
                     "bone_angle_p99_deg": float(np.percentile(angles, 99)),
                     "reference_frame": converted.reference_frame}
    return out


def run(model_path: str, mocap_dir: str | Path, repeats: int = 5) -> dict:
    from threadpoolctl import threadpool_limits

    from service.body.model import BodyModel
    from service.motion.io.bvh_read import parse_bvh

    model = BodyModel.load(model_path)
    bodies = {name: model.decode(model.solve({"height": h, "weight": w}).weights) for name, (h, w) in BODIES.items()}
    results: dict = {"rig": RIG, "fps": 30.0, "note": "one core, CPU time; timings on a shared machine are noisy"}
    with threadpool_limits(1):
        for clip in CLIPS:
            path = Path(mocap_dir) / f"{clip}.bvh"
            if not path.is_file():
                continue
            motion = parse_bvh(path.read_bytes())
            results[clip] = {body: _clip_body(motion, v, repeats) for body, v in bodies.items()}
            results[clip]["conventions_onto_170/115"] = _conventions(motion, clip, bodies["170/115"])
    return results


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(ROOT / "model_store" / "default"))
    p.add_argument("--mocap", default=str(ROOT.parent / "shared" / "data" / "mocap"))
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    print(json.dumps(run(args.model, args.mocap, args.repeats), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
