"""One sample's WebDataset members: `<key>.json`, `<key>.npz` and per camera `<key>.cam<c>.<render>.png`.

A sequence's samples are encoded together (`encode_samples`): what they share (the cameras'
intrinsics and rotations, the body) is rounded and laid out once, not per frame.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from service.datasets.encode import RLE, canonical_json, npz_parts, png
from service.datasets.frames import Context, SequenceFrames
from service.datasets.sampling import Plan


def sample_key(index: int) -> str:
    return f"{index:09d}"


def _floats(a: np.ndarray) -> list:
    return np.asarray(a, dtype=np.float64).round(9).tolist()


def _metadata(plan: Plan, block: SequenceFrames) -> Iterator[dict]:
    """Each row's metadata (a fresh dict per row, the shared parts rounded once)."""
    seq, body = block.draw, block.body
    fps = plan.spec.motions.fps
    w, h = plan.spec.cameras.resolution
    k, translations = _floats(block.k), _floats(block.translations)
    fixed = [{"K": k, "R": _floats(block.rotations[c]), "width": w, "height": h,
              "azimuth_deg": float(seq.cameras[c, 0]), "elevation_deg": float(seq.cameras[c, 1]),
              "distance_m": float(seq.cameras[c, 2])} for c in range(len(seq.cameras))]
    identity = {"body": {"index": seq.body, "sex": body.draw.sex, "age": body.draw.age,
                         "requested": dict(sorted(body.draw.targets.items()))},
                "sequence": block.sequence}
    if "measurements" in plan.spec.outputs:
        identity["measurements"] = {k: round(v, 6) for k, v in body.achieved.items()}
    clip = plan.clips[seq.clip]
    for row, window_frame in enumerate(block.frames):
        index = block.sequence * plan.spec.motions.window + window_frame
        frame = seq.start + window_frame
        yield {**identity, "key": sample_key(index), "index": index,
               "motion": {"clip": clip.name, "clip_sha256": clip.sha256, "frame": frame,
                          "time_s": round(frame / fps, 9), "window_frame": window_frame},
               "cameras": [{**cam, "t": translations[row][c]} for c, cam in enumerate(fixed)]}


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


def encode_samples(ctx: Context, plan: Plan, block: SequenceFrames) -> Iterator[list[tuple[str, bytes | list]]]:
    """Per row of `block`, (member name, bytes or consecutive pieces) of its sample, in a fixed order. PNGs: depth with
    the Up filter and run-length zlib, labels run-length, RGB zlib's default (see encode.RLE)."""
    outputs = plan.spec.outputs
    for row, meta in enumerate(_metadata(plan, block)):
        key = meta["key"]
        members = [(f"{key}.json", canonical_json(meta))]
        arrays = _arrays(ctx, plan, block, row)
        if arrays:
            members.append((f"{key}.npz", npz_parts(arrays)))
        if block.renders is not None:
            for c, render in enumerate(block.renders[row]):
                if "depth" in outputs:
                    members.append((f"{key}.cam{c}.depth.png", png(render.depth_mm, up=True, strategy=RLE)))
                if "segmentation" in outputs:
                    members.append((f"{key}.cam{c}.seg.png", png(render.labels, strategy=RLE)))
                if "rgb" in outputs:
                    members.append((f"{key}.cam{c}.rgb.png", png(render.rgb)))
        yield members


__all__ = ["encode_samples", "sample_key"]
