"""Retarget a BVH `Motion` onto a body rig: pure numpy, vectorised over frames, loops over joints.

Rotations. Both skeletons have identity world rotations at rest (BVH rest = zero rotations; the
glTF bind pose has no joint rotations), so a source joint's world rotation `S(t)` *is* its delta
from rest. Every driven target joint j gets the world rotation

    T_j(t) = fix_j(t) * S_ref(t) * C_j

* `C_j` is a constant rest correction taking the target's rest pose (MakeHuman A-pose, own bone
  rolls) onto the source's (CMU T-pose or whatever the file has). For the two hubs (hips, chest)
  it aligns a frame built from the left-right axis (hip joints, shoulder joints) and the up axis
  (to the chest, to the head). For chain joints it is propagated down the target tree with the
  shortest arc: `C_j = between(C_parent v_j, u_j) * C_parent` (v_j, u_j: target and source rest
  bone directions), so no twist is introduced at any joint beyond what the two rests imply.
* `S_ref` is the source world rotation of the matched source joint, which carries the twist.
* `fix_j` is the shortest arc from `S_ref u_j` to the source bone's actual direction `d_j(t)`,
  the chord of the posed source chain between the same fractions of rest arc length as the target
  bone. It is the identity when bones match one to one; with different joint counts (3 spine
  joints onto 4, a twist-split arm) it makes every target bone follow the source curve.

Target joints outside the chains (fingers, face, twist bones, the floor root) keep their rest
orientation relative to their parent: `T_j = T_parent`.

Root. The target hips follow the source hips scaled by the ratio of hip heights (rest pose, legs
straightened: girdle drop + thigh + shin + ankle height), starting over the rig's rest spot (the
source's horizontal position at the first output frame is removed, its heading is kept;
`in_place` removes all horizontal motion). The whole clip is
then lifted so that its lowest foot point, linear-blend-skinned exactly like a viewer does on a
set of sole candidate vertices, touches y = 0. With `contact` (the default) the feet are then
kept on the floor frame by frame: contacts detected, the root height set from the planted feet and
planted feet pinned by two-bone leg IK (`service.motion.contact`); with `penetration` the upper
arms are abducted where the arms would enter the torso or thighs (`service.motion.penetration`).

The corrections, chain fractions and hinges are planned by `service.motion.plan`.

Time. The source is cut to `[start, end]` seconds and resampled (`ops.resample`: local rotations
by slerp, root by linear interpolation) to `fps` *before* retargeting, so only the output frames
are computed. A CMU-style calibration first frame (arms horizontal and far from frame 1) is
skipped first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.errors import InputRejected
from service.geometry import quat
from service.motion.anatomy import Anatomy
from service.motion.contact import apply_contact
from service.motion.penetration import limit_penetration
from service.motion.match import Mapping
from service.motion.ops import forward_kinematics, joint_positions, resample, world_position
from service.motion.plan import FOLLOW, Plan, make_plan
from service.motion.skeleton import Motion, ancestors, levels

__all__ = ["TargetSkeleton", "RetargetOptions", "Retargeted", "retarget", "detect_tpose", "hip_height"]

# T-pose calibration frame: every upper arm / forearm within this of horizontal (sin of 20 deg) ...
_HORIZONTAL = np.sin(np.radians(20.0))
# ... and some arm bone turned by more than this between frame 0 and frame 1.
_TPOSE_JUMP_DEG = 25.0


@dataclass(frozen=True)
class TargetSkeleton:
    """The rig on one body: joint heads (bind pose), bone tails, and sole candidate vertices.

    `sole_points [N, 3]` are rest positions of foot vertices (support points of the feet), skinned by
    `sole_weights [N, J]` (dense rows summing to 1), used to put the lowest foot point on the floor.
    """

    names: list[str]
    parents: np.ndarray
    rest: np.ndarray
    tails: np.ndarray | None = None
    sole_points: np.ndarray | None = None
    sole_weights: np.ndarray | None = None
    arms: tuple | None = None  # per side: the arm's checked points (`penetration.ArmPoints`)
    solids: tuple | None = None  # `penetration.Solid`s the arms must stay out of (torso, thighs)


@dataclass(frozen=True)
class RetargetOptions:
    fps: float | None = 30.0  # None: keep the source frame rate
    start: float | None = None  # seconds from the first motion frame
    end: float | None = None
    in_place: bool = False
    skip_tpose: bool = True
    contact: bool = True  # per-frame ground contact and leg IK (`service.motion.contact`)
    penetration: bool = True  # arms kept out of torso and thighs (`service.motion.penetration`)


@dataclass
class Retargeted:
    """Per output frame: times from 0 [F], local rotations [F, J, 4] (xyzw, relative to the bind
    pose), root joint translation [F, 3], world rotations [F, J, 4] and joint positions [F, J, 3]
    (heads, on the floor-lifted clip), the joints that carry a rotation channel [J], and facts."""

    times: np.ndarray
    rotations: np.ndarray
    root_translation: np.ndarray
    world_rotations: np.ndarray
    positions: np.ndarray
    animated: np.ndarray
    scale: float
    lift: float
    skipped_tpose: bool
    source_start_s: float  # where the output starts, seconds into the source file
    contacts: np.ndarray | None = None  # [2, F] left / right foot planted (None: contact off)


# --------------------------------------------------------------------------- calibration frame


def detect_tpose(motion: Motion, anatomy: Anatomy) -> bool:
    """True when frame 0 is a calibration pose: arms horizontal and far from frame 1's pose."""
    if motion.num_frames < 3:
        return False
    pos = _arm_positions(motion, anatomy)
    horizontal, jump = True, 0.0
    for role in ("upperarm_l", "upperarm_r", "forearm_l", "forearm_r"):
        joints = anatomy.chains[role].joints
        if len(joints) < 2:
            return False
        d = quat.unit(pos[:, joints[-1]] - pos[:, joints[0]])
        horizontal &= bool(abs(d[0, 1]) < _HORIZONTAL)
        jump = max(jump, float(np.degrees(np.arccos(np.clip(d[0] @ d[1], -1.0, 1.0)))))
    return horizontal and jump > _TPOSE_JUMP_DEG


def _arm_positions(motion: Motion, anatomy: Anatomy) -> np.ndarray:
    """Joint positions [2, J, 3] of the first two frames, filled in for the arm chains' joints
    and their ancestors only (forward kinematics along those paths)."""
    arms = [j for s in ("l", "r") for r in ("upperarm", "forearm") for j in anatomy.chains[f"{r}_{s}"].joints]
    needed = sorted({a for j in arms for a in ancestors(motion.parents, j)})
    local = quat.to_matrix(motion.rotations[:2, needed])  # [2, n, 3, 3]: 3 x 3 products cost little on 2 frames
    pos, world = np.zeros((2, motion.num_joints, 3)), np.zeros((2, motion.num_joints, 3, 3))
    pos[:, 0], world[:, 0] = motion.root_positions[:2], local[:, 0]
    for i, j in enumerate(needed[1:], 1):  # parents first
        p = motion.parents[j]
        bone = motion.translations[j][:2] if j in motion.translations else np.broadcast_to(motion.offsets[j], (2, 3))
        pos[:, j] = pos[:, p] + np.matmul(world[:, p], bone[..., None])[..., 0]
        world[:, j] = np.matmul(world[:, p], local[:, i])
    return pos


# --------------------------------------------------------------------------- heights


def hip_height(anatomy: Anatomy, sole_y: float | None = None) -> float:
    """Standing hip height with straightened legs: girdle drop + thigh + shin + ankle height
    (ankle above the lowest foot point; `sole_y` overrides that point's height)."""
    rest, ch = anatomy.rest, anatomy.chains
    heights = []
    for side in ("l", "r"):
        hip = rest[ch[f"thigh_{side}"].joints[0]]
        ankle = rest[ch[f"shin_{side}"].joints[-1]]
        feet = [p for role in (f"foot_{side}", f"toe_{side}") for p in ch[role].points(rest)] or [ankle]
        low = min(p[1] for p in feet) if sole_y is None else sole_y
        heights.append(
            (rest[anatomy.hips][1] - hip[1]) + anatomy.length(f"thigh_{side}") + anatomy.length(f"shin_{side}")
            + max(ankle[1] - low, 0.0)
        )
    return float(np.mean(heights))


# --------------------------------------------------------------------------- retarget


def retarget(
    motion: Motion, mapping: Mapping, target: TargetSkeleton, options: RetargetOptions = RetargetOptions()
) -> Retargeted:
    """Local rotations and root translation of `target` reproducing `motion` (see module doc)."""
    if options.end is not None and options.start is not None and options.end < options.start:
        raise InputRejected("end must not come before start")
    skipped = bool(options.skip_tpose and detect_tpose(motion, mapping.source))
    first = 1 if skipped else 0
    plan = make_plan(mapping, target.parents, motion)
    read = _source_joints(plan, mapping.source, motion.parents)
    clip, times, offset = resample(motion, options.fps, options.start, options.end, first=first, joints=read)
    number = np.full(motion.num_joints, -1)
    number[read] = np.arange(len(read))
    parents = np.asarray(target.parents)
    world = _world_rotations(clip, number, mapping.source, plan, parents)
    animated = plan.kind != FOLLOW

    # Root: hips follow the scaled source hips.
    sole_y = None if target.sole_points is None else float(target.sole_points[:, 1].min())
    scale = hip_height(mapping.target, sole_y) / hip_height(mapping.source)
    hips = scale * world_position(clip, int(number[mapping.source.hips]))
    hips[:, [0, 2]] -= hips[0, [0, 2]]  # start over the rest spot
    if options.in_place:
        hips[:, [0, 2]] = 0.0
    rest = np.asarray(target.rest)
    hips[:, [0, 2]] += rest[mapping.target.hips, [0, 2]]
    # Joints between the root and the hips stay at rest, so hips = root + (rest hips - rest root).
    root_translation = hips - (rest[mapping.target.hips] - rest[0])

    positions = joint_positions(parents, levels(parents), root_translation, world, rest - rest[np.maximum(parents, 0)])

    contacts, fps = None, 1.0 / float(times[1] - times[0]) if len(times) > 1 else 30.0
    if options.contact and target.sole_points is not None and len(times) > 1:  # it lifts the clip first
        found = apply_contact(world, positions, root_translation, rest, parents, mapping.target,
                              target.sole_points, target.sole_weights, fps, pin_slide=not options.in_place)
        contacts, lift = found.mask, found.lift
    else:
        lift = -_lowest_point(positions, world, target, mapping.target)
        root_translation[:, 1] += lift
        positions[..., 1] += lift
    if options.penetration and target.solids:
        limit_penetration(world, positions, rest, parents, mapping.target, list(target.arms), list(target.solids), fps)
    local = np.empty_like(world)
    local[:] = quat.identity()
    driven = np.flatnonzero(animated)
    top, below = driven[parents[driven] < 0], driven[parents[driven] >= 0]
    local[:, top] = quat.normalize(np.take(world, top, axis=1))
    local[:, below] = quat.normalize(quat.conjugate_multiply(np.take(world, parents[below], axis=1),
                                                             np.take(world, below, axis=1)))
    return Retargeted(
        times=times,
        rotations=local,
        root_translation=root_translation,
        world_rotations=world,
        positions=positions,
        animated=animated,
        scale=float(scale),
        lift=float(lift),
        skipped_tpose=skipped,
        source_start_s=float(first * motion.frame_time + offset),
        contacts=contacts,
    )


def _source_joints(plan: Plan, src: Anatomy, parents: np.ndarray) -> np.ndarray:
    """The source joints the retarget reads (rotations, followed chains, the hips) and their
    ancestors, sorted: fingers and the like are neither interpolated nor posed."""
    read = {src.hips, *plan.source[plan.source >= 0].tolist()}
    for role in set(plan.roles):
        read.update(src.chains[role].joints)
    return np.array(sorted({a for j in read for a in ancestors(parents, int(j))}), dtype=np.int64)


def _world_rotations(clip: Motion, number: np.ndarray, src: Anatomy, plan: Plan, parents: np.ndarray) -> np.ndarray:
    """World rotations [F, J, 4] of every target joint: the driven ones all at once (each depends
    on the source only), then the followers from their nearest driven ancestor. `clip` holds the
    source joints read (`_source_joints`), `number` maps a source joint to its index there."""
    src_pos, src_rot = forward_kinematics(clip)
    frames, count = clip.num_frames, len(plan.kind)
    at, columns, tips = {}, [], []  # every followed chain's posed points (and tip) side by side
    for role in sorted(set(plan.roles)):
        chain = src.chains[role]
        at[role] = len(columns)
        columns.extend(number[list(chain.joints)])
        if chain.tip is not None:  # the tip: a column of its own, filled in below
            tips.append((len(columns), chain.joints[-1], chain.tip - src.rest[chain.joints[-1]]))
            columns.append(number[chain.joints[-1]])
    driven = np.flatnonzero(plan.kind != FOLLOW)
    slot = np.full(count, len(driven))  # per target joint, its nearest driven joint at or above (last: none)
    slot[driven] = np.arange(len(driven))
    for j in range(count):  # parents first
        if plan.kind[j] == FOLLOW and parents[j] >= 0:
            slot[j] = slot[parents[j]]
    world = np.empty((frames, len(driven) + 1, 4))  # the driven joints, then the identity
    world[:, :-1] = quat.multiply(np.take(src_rot, number[plan.source[driven]], axis=1), plan.correction[driven])
    world[:, -1] = quat.identity()
    if len(plan.chained):
        # Each chord is (b-end point) - (a-end point), each end a blend of two consecutive chain
        # points: one weight matrix over the source joints (and the tips' offsets) gives them all
        # in one batched product.
        start, chords = np.array([at[r] for r in plan.roles]), len(plan.chained)
        weights = np.zeros((chords, len(columns)))
        np.add.at(weights, (np.tile(np.arange(chords), 4),
                            np.concatenate([start + plan.b, start + plan.b + 1, start + plan.a, start + plan.a + 1])),
                  np.concatenate([1.0 - plan.fb, plan.fb, plan.fa - 1.0, -plan.fa]))
        on_joints = np.zeros((clip.num_joints, chords))
        np.add.at(on_joints, np.asarray(columns), weights.T)
        d = np.matmul(on_joints.T, src_pos)  # [F, C, 3]
        if tips:
            tip_at, last, offset = (np.array(x) for x in zip(*tips))
            d += np.matmul(weights[:, tip_at], quat.rotate(np.take(src_rot, number[last], axis=1), offset))
        current = quat.rotate(np.take(src_rot, number[plan.source[plan.chained]], axis=1), plan.rest_dir)
        degenerate = np.einsum("fki,fki->fk", d, d)[..., None] < 1e-18
        if np.any(degenerate):
            d = np.where(degenerate, current, d)
        chained = slot[plan.chained]
        world[:, chained] = quat.multiply(quat.between(current, d), np.take(world, chained, axis=1))
    return np.take(world, slot, axis=1)


def _lowest_point(positions: np.ndarray, world: np.ndarray, target: TargetSkeleton, anatomy: Anatomy) -> float:
    """Lowest y over the clip of the skinned sole candidates (joint heads of the feet if none)."""
    if target.sole_points is None:
        feet = [j for s in ("l", "r") for r in (f"foot_{s}", f"toe_{s}") for j in anatomy.chains[r].joints]
        return float(positions[:, feet, 1].min())
    used = np.flatnonzero(target.sole_weights.any(axis=0))
    rest = np.asarray(target.rest)[used]
    # y of joint b's transform applied to p: pos_b.y + r1_b . (p - head_b) = A_b . [p, 1], with A_b
    # = [r1_b, pos_b.y - r1_b . head_b]; blending by the skin weights is then one matrix product.
    q = np.take(world, used, axis=1)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r1 = np.empty(q.shape[:-1] + (3,))  # [F, B, 3]: the middle row of `quat.to_matrix`, alone
    r1[..., 0] = 2 * (x * y + z * w)
    r1[..., 1] = 1 - 2 * (x * x + z * z)
    r1[..., 2] = 2 * (y * z - x * w)
    heads = np.take(positions[..., 1], used, axis=1)
    a = np.concatenate([r1, (heads - np.einsum("fbc,bc->fb", r1, rest))[..., None]], axis=-1)
    homogeneous = np.concatenate([target.sole_points, np.ones((len(target.sole_points), 1))], axis=1)
    m = np.einsum("nb,nc->bcn", target.sole_weights[:, used], homogeneous).reshape(4 * len(used), -1)
    return float((a.reshape(len(a), -1) @ m).min())
