"""The README.md written into every dataset folder: each field with its units, shape and frame."""

from __future__ import annotations

from service.datasets.parts import PARTS
from service.datasets.sampling import Plan

_TEMPLATE = """# {name}: a Semantic Bodies synthetic dataset

{samples} samples (frames) in {shards} WebDataset shards (`{name}-NNNNNN.tar`), made from seed {seed}
with body model `{model}` and rig `{rig}`: {bodies} bodies x {per_body} motion windows of {window}
frames at {fps:g} fps, {cameras} camera(s) per sample at {width} x {height} pixels.
`manifest.json` holds the spec, the model version, the clips with their SHA-256, the part table
and every shard with its SHA-256 and sample count (`bodies dataset verify DIR` checks them).

## Coordinate frames and units
- World: metres, right-handed, **Y up**, the body's rest pose faces +Z with its left on +X, the
  floor at y = 0.
- Camera: **OpenCV convention**, x right, y down, z forward (into the scene). A world point X maps
  to camera coordinates `x = R @ X + t`, and to pixel `u = fx * x / z + cx`, `v = fy * y / z + cy`,
  with pixel centres at integer coordinates: pixel (0, 0) is the centre of the top-left pixel.
- Cameras follow the hips: each camera of a sequence keeps its direction (azimuth, elevation)
  and distance from the hips, and its `t` changes frame by frame; `R` is constant in a sequence.

## Members of sample `<key>` (a 9-digit sample index)
- `<key>.json`: `key`, `index`, `sequence`; `body` {{`index`, `sex`, `age` (years),
  `requested` (cm, kg: the drawn measurement targets, empty for population draws)}};
  `motion` {{`clip`, `clip_sha256`, `frame` (at the dataset fps from the clip start),
  `time_s`, `window_frame`}}; `cameras`: per camera `K` [3, 3] (pixels), `R` [3, 3], `t` [3]
  (metres), `width`, `height`, `azimuth_deg`, `elevation_deg`, `distance_m`;
  `measurements` (cm, kg: the body's achieved values){measurements_note}.
- `<key>.npz` (`numpy.load`):
{arrays}
{renders}
## Part table (`parts`, `seg.png` labels)
{parts}
"""

_ARRAYS = {
    "joints3d": "  - `joints3d` [J, 3] float32, metres, world: the head of every rig joint (J = {joints}).",
    "keypoints2d": ("  - `keypoints2d` [C, J, 2] float32, pixels (u, v) per camera; `in_frame` [C, J] bool: in front\n"
                    "    of the camera and on the image{visible}."),
    "vertices": "  - `vertices` [13380, 3] {dtype}, metres, world: the skinned body surface (MakeHuman hm08 order).",
    "parts": "  - `parts` [13380] uint8: the part label of every vertex (table below).",
}
_VISIBLE = ("; `visible` [C, J] bool: in frame and not hidden: the rendered surface on the joint's\n"
            "    pixel is at most 1.5 x the joint's depth under the skin + 2 cm in front of it (the rig's\n"
            "    floor root is never visible)")
_RENDERS = {
    "depth": "- `<key>.cam<c>.depth.png`: 16-bit grey PNG, depth along the camera's z axis in **millimetres**, 0 = no surface.",
    "segmentation": "- `<key>.cam<c>.seg.png`: 8-bit grey PNG, the part label of each pixel (0 = background).",
    "rgb": "- `<key>.cam<c>.rgb.png`: 8-bit RGB PNG, the body shaded under a light at the camera, black background.",
}


def output_readme(plan: Plan, joints: int = 53) -> str:
    spec = plan.spec
    arrays = [_ARRAYS[o].format(joints=joints, dtype=spec.vertices_dtype, visible=_VISIBLE if spec.renders else "")
              for o in ("joints3d", "keypoints2d", "vertices", "parts") if o in spec.outputs]
    renders = "\n".join(_RENDERS[r] for r in spec.renders)
    return _TEMPLATE.format(
        name=spec.name, samples=plan.samples, shards=plan.shards, seed=spec.seed, model=plan.model_version,
        rig=spec.bodies.rig, bodies=spec.bodies.count, per_body=spec.motions.sequences_per_body,
        window=spec.motions.window, fps=spec.motions.fps, cameras=spec.cameras.count,
        width=spec.cameras.resolution[0], height=spec.cameras.resolution[1],
        measurements_note="" if "measurements" in spec.outputs else " (not in this dataset)",
        arrays="\n".join(arrays) or "  (no arrays in this dataset)", renders=(renders + "\n") if renders else "",
        parts="\n".join(f"- {i}: {name}" for i, name in enumerate(PARTS)))


__all__ = ["output_readme"]
