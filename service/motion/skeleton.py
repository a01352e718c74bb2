"""The motion record and the joint-tree helpers every motion module shares.

Canonical frame: metres, Y up, the character facing +Z with its left side towards +X
(right-handed; the glTF convention). A joint tree is a `parents` array: -1 for the root at index 0,
every other joint after its parent (topological order), so one pass over the joints visits parents
first. Trees of BVH files and of rigs go through the same helpers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.geometry import quat


@dataclass
class Motion:
    """A skeleton and its animation in the canonical frame.

    Arrays: ``parents [J]`` (-1 for the root, which is index 0; parent < child),
    ``offsets [J, 3]`` metres, ``root_positions [F, 3]`` metres,
    ``rotations [F, J, 4]`` local rotations (x, y, z, w), ``translations``
    ``{joint: [F, 3]}`` per-frame local translations replacing ``offsets[joint]``
    for non-root joints that had position channels, ``end_sites {joint: [3]}``.
    Parsed rotation tracks are sign-continuous over time (see ``quat.make_continuous``).
    The remaining fields describe the source file: its unit name and ``scale``
    (metres per file unit), its up and forward axes (e.g. ``"+Z"``, ``"-Y"``),
    ``axis_rotation`` (the quaternion taking file axes to canonical axes) and how
    the facing was found (``"feet"``, ``"names"``, ``"default"`` or ``"override"``), and which
    pose is the rest: ``reference_frame`` None for the file's own rest pose, else the source frame
    that became the rest because the file's was not standing (``reference_reason`` says why; see
    ``service.motion.reference``).
    """

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    frame_time: float
    root_positions: np.ndarray
    rotations: np.ndarray
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)
    translations: dict[int, np.ndarray] = field(default_factory=dict)
    source_units: str = "m"
    scale: float = 1.0
    up_axis: str = "+Y"
    forward_axis: str = "+Z"
    axis_rotation: np.ndarray = field(default_factory=quat.identity)
    facing_source: str = "default"
    reference_frame: int | None = None
    reference_reason: str = ""

    def __post_init__(self) -> None:
        self.parents = np.asarray(self.parents, dtype=np.int64)
        count = len(self.names)
        if self.parents.shape != (count,) or count == 0 or self.parents[0] != -1:
            raise ValueError("parents must have one entry per name and start with the root (-1)")
        if np.any(self.parents[1:] < 0) or np.any(self.parents[1:] >= np.arange(1, count)):
            raise ValueError("joints must be topologically ordered (0 <= parent < child)")
        frames = self.rotations.shape[0]
        if self.rotations.shape != (frames, count, 4) or self.root_positions.shape != (frames, 3):
            raise ValueError("rotations must be [F, J, 4] and root_positions [F, 3]")

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.names)


def children(parents: np.ndarray) -> list[list[int]]:
    """Each joint's children, in joint order."""
    out: list[list[int]] = [[] for _ in parents]
    for j, p in enumerate(parents):
        if p >= 0:
            out[int(p)].append(j)
    return out


def levels(parents: np.ndarray) -> list[np.ndarray]:
    """The joints below the root grouped by depth (children of the root first): forward kinematics
    does one vectorised step per level instead of one per joint (parents are listed first)."""
    depth = np.zeros(len(parents), dtype=np.int64)
    for j in range(1, len(parents)):
        depth[j] = depth[parents[j]] + 1
    return [np.flatnonzero(depth == d) for d in range(1, int(depth.max(initial=0)) + 1)]


def dfs_order(parents: np.ndarray) -> list[int]:
    """Joints depth first from the root, children in joint order (a BVH file's order)."""
    kids = children(parents)
    order, stack = [], [0]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(kids[j]))
    return order


def ancestors(parents: np.ndarray, j: int) -> list[int]:
    """j, its parent, ..., the root."""
    out = [j]
    while parents[out[-1]] >= 0:
        out.append(int(parents[out[-1]]))
    return out


def common_ancestor(parents: np.ndarray, a: int, b: int) -> int:
    """The deepest joint above (or equal to) both `a` and `b`."""
    above = set(ancestors(parents, a))
    return next(j for j in ancestors(parents, b) if j in above)


def path(parents: np.ndarray, top: int, bottom: int) -> list[int]:
    """Joints from `top` down to `bottom`, both included; ValueError when `top` is not above."""
    up = ancestors(parents, bottom)
    if top not in up:
        raise ValueError(f"joint {top} is not an ancestor of joint {bottom}")
    return up[: up.index(top) + 1][::-1]


def subtree(kids: list[list[int]], top: int) -> list[int]:
    """`top` and every joint below it (depth first)."""
    out, stack = [], [top]
    while stack:
        j = stack.pop()
        out.append(j)
        stack.extend(kids[j])
    return out


def leaves(kids: list[list[int]], top: int) -> list[int]:
    """The leaf joints of the subtree at `top`, sorted (`top` itself when it is a leaf)."""
    return sorted(j for j in subtree(kids, top) if not kids[j])


__all__ = ["Motion", "children", "levels", "dfs_order", "ancestors", "common_ancestor", "path", "subtree", "leaves"]
