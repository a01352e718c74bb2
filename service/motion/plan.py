"""The retarget's plan: how each target joint is driven (see `service.motion.retarget`).

Per target joint: its kind (following its parent, a hub, a chain joint following a source bone
direction, or a rotation only), its `S_ref` source joint and its constant rest correction `C_j`;
per chain joint, its source bone's rest direction and where that bone starts and ends on the
source chain. Upper arms and thighs whose elbow (knee) hinge is known on both skeletons align
hinge onto hinge (`_hinges`). It depends on the two skeletons and the clip's hinges only, and
runs on every retarget, so it works on all joints of a depth (all limbs) at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.geometry import quat
from service.motion.anatomy import CHAIN_ROLES, Anatomy
from service.motion.match import Mapping, chain_correspondence, segment_at
from service.motion.skeleton import Motion, ancestors

__all__ = ["FOLLOW", "HUB", "CHAIN", "ROTATE", "Plan", "make_plan"]

FOLLOW, HUB, CHAIN, ROTATE = 0, 1, 2, 3
# Elbow / knee hinge alignment: the target's rest bend must exceed this (sine), the source's
# joint must bend past this in the clip with its rotation axes this concentrated (eigenvalue ratio).
_MIN_REST_BEND = np.sin(np.radians(4.0))
_MIN_SOURCE_BEND_DEG = 30.0
_MAX_HINGE_SPREAD = 0.1
# The hinge axes come from at least this many evenly spaced frames of the clip (every 3rd of 131_01's
# 994, every 11th of 01_01's 2752): on the CMU clips the output moves < 1e-7 m from using all frames.
_HINGE_SAMPLES = 250



@dataclass(frozen=True)
class Plan:
    """What drives each target joint [J]: its kind, S_ref source joint (-1: none) and C_j; for
    the joints following a source bone (`chained` [C]), that bone's rest direction u_j [C, 3], its
    chain, and the source chain segments and fractions at its start (`a`) and end (`b`)."""

    kind: np.ndarray
    source: np.ndarray
    correction: np.ndarray
    chained: np.ndarray
    roles: list[str]
    rest_dir: np.ndarray
    a: np.ndarray  # [C] segment index
    fa: np.ndarray  # [C] fraction along it
    b: np.ndarray
    fb: np.ndarray


def _frames(left: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Orthonormal columns (left, up, forward) [n, 3, 3] from left and rough up vectors [n, 3]."""
    x = left / np.sqrt(np.einsum("ni,ni->n", left, left))[:, None]
    y = up - np.einsum("ni,ni->n", up, x)[:, None] * x
    y = y / np.sqrt(np.einsum("ni,ni->n", y, y))[:, None]
    return np.stack([x, y, quat.cross(x, y)], axis=2)


def _hub_frames(anatomy: Anatomy) -> np.ndarray:
    """Frames [2, 3, 3] of the hips and the chest (`_frames`)."""
    rest, ch = anatomy.rest, anatomy.chains
    first = lambda role: rest[ch[role].joints[0]]  # noqa: E731
    return _frames(np.stack([first("thigh_l") - first("thigh_r"), first("upperarm_l") - first("upperarm_r")]),
                   np.stack([rest[anatomy.chest] - rest[anatomy.hips], rest[anatomy.head] - rest[anatomy.chest]]))


def _lerp_point(points: np.ndarray, at: tuple[int, float]) -> np.ndarray:
    k, f = at
    return points[..., k, :] * (1.0 - f) + points[..., k + 1, :] * f


def make_plan(mapping: Mapping, target_parents: np.ndarray, motion: Motion) -> Plan:
    """The plan of the module doc (this runs on every retarget: the corrections of all joints at
    the same depth are computed at once)."""
    src, tgt = mapping.source, mapping.target
    parents = np.asarray(target_parents)
    count = len(parents)
    kind = np.full(count, FOLLOW)
    source = np.full(count, -1)
    hubs = [tgt.hips, tgt.chest]
    rows = {}  # chain joint: (role, u_j unnormalised, a, b); a later chain's claim wins
    for role in CHAIN_ROLES:
        s_pts, s_arc = src.chains[role].points(src.rest), src.arc(role)
        for j, s, lo, hi in chain_correspondence(src, tgt, role):
            if j in hubs or s is None:
                continue
            source[j] = s
            rows.pop(j, None)
            if math.isnan(lo):  # rotation only: no source bone direction to follow
                kind[j] = ROTATE
                continue
            a, b = segment_at(s_arc, lo), segment_at(s_arc, hi)
            kind[j] = CHAIN
            rows[j] = (role, _lerp_point(s_pts, b) - _lerp_point(s_pts, a), (*a, *b))
    kind[hubs], source[hubs] = HUB, [src.hips, src.chest]
    roles = [r[0] for r in rows.values()]
    rest_dir, ends = np.array([r[1] for r in rows.values()]).reshape(-1, 3), [r[2] for r in rows.values()]
    rest_dir = rest_dir / np.linalg.norm(rest_dir, axis=1)[:, None]
    ends = np.array(ends, dtype=float).reshape(-1, 4)
    correction = np.empty((count, 4))
    correction[hubs] = quat.from_matrix(_hub_frames(src) @ _hub_frames(tgt).transpose(0, 2, 1))
    # Chain joints: bone v_j (rest, to the next chain point) onto u_j; upper arms and thighs with
    # a known hinge on both sides: bone onto bone and elbow (knee) hinge onto hinge.
    chained = np.array(list(rows), dtype=np.int64)
    ends_of = {r: tgt.chains[r].points(tgt.rest) for r in set(roles)}  # a bone ends at the next chain point
    bone = np.array([ends_of[r][tgt.chains[r].owners.index(j) + 1] for j, r in zip(chained, roles)]).reshape(-1, 3)
    bone -= tgt.rest[chained]
    hinges = _hinges(motion, src, tgt)
    hinged = [i for i, r in enumerate(roles) if r in hinges and abs(quat.unit(bone[i]) @ hinges[r][0]) < 0.9]
    if hinged:
        t_hinge, s_hinge = (np.array([hinges[roles[i]][k] for i in hinged]) for k in (0, 1))
        target_frame, source_frame = _frames(t_hinge, bone[hinged]), _frames(s_hinge, rest_dir[hinged])
        correction[chained[hinged]] = quat.from_matrix(source_frame @ target_frame.transpose(0, 2, 1))
    along = np.full(count, -1)  # row in `chained` of each chain joint whose correction comes from its parent's
    free = np.ones(len(chained), dtype=bool)
    free[hinged] = False
    along[chained[free]] = np.flatnonzero(free)
    # Joints other than chains and hubs copy their parent's correction, so a free chain joint's
    # comes from its nearest chain or hub ancestor (`anchor`): computed in rounds of depth along
    # those (a handful), then copied down to the rest.
    carries = (kind == CHAIN) | (kind == HUB)
    anchor, depth = np.full(count, -1), np.zeros(count, dtype=np.int64)
    for j in range(count):  # parents first
        p = int(parents[j])
        anchor[j] = -1 if p < 0 else (p if carries[p] else anchor[p])
        if along[j] >= 0:
            depth[j] = 1 + (depth[anchor[j]] if anchor[j] >= 0 else 0)
    for d in range(1, int(depth.max(initial=0)) + 1):
        joints = np.flatnonzero(depth == d)
        parent_c = np.where((anchor[joints] < 0)[:, None], quat.identity(), correction[anchor[joints]])
        row = along[joints]
        arc = quat.between(quat.rotate(parent_c, bone[row]), rest_dir[row])  # between() normalises
        correction[joints] = quat.multiply(arc, parent_c)
    copied = np.flatnonzero(~carries)
    correction[copied] = np.where((anchor[copied] < 0)[:, None], quat.identity(), correction[anchor[copied]])
    return Plan(kind, source, correction, chained, roles, rest_dir, ends[:, 0].astype(np.int64), ends[:, 1],
                 ends[:, 2].astype(np.int64), ends[:, 3])


def _hinges(motion: Motion, src: Anatomy, tgt: Anatomy) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{upper role: (target hinge, source hinge)} for elbows and knees whose axis is known in both.

    Target: the rest bend (MakeHuman's A-pose bends elbows ~40 deg, knees ~8 deg), oriented so
    flexion is a positive turn. Source: the principal axis of the elbow's (knee's) rotation over
    the clip, expressed in the upper bone's rest frame (= world rest frame), flexion positive.
    Without a clear axis on either side the shortest-arc propagation is kept. The source limbs
    are analysed all at once (`_source_hinges`).
    """
    limbs = [(f"{a}_{s}", f"{b}_{s}") for s in ("l", "r") for a, b in (("upperarm", "forearm"), ("thigh", "shin"))]
    bones = [[tgt.chains[r].points(tgt.rest)[[0, -1]] for r in limb] for limb in limbs]
    up, low = (quat.unit(np.array([b[k][1] - b[k][0] for b in bones])) for k in (0, 1))
    bend = quat.cross(up, low)
    bent = np.linalg.norm(bend, axis=1) >= _MIN_REST_BEND
    found = _source_hinges(motion, src, [limb for limb, b in zip(limbs, bent) if b])
    return {upper: (quat.unit(bend[i]), found[upper]) for i, (upper, _) in enumerate(limbs) if upper in found}


def _source_hinges(motion: Motion, src: Anatomy, limbs: list[tuple[str, str]]) -> dict[str, np.ndarray]:
    """{upper role: the source hinge axis} of the limbs (upper, lower) where the clip shows one."""
    step = max(1, motion.num_frames // _HINGE_SAMPLES)
    uppers, turns, dirs = [], [], []
    for upper, lower in limbs:
        if not src.chains[upper].owners or not src.chains[lower].owners:
            continue
        top, joint = src.chains[upper].owners[-1], src.chains[lower].owners[0]
        above = ancestors(motion.parents, joint)
        if top not in above[1:]:
            continue
        below = above[: above.index(top)][::-1]  # from the child of `top` down to the elbow (knee)
        q = motion.rotations[::step, below[0]]
        for j in below[1:]:
            q = quat.multiply(q, motion.rotations[::step, j])
        up, low = src.chains[upper].points(src.rest), src.chains[lower].points(src.rest)
        uppers.append(upper)
        turns.append(q)
        dirs.append((up[-1] - up[0], low[-1] - low[0]))
    if not uppers:
        return {}
    q = np.stack(turns)  # [L, n, 4]
    q = np.where(q[..., 3:4] < 0, -q, q)
    sin = np.sqrt(np.einsum("lni,lni->ln", q[..., :3], q[..., :3]))
    angle = 2.0 * np.arctan2(sin, q[..., 3])
    axis_angle = q[..., :3] / np.maximum(sin, 1e-12)[..., None] * angle[..., None]
    values, vectors = np.linalg.eigh(np.matmul(axis_angle.transpose(0, 2, 1), axis_angle))
    axis = vectors[..., -1]  # [L, 3]
    # Flexion is a positive turn: the upper bone direction turns towards the lower bone's.
    up_dir, low_dir = (quat.unit(np.array([d[k] for d in dirs])) for k in (0, 1))
    # (up x posed lower) . axis, as posed lower . (axis x up): one small cross product per limb
    flex = np.einsum("lni,li->ln", quat.rotate(q, low_dir[:, None]), quat.cross(axis, up_dir))
    sign = np.where(np.sum(flex * angle, axis=1) >= 0, 1.0, -1.0)
    clear = ((angle.max(axis=1) >= np.radians(_MIN_SOURCE_BEND_DEG)) & (values[:, -1] > 0)
             & (values[:, -2] <= _MAX_HINGE_SPREAD * values[:, -1]))
    return {u: axis[i] * sign[i] for i, u in enumerate(uppers) if clear[i]}
