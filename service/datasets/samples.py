"""One sample's WebDataset members: `<key>.json`, `<key>.npz` and per camera `<key>.cam<c>.<render>.png`."""

from __future__ import annotations

import numpy as np

from service.datasets.encode import canonical_json, npz, png
from service.datasets.frames import Context, SequenceFrames
from service.datasets.sampling import Plan

DEPTH_MAX_MM = 65535


def sample_key(index: int) -> str:
    return f"{index:09d}"


def _floats(a: np.ndarray) -> list:
    return np.asarray(a, dtype=np.float64).round(9).tolist()


def _metadata(plan: Plan, block: SequenceFrames, row: int, index: int) -> dict:
    seq, body = block.draw, block.body
    fps = plan.spec.motions.fps
    frame = seq.start + block.frames[row]
    w, h = plan.spec.cameras.resolution
    meta = {
        "key": sample_key(index), "index": index, "sequence": block.sequence,
        "body": {"index": seq.body, "sex": body.draw.sex, "age": body.draw.age,
                 "requested": dict(sorted(body.draw.targets.items()))},
        "motion": {"clip": plan.clips[seq.clip].name, "clip_sha256": plan.clips[seq.clip].sha256,
                   "frame": frame, "time_s": round(frame / fps, 9), "window_frame": block.frames[row]},
        "cameras": [{"K": _floats(block.k), "R": _floats(block.rotations[c]), "t": _floats(block.translations[row, c]),
                     "width": w, "height": h, "azimuth_deg": float(seq.cameras[c, 0]),
                     "elevation_deg": float(seq.cameras[c, 1]), "distance_m": float(seq.cameras[c, 2])}
                    for c in range(len(seq.cameras))],
    }
    if "measurements" in plan.spec.outputs:
        meta["measurements"] = {k: round(v, 6) for k, v in body.achieved.items()}
    return meta


def _arrays(ctx: Context, plan: Plan, block: SequenceFrames, row: int) -> dict[str, np.ndarray]:
    outputs = plan.spec.outputs
    arrays: dict[str, np.ndarray] = {}
    if "joints3d" in outputs:
        arrays["joints3d"] = block.joints[row]
    if "keypoints2d" in outputs:
        arrays["keypoints2d"] = block.keypoints[row]
        arrays["in_frame"] = block.in_frame[row]
        if block.visible is not None:
            arrays["visible"] = block.visible[row]
    if "vertices" in outputs:
        arrays["vertices"] = block.vertices[row]
    if "parts" in outputs:
        arrays["parts"] = ctx.parts.vertex_parts
    return arrays


def encode_sample(ctx: Context, plan: Plan, block: SequenceFrames, row: int, timings: dict) -> list[tuple[str, bytes]]:
    """(member name, bytes) of sample `row` of `block`, in a fixed order."""
    index = block.sequence * plan.spec.motions.window + block.frames[row]
    key = sample_key(index)
    members = [(f"{key}.json", canonical_json(_metadata(plan, block, row, index)))]
    arrays = _arrays(ctx, plan, block, row)
    if arrays:
        members.append((f"{key}.npz", npz(arrays)))
    if block.renders is not None:
        for c, render in enumerate(block.renders[row]):
            if "depth" in plan.spec.outputs:
                mm = np.minimum(np.rint(render.depth * 1000.0), DEPTH_MAX_MM).astype(np.uint16)
                members.append((f"{key}.cam{c}.depth.png", png(mm)))
            if "segmentation" in plan.spec.outputs:
                members.append((f"{key}.cam{c}.seg.png", png(render.labels)))
            if "rgb" in plan.spec.outputs:
                members.append((f"{key}.cam{c}.rgb.png", png(render.rgb)))
    return members


__all__ = ["encode_sample", "sample_key", "DEPTH_MAX_MM"]
