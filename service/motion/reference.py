"""The reference pose of a skeleton: its rest pose when that is a standing pose, else a frame.

Matching and retargeting read a skeleton's geometry from its rest pose (every rotation zero).
Some conventions have rests that are no pose at all: LAFAN1 (and Mixamo-to-FBX-to-BVH
conversions) put every bone along its parent's local +X, so the rest is a tangle of collinear
limbs with the legs not below the hips. `standing_reference` detects such a rest from the
skeleton alone (in file units and axes: nothing about the file is known yet) and picks the clip's
frame closest to standing instead; `rebase` then rewrites the motion so that frame *is* the rest
(zero rotations), leaving every frame's world positions exactly as they were. Everything
downstream (axis detection, matching, retargeting relative to the rest) is unchanged.

Standing, measured on a pose with an up direction `u`: each leg's foot lies below the pelvis by
nearly its chain length (`(pelvis - foot) . u / length` near 1) and the torso's highest leaf (the
head) lies above the pelvis. The rest is standing when, with `u` the coordinate axis nearest to the
direction from the feet to the torso leaves, the legs score at least `_STANDING_LEGS` (CMU rests:
0.82, the toes point forwards) and the torso lies above.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from service.geometry import quat
from service.motion.ops import chain_offsets, forward_kinematics, take_frames
from service.motion.skeleton import Motion, children, leaves

__all__ = ["Reference", "standing_reference", "rebase", "standing_rest"]

_STANDING_LEGS = 0.6  # legs at least this straight and vertical (cosine-like score) in a standing rest
_HEAD_OFF_AXIS = 0.2  # the highest torso leaf (head) this close to the pelvis's vertical, in leg lengths
_MAX_CANDIDATES = 400  # frames scored when looking for the most standing one


@dataclass(frozen=True)
class Reference:
    """Which pose a skeleton's geometry comes from: `frame` None for the rest pose; `reason`
    says why the rest was not used."""

    frame: int | None
    reason: str = ""


@dataclass(frozen=True)
class _Parts:
    pelvis: int
    feet: tuple[int, int]  # the two leg leaves
    leg_lengths: np.ndarray  # tree path length pelvis -> each foot leaf
    torso: list[int]  # leaves of the branch with the most leaves


def _parts(motion: Motion, bones: np.ndarray) -> _Parts | None:
    """Pelvis (first branching joint), the two longest leg branches and the torso's leaves."""
    kids = children(motion.parents)
    pelvis = 0
    while len(kids[pelvis]) == 1:
        pelvis = kids[pelvis][0]
    groups = sorted(((top, leaves(kids, top)) for top in kids[pelvis]), key=lambda g: -len(g[1]))
    if len(groups) < 3:
        return None
    depth = np.zeros(len(motion.parents))
    for j in range(1, len(motion.parents)):
        depth[j] = depth[motion.parents[j]] + np.linalg.norm(bones[j])
    depth -= depth[pelvis]
    legs = sorted((max(ls, key=lambda j: depth[j]) for _, ls in groups[1:]), key=lambda j: -depth[j])[:2]
    return _Parts(pelvis, (legs[0], legs[1]), depth[legs], groups[0][1])


def _leg_scores(points: np.ndarray, parts: _Parts, up: np.ndarray) -> np.ndarray:
    """Per frame: the worse leg's (pelvis - foot) . up / chain length; -1 unless the torso's
    highest leaf (the head: arms may hang, but not be raised) lies above the pelvis and close to
    its vertical (within `_HEAD_OFF_AXIS` leg lengths)."""
    pelvis = points[:, parts.pelvis]
    legs = [((pelvis - points[:, f]) @ up) / max(n, 1e-9) for f, n in zip(parts.feet, parts.leg_lengths)]
    torso = points[:, parts.torso] - pelvis[:, None]
    height = torso @ up
    top = np.take_along_axis(torso, np.argmax(height, axis=1)[:, None, None], axis=1)[:, 0]
    off_axis = np.linalg.norm(top - np.outer(top @ up, up), axis=1) / max(parts.leg_lengths.mean(), 1e-9)
    upright = (height.max(axis=1) > 0) & (off_axis < _HEAD_OFF_AXIS)
    return np.where(upright, np.minimum(*legs), -1.0)


def _up(points: np.ndarray, parts: _Parts) -> np.ndarray:
    """The coordinate axis nearest to the median direction from the feet to the torso leaves."""
    direction = points[:, parts.torso].mean(axis=1) - points[:, list(parts.feet)].mean(axis=1)
    d = np.median(quat.unit(direction), axis=0)
    axis = np.zeros(3)
    i = int(np.argmax(np.abs(d)))
    axis[i] = np.sign(d[i]) or 1.0
    return axis


def standing_reference(motion: Motion, bones: np.ndarray) -> Reference:
    """The rest pose when it is a standing pose, else the most standing frame (see module doc).

    `motion` is in file units and axes; `bones [J, 3]` are its rest bone vectors."""
    parts = _parts(motion, bones)
    if parts is None:
        return Reference(None)
    rest = chain_offsets(motion.parents, bones)[None]
    up = _up(rest, parts)
    score = float(_leg_scores(rest, parts, up)[0])
    if score >= _STANDING_LEGS or motion.num_frames < 2:
        return Reference(None)
    step = max(1, motion.num_frames // _MAX_CANDIDATES)
    frames = np.arange(0, motion.num_frames, step)
    points, _ = forward_kinematics(take_frames(motion, frames))
    up = _up(points, parts)
    scores = _leg_scores(points, parts, up)
    best = int(np.argmax(scores))
    if scores[best] <= score:
        return Reference(None)
    return Reference(int(frames[best]), f"the rest pose is not standing: legs {score:+.2f}, 1 = straight down")


def rebase(motion: Motion, frame: int) -> Motion:
    """The same motion with frame `frame` as its rest pose (zero rotations there).

    With W the frame's world rotations, new local rotations are W_parent q W_joint^-1 and new
    offsets (translations, end sites) W_parent t, so forward kinematics gives the same world
    positions at every frame while the new world rotations are the old ones times W^-1."""
    _, world = forward_kinematics(take_frames(motion, slice(frame, frame + 1)))
    world = world[0]
    parents = motion.parents
    parent_world = np.vstack([quat.identity()[None], world[parents[1:]]])
    rotations = quat.multiply(quat.multiply(parent_world[None], motion.rotations), quat.conjugate(world)[None])
    offsets = quat.rotate(parent_world, motion.offsets)
    translations = {j: quat.rotate(parent_world[j], t) for j, t in motion.translations.items()}
    for j, t in translations.items():
        offsets[j] = t[frame]  # the reference pose's own bone
    return dataclasses.replace(
        motion,
        offsets=offsets,
        rotations=quat.make_continuous(quat.normalize(rotations), axis=0),
        translations=translations,
        end_sites={j: quat.rotate(world[j], np.asarray(s)) for j, s in motion.end_sites.items()},
    )


def standing_rest(motion: Motion, bones: np.ndarray) -> tuple[Motion, np.ndarray, Reference]:
    """`motion` rebased onto its most standing frame when its rest is not standing (else as it
    is), with the rest bone vectors [J, 3] and the `Reference` used."""
    reference = standing_reference(motion, bones)
    if reference.frame is None:
        return motion, bones, reference
    rebased = rebase(motion, reference.frame)
    return rebased, rebased.offsets, reference
