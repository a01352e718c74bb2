"""BVH writer: a canonical `Motion` out as BVH text, in the unit and up axis a tool expects.

Joints are written depth first (the reader's order for motions that came from a BVH file);
rotations become Euler channels of one order, unwrapped over time so no channel jumps by 360
degrees between frames.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from service.geometry import quat
from service.motion.ops import reorient
from service.motion.orientation import UNIT_SCALES
from service.motion.skeleton import Motion, dfs_order


def _file_axes(up: str) -> np.ndarray:
    """Rotation from canonical axes to a file's: Y-up keeps them, Z-up faces -Y."""
    if up.strip().upper().lstrip("+") == "Y":
        return quat.identity()
    if up.strip().upper().lstrip("+") == "Z":
        return quat.from_axis_angle([1.0, 0.0, 0.0], math.pi / 2)
    raise ValueError(f"write_bvh supports up='Y' or up='Z', got {up!r}")


def _fmt(values: np.ndarray) -> str:
    values = np.where(np.abs(values) < 1e-12, 0.0, values)
    return " ".join(f"{v:.9g}" for v in values)


def _hierarchy(motion: Motion, order: str) -> list[str]:
    rotation_channels = " ".join(f"{axis}rotation" for axis in order.upper())
    out = ["HIERARCHY"]
    depth_of = {0: 0}
    stack: list[int] = []  # open joints, innermost last
    for j in dfs_order(motion.parents):
        parent = int(motion.parents[j])
        while stack and stack[-1] != parent:
            out.append(_close(stack.pop(), motion, depth_of))
        depth = depth_of[j] = 0 if parent < 0 else depth_of[parent] + 1
        pad = "\t" * depth
        has_position = j == 0 or j in motion.translations
        channels = ("Xposition Yposition Zposition " if has_position else "") + rotation_channels
        out += [
            f"{pad}{'ROOT' if parent < 0 else 'JOINT'} {motion.names[j]}",
            f"{pad}{{",
            f"{pad}\tOFFSET {_fmt(motion.offsets[j])}",
            f"{pad}\tCHANNELS {len(channels.split())} {channels}",
        ]
        stack.append(j)
    while stack:
        out.append(_close(stack.pop(), motion, depth_of))
    return out


def _close(j: int, motion: Motion, depth_of: dict[int, int]) -> str:
    pad = "\t" * depth_of[j]
    site = motion.end_sites.get(j)
    if site is None:
        return f"{pad}}}"
    return f"{pad}\tEnd Site\n{pad}\t{{\n{pad}\t\tOFFSET {_fmt(site)}\n{pad}\t}}\n{pad}}}"


def _frame_columns(motion: Motion, order: str) -> np.ndarray:
    """Channel values ``[F, C]`` in the writer's joint and channel order."""
    columns = []
    for j in dfs_order(motion.parents):
        if j == 0:
            columns.append(motion.root_positions)
        elif j in motion.translations:
            columns.append(motion.translations[j])
        euler = quat.to_euler(motion.rotations[:, j], order)
        euler[:, [0, 2]] = np.unwrap(euler[:, [0, 2]], axis=0)  # no 360-degree jumps
        columns.append(np.degrees(euler))
    return np.hstack(columns)


def write_bvh(
    motion: Motion,
    path: str | Path | None = None,
    order: str = "ZYX",
    *,
    units: str = "m",
    up: str = "Y",
) -> str:
    """BVH text of ``motion`` (written to ``path`` too when given).

    Joints are written depth first, which is the parser's order for motions that
    came from a BVH file.  ``units`` and ``up`` ('Y', or 'Z' facing -Y as in
    Blender and 3ds Max) choose the file's frame; every joint gets the rotation
    channels of ``order`` and the root (and any joint with ``translations``)
    position channels.
    """
    if units not in UNIT_SCALES:
        raise ValueError(f"units must be one of {sorted(UNIT_SCALES)}, got {units!r}")
    if sorted(order.upper()) != list("XYZ"):
        raise ValueError(f"order must be a permutation of XYZ, got {order!r}")
    if any(not n or " ".join(n.split()) != n or "{" in n or "}" in n for n in motion.names):
        raise ValueError("joint names must be non-empty, single-spaced and free of braces")
    local = reorient(motion, _file_axes(up), 1.0 / UNIT_SCALES[units])
    rows = _frame_columns(local, order)
    lines = _hierarchy(local, order)
    lines += ["MOTION", f"Frames: {local.num_frames}", f"Frame Time: {local.frame_time:.9g}"]
    lines += [_fmt(row) for row in rows]
    text = "\n".join(lines) + "\n"
    if path is not None:
        Path(path).write_text(text, encoding="utf-8")
    return text


__all__ = ["write_bvh"]
