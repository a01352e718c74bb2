"""Operations on a `Motion`: forward kinematics, rest and end-site positions, change of axes, and
cutting and resampling in time. All vectorised over frames, looping over joints only.

A joint's world transform is ``parent_world @ translate(t) @ R`` where ``t`` is its offset, or its
per-frame ``Motion.translations`` entry when it has one (the root's is ``root_positions``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from service.errors import InputRejected
from service.geometry import quat
from service.motion.skeleton import Motion, ancestors, levels


def forward_kinematics(motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """World positions ``[F, J, 3]`` and rotations ``[F, J, 4]``, one tree level at a time."""
    frames, count = motion.num_frames, motion.num_joints
    rotations = np.empty((frames, count, 4))
    rotations[:, 0] = motion.rotations[:, 0]
    steps = levels(motion.parents)
    for level in steps:
        rotations[:, level] = quat.multiply(np.take(rotations, motion.parents[level], axis=1),
                                            np.take(motion.rotations, level, axis=1))
    return joint_positions(motion.parents, steps, motion.root_positions, rotations, _bones(motion)), rotations


def _bones(motion: Motion) -> np.ndarray:
    """Every joint's offset from its parent [J, 3], or per frame [F, J, 3] where some joint has
    its own translations (the root's entry is unused)."""
    offsets = np.asarray(motion.offsets, dtype=float)
    if not motion.translations:
        return offsets
    local = np.broadcast_to(offsets, (motion.num_frames, *offsets.shape)).copy()
    for j, t in motion.translations.items():
        local[:, j] = t
    return local


def joint_positions(parents: np.ndarray, steps: list[np.ndarray], root: np.ndarray, rotations: np.ndarray,
               bones: np.ndarray) -> np.ndarray:
    """Joint positions [F, J, 3] from the root's [F, 3], world rotations [F, J, 4] and the bones
    (`_bones`): every bone turned by its parent's rotation in one call, then summed level by level
    (gathers along the joint axis by np.take, several times faster than fancy indexing there)."""
    turned = quat.rotate(np.take(rotations, parents[1:], axis=1), bones[..., 1:, :])
    positions = np.empty(turned.shape[:1] + (len(parents), 3))
    positions[:, 0] = root
    for level in steps:
        positions[:, level] = np.take(positions, parents[level], axis=1) + np.take(turned, level - 1, axis=1)
    return positions


def world_position(motion: Motion, joint: int) -> np.ndarray:
    """World positions ``[F, 3]`` of one joint: forward kinematics along its root path only."""
    chain = ancestors(motion.parents, joint)[::-1]
    pos, rot = motion.root_positions.copy(), motion.rotations[:, 0]
    for j in chain[1:]:
        pos = pos + quat.rotate(rot, motion.translations.get(j, motion.offsets[j]))
        rot = quat.multiply(rot, motion.rotations[:, j])
    return pos


def end_site_positions(
    motion: Motion, world_positions: np.ndarray, world_rotations: np.ndarray
) -> dict[int, np.ndarray]:
    """World positions ``{joint: [F, 3]}`` of the end sites (toe tips, head top)."""
    return {
        j: world_positions[:, j] + quat.rotate(world_rotations[:, j], site)
        for j, site in motion.end_sites.items()
    }


def chain_offsets(parents: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Joint positions ``[J, 3]`` with every rotation zero: the offsets summed down the tree."""
    points = np.array(offsets, dtype=float)
    for j in range(1, len(parents)):
        points[j] += points[parents[j]]
    return points


def rest_positions(motion: Motion) -> np.ndarray:
    """Joint positions ``[J, 3]`` with every rotation zero and the offsets as bones."""
    return chain_offsets(motion.parents, motion.offsets)


def rest_end_sites(motion: Motion) -> dict[int, np.ndarray]:
    """End sites as rest-pose world points ``{joint: [3]}``."""
    rest = rest_positions(motion)
    return {j: rest[j] + np.asarray(site) for j, site in motion.end_sites.items()}


def reorient(motion: Motion, rotation: np.ndarray, scale: float = 1.0) -> Motion:
    """The same motion expressed in axes rotated by ``rotation`` and scaled by ``scale``.

    Positions become ``scale * R p``.  Local rotations become ``R q R^-1`` so that
    forward kinematics commutes with the change of frame; for a quaternion that is
    just its vector part rotated by ``R``.  Metadata is kept.
    """
    matrix = quat.to_matrix(rotation)

    def move(points: np.ndarray) -> np.ndarray:
        return scale * (points @ matrix.T)

    rotations = motion.rotations
    if not np.allclose(matrix, np.eye(3), rtol=0.0, atol=1e-15):
        rotations = np.concatenate([rotations[..., :3] @ matrix.T, rotations[..., 3:]], axis=-1)
    return dataclasses.replace(
        motion,
        offsets=move(motion.offsets),
        root_positions=move(motion.root_positions),
        rotations=rotations,
        end_sites={j: move(site) for j, site in motion.end_sites.items()},
        translations={j: move(t) for j, t in motion.translations.items()},
    )


def take_frames(motion: Motion, idx: np.ndarray | slice, joints: np.ndarray | None = None) -> Motion:
    """The motion at frames ``idx`` (indices or a slice); the frame time is kept. With ``joints``
    (sorted, each one's parent among them: a subtree's top part) only those joints, renumbered."""
    if joints is None:
        return dataclasses.replace(
            motion,
            rotations=motion.rotations[idx],
            root_positions=motion.root_positions[idx],
            translations={j: t[idx] for j, t in motion.translations.items()},
        )
    number = np.full(motion.num_joints, -1)
    number[joints] = np.arange(len(joints))
    rows = np.arange(motion.num_frames)[idx]
    return dataclasses.replace(
        motion,
        names=[motion.names[j] for j in joints],
        parents=np.where(motion.parents[joints] >= 0, number[motion.parents[joints]], -1),
        offsets=np.asarray(motion.offsets)[joints],
        # whole frames first, by np.take: about 3x faster than the same fancy indexing, far faster than a 2-d gather
        rotations=np.take(np.take(motion.rotations, rows, axis=0), joints, axis=1),
        root_positions=motion.root_positions[idx],
        end_sites={int(number[j]): e for j, e in motion.end_sites.items() if number[j] >= 0},
        translations={int(number[j]): t[idx] for j, t in motion.translations.items() if number[j] >= 0},
    )


def resample(
    motion: Motion, fps: float | None, start: float | None = None, end: float | None = None, first: int = 0,
    joints: np.ndarray | None = None,
) -> tuple[Motion, np.ndarray, float]:
    """The motion from frame `first` on, cut to [start, end] s and sampled at `fps` (None: the
    source frames themselves; else local rotations by slerp, translations linearly). Returns the
    new motion, its times from 0 and where it starts (seconds after frame `first`). A range or
    rate the clip cannot give is the caller's input: `InputRejected`. With `joints`, only those
    (as `take_frames`): a retarget interpolates only the joints it reads."""
    frames = motion.num_frames - first
    if frames < 1:
        raise InputRejected("the clip has no frames left")
    ft = motion.frame_time
    duration = (frames - 1) * ft
    t0 = 0.0 if start is None else float(start)
    t1 = duration if end is None else float(end)
    if not (np.isfinite(t0) and np.isfinite(t1)):
        raise InputRejected("start and end must be finite")
    t0, t1 = max(t0, 0.0), min(t1, duration)
    if t1 < t0 or (start is not None and start > duration):
        raise InputRejected(f"empty time range: start {start}, end {end}, clip is {duration:.3f} s long")
    if fps is None:
        idx = np.arange(int(np.ceil(t0 / ft - 1e-9)), int(np.floor(t1 / ft + 1e-9)) + 1)
        idx = idx[idx < frames] if len(idx) else np.array([0])
        return take_frames(motion, idx + first, joints), idx * ft - idx[0] * ft, float(idx[0] * ft)
    if not (fps > 0 and np.isfinite(fps)):
        raise InputRejected(f"fps must be positive, got {fps}")
    count = int(np.floor((t1 - t0) * fps + 1e-6)) + 1
    times = np.arange(count) / fps
    x = (t0 + times) / ft
    i0 = np.clip(np.floor(x + 1e-9).astype(np.int64), 0, frames - 1) + first
    i1 = np.minimum(i0 + 1, frames - 1 + first)
    f = np.clip(x - (i0 - first), 0.0, 1.0)[:, None]
    if np.abs(f).max() <= 1e-6:
        return take_frames(motion, i0, joints), times, t0

    def lerp(a: np.ndarray) -> np.ndarray:
        return a[i0] + (a[i1] - a[i0]) * f

    at, after = take_frames(motion, i0, joints), take_frames(motion, i1, joints)
    out = dataclasses.replace(
        at,
        frame_time=1.0 / fps,
        rotations=quat.slerp(at.rotations, after.rotations, f),
        root_positions=lerp(motion.root_positions),
        translations={j: t + (after.translations[j] - t) * f for j, t in at.translations.items()},
    )
    return out, times, t0


__all__ = ["forward_kinematics", "joint_positions", "world_position", "end_site_positions", "chain_offsets", "rest_positions",
           "rest_end_sites", "reorient", "take_frames", "resample"]
