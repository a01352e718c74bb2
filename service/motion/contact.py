"""Per-frame ground contact: feet that touch the floor stay on it, without sliding or floating.

One global lift per clip cannot be right when the source has glitches, jumps or a floor of its
own height. On the retargeted clip (world rotations and joint positions of the target rig):

1. Soles. The rig's sole candidates (support points of each foot, `TargetSkeleton.sole_points`)
   are skinned exactly as a viewer does; per foot and frame, the lowest one gives the foot's
   height, and its *material* motion since the previous frame (the same vertex) the foot's slide:
   a foot rolling from heel to toe moves its lowest point but slides nothing.
2. Contacts, with hysteresis: a foot touches down when it is within `on_height` of the local floor
   (a running low percentile of the lower foot, so a source floor that differs or a few glitch
   frames do not matter) and slides slower than `on_speed`; it lifts off above `off_height` or
   faster than `off_speed`.
3. Root height per frame: the contact feet's height (the higher one, so the other leg bends rather
   than stretches), interpolated across flights, smoothed (Gaussian, `smooth_s`).
4. Pinning by analytic two-bone leg IK (thigh and shin, the knee turning in its own bend plane, the
   foot keeping its world orientation): a planted foot's lowest point is put on y = 0 and its
   material slide is cancelled; the correction fades out over `blend_s` around each contact, and no
   foot is ever left below the floor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d, maximum_filter1d, percentile_filter

from service.geometry import quat
from service.motion.anatomy import Anatomy
from service.motion.skeleton import children, subtree
from service.motion.skinning import blend_of, skin_matrices, used_bones

__all__ = ["ContactSettings", "Contacts", "apply_contact", "footing"]


@dataclass(frozen=True)
class ContactSettings:
    on_height: float = 0.03  # m above the local floor to touch down ...
    off_height: float = 0.06  # ... and to lift off
    on_speed: float = 0.3  # m/s of material slide to touch down ...
    off_speed: float = 0.8  # ... and to lift off
    floor_window_s: float = 2.0
    floor_percentile: float = 10.0
    smooth_s: float = 0.08
    blend_s: float = 0.1


@dataclass
class Contacts:
    """What `apply_contact` did: contact masks [2, F] (left, right), the root height offset [F] (m)
    after the whole clip was lifted by `lift` (m)."""

    mask: np.ndarray
    root_offset: np.ndarray
    lift: float


def _hysteresis(on: np.ndarray, off: np.ndarray) -> np.ndarray:
    """State per frame: set where `on`, cleared where `off`, else the previous state (from False)."""
    event = np.where(on, 1, np.where(off, 0, -1))
    last = np.maximum.accumulate(np.where(event >= 0, np.arange(len(event)), -1))
    return np.where(last >= 0, event[np.maximum(last, 0)] == 1, False)


def _nearest(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest True frame and the distance to it (frames) for every frame."""
    idx = np.arange(len(mask))
    before = np.maximum.accumulate(np.where(mask, idx, -1))
    after = np.minimum.accumulate(np.where(mask, idx, len(mask))[::-1])[::-1]
    d_before = np.where(before >= 0, idx - before, np.iinfo(np.int64).max)
    d_after = np.where(after < len(mask), after - idx, np.iinfo(np.int64).max)
    nearest = np.where(d_before <= d_after, before, after)
    return np.clip(nearest, 0, len(mask) - 1), np.minimum(d_before, d_after)


def _foot_tracks(soles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lowest height [F] and material slide [F, 3] (horizontal, from the previous frame) of one
    foot's skinned sole points [F, N, 3]."""
    lowest = np.argmin(soles[..., 1], axis=1)
    frames = np.arange(len(soles))
    height = soles[frames, lowest, 1]
    slide = np.zeros((len(soles), 3))
    slide[1:] = soles[frames[1:], lowest[1:]] - soles[frames[:-1], lowest[1:]]
    slide[:, 1] = 0.0
    return height, slide


def _skinned_tracks(matrices: np.ndarray, blend: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`_foot_tracks` of the points of `blend` [4B, N] skinned by `matrices` [F*3, 4B]
    (`service.motion.skinning`): every point's height, but x and z of each frame's lowest point
    only, on this frame and the previous (a third of the skinning)."""
    rows = matrices.reshape(-1, 3, matrices.shape[1])
    heights = rows[:, 1] @ blend  # [F, N]
    lowest = np.argmin(heights, axis=1)
    frames = np.arange(len(rows))
    column = blend.T[lowest[1:]]  # [F-1, 4B]: each frame's lowest point
    slide = np.zeros((len(rows), 3))
    slide[1:, ::2] = (np.einsum("fck,fk->fc", rows[1:, ::2], column)
                      - np.einsum("fck,fk->fc", rows[:-1, ::2], column))
    return heights[frames, lowest], slide


def _corrections(mask: np.ndarray, height: np.ndarray, slide: np.ndarray, blend: float) -> np.ndarray:
    """Per frame [F, 3]: the ankle displacement that pins a planted foot (faded out around contacts);
    a zero `slide` pins the height only."""
    held = mask & np.concatenate([[False], mask[:-1]])  # both this frame and the previous in contact
    cumulative = -np.cumsum(np.where(held[:, None], slide, 0.0), axis=0)
    starts = mask & ~np.concatenate([[False], mask[:-1]])
    segment = np.cumsum(starts) - 1
    base = cumulative[np.flatnonzero(starts)]
    pin = np.zeros_like(slide)
    if len(base):
        pin[mask] = cumulative[mask] - base[segment[mask]]
        pin[mask, 1] = -height[mask]
        nearest, distance = _nearest(mask)
        fade = np.clip(1.0 - distance / max(blend, 1.0), 0.0, 1.0)
        pin[~mask] = pin[nearest[~mask]] * fade[~mask, None]
    pin[:, 1] = np.maximum(pin[:, 1], -height)  # never below the floor
    return pin


def _root_offset(masks: np.ndarray, heights: np.ndarray, floor: np.ndarray, sigma: float) -> np.ndarray:
    """Root height change [F] putting the (higher) contact foot on y = 0, smoothed over frames."""
    contact_height = np.where(masks, heights, -np.inf).max(axis=0)
    touching = np.isfinite(contact_height)
    if not touching.any():
        return -floor
    frames = np.arange(len(floor))
    offset = np.interp(frames, frames[touching], -contact_height[touching])
    return gaussian_filter1d(offset, sigma, mode="nearest") if sigma > 0 else offset


@dataclass(frozen=True)
class _Leg:
    """Hip, knee and ankle joints, the leg's joints (`joints`: first those that turn with the thigh
    only, then with the shin, then with the foot, which keeps its world rotation, `sizes` of
    each group), the rest lengths of thigh and shin and the rest bend's normal."""

    hip: int
    knee: int
    ankle: int
    joints: np.ndarray
    sizes: tuple[int, int, int]
    upper: float
    lower: float
    rest_normal: np.ndarray

    @classmethod
    def of(cls, anatomy: Anatomy, kids: list[list[int]], rest: np.ndarray, side: str) -> "_Leg":
        hip, knee = anatomy.chains[f"thigh_{side}"].joints[0], anatomy.chains[f"shin_{side}"].joints[0]
        ankle = anatomy.chains[f"foot_{side}"].joints[0]
        below_knee, below_ankle = set(subtree(kids, knee)), set(subtree(kids, ankle))
        every = sorted(subtree(kids, hip))
        groups = ([j for j in every if j not in below_knee], [j for j in every if j in below_knee and j not in below_ankle],
                  [j for j in every if j in below_ankle])
        thigh, shin = rest[knee] - rest[hip], rest[ankle] - rest[knee]
        return cls(hip, knee, ankle, np.array(sum(groups, []), dtype=np.int64), tuple(len(g) for g in groups),
                   float(np.linalg.norm(thigh)), float(np.linalg.norm(shin)), np.cross(thigh, shin))


def _two_bone(world: np.ndarray, positions: np.ndarray, legs: list[_Leg], targets: list[np.ndarray],
              frames: list[np.ndarray]) -> list[np.ndarray]:
    """Move the ankle of each of `legs` to its `targets` [f, 3] at its `frames`, in place: the knee
    bends in its current plane (the rest bend's when straight), the thigh swings by the shortest
    arc, the foot keeps its world rotation. Returns per leg how far each target was out of reach.
    Legs with groups of the same sizes (left and right) are moved in one batch, one row per
    (frame, leg)."""
    out: list[np.ndarray] = [np.zeros(0)] * len(legs)
    for sizes in dict.fromkeys(leg.sizes for leg in legs):
        batch = [i for i, leg in enumerate(legs) if leg.sizes == sizes and len(frames[i])]
        if not batch:
            continue
        count = [len(frames[i]) for i in batch]
        each = lambda value: np.repeat(np.array([value(legs[i]) for i in batch]), count, axis=0)  # noqa: E731
        rows = np.concatenate([frames[i] for i in batch])
        sub = (rows[:, None], each(lambda leg: leg.joints))
        hip, knee, ankle = (each(lambda leg, k=k: getattr(leg, k)) for k in ("hip", "knee", "ankle"))
        upper, lower = each(lambda leg: leg.upper), each(lambda leg: leg.lower)
        reached = _bend_and_swing(world, positions, sub, sizes, (rows, hip, knee, ankle), upper, lower,
                                  each(lambda leg: leg.rest_normal), np.concatenate([targets[i] for i in batch]))
        for i, part in zip(batch, np.split(reached, np.cumsum(count)[:-1])):
            out[i] = part
    return out


def _bend_and_swing(world: np.ndarray, positions: np.ndarray, sub: tuple, sizes: tuple[int, int, int],
                    joints: tuple, upper: np.ndarray, lower: np.ndarray, rest_normal: np.ndarray,
                    target: np.ndarray) -> np.ndarray:
    """`_two_bone` on rows: `sub` indexes each row's leg joints (frame, joint), `joints` holds the
    rows' frames and their hip, knee and ankle joints, the rest are per row."""
    rows, hip, knee, ankle = joints
    count = world.shape[1]
    if not (world.flags.c_contiguous and positions.flags.c_contiguous):
        raise ValueError("world rotations and positions are updated in place through flat views")
    # (frame, joint) rows of the flat views: 1-d gathers by np.take are several times faster than
    # the 2-d fancy indexing
    flat_w, flat_p = world.reshape(-1, 4), positions.reshape(-1, 3)
    at = sub[0] * count + sub[1]
    w, p = np.take(flat_w, at, axis=0), np.take(flat_p, at, axis=0)
    h, k, a = (np.take(flat_p, rows * count + j, axis=0) for j in (hip, knee, ankle))
    u, v = k - h, a - k
    normal = quat.cross(u, v)
    small = np.linalg.norm(normal, axis=1) < 1e-3 * upper * lower
    if np.any(small):  # straight: the rest bend's plane
        normal[small] = quat.rotate(np.take(flat_w, rows[small] * count + hip[small], axis=0), rest_normal[small])
    normal = quat.unit(normal)
    wanted_reach = np.linalg.norm(target - h, axis=1)
    reach = np.clip(wanted_reach, abs(upper - lower) + 1e-4, (upper + lower) * (1 - 1e-5))
    current = np.arccos(np.clip(np.einsum("fi,fi->f", -u, v) / (upper * lower), -1.0, 1.0))
    wanted = np.arccos(np.clip((upper ** 2 + lower ** 2 - reach ** 2) / (2 * upper * lower), -1.0, 1.0))
    bend = quat.from_axis_angle(normal, current - wanted)
    a_bent = k + quat.rotate(bend, v)
    swing = quat.between(a_bent - h, target - h)
    new_a = h + quat.rotate(swing, a_bent - h)
    shin = slice(sizes[0], sizes[0] + sizes[1])
    p[:, sizes[0] + sizes[1]:] += (new_a - a)[:, None]
    w[:, shin] = quat.multiply(bend[:, None], w[:, shin])
    p[:, shin] = k[:, None] + quat.rotate(bend[:, None], p[:, shin] - k[:, None])
    turned = slice(0, sizes[0] + sizes[1])
    w[:, turned] = quat.multiply(swing[:, None], w[:, turned])
    p[:, turned] = h[:, None] + quat.rotate(swing[:, None], p[:, turned] - h[:, None])
    flat_w[at], flat_p[at] = w, p
    return np.maximum(wanted_reach - reach, 0.0)


def apply_contact(world: np.ndarray, positions: np.ndarray, root_translation: np.ndarray, rest: np.ndarray,
                  parents: np.ndarray, anatomy: Anatomy, sole_points: np.ndarray, sole_weights: np.ndarray,
                  fps: float, settings: ContactSettings = ContactSettings(), pin_slide: bool = True) -> Contacts:
    """Contacts, root heights and leg IK on a retargeted clip, in place (see module doc), after
    lifting the whole clip so that its lowest sole point touches y = 0 (`Contacts.lift`; the
    soles skinned for the contacts give it, so `retarget` does not skin them once more for it).

    `world` [F, J, 4] and `positions` [F, J, 3] are the rig's world rotations and joint heads,
    `root_translation` [F, 3] the root joint's translation, `rest` [J, 3] the bind pose. Without
    `pin_slide` (a clip played in place, whose feet must glide back under a fixed root) planted
    feet are held on the floor but not against sliding."""
    kids = children(parents)
    side_of = np.sign(sole_points[:, 0] - rest[anatomy.hips][0])
    sides = []  # per foot: its sole candidates' bones and skinning blend (`service.motion.skinning`)
    for sign in (1.0, -1.0):
        used = used_bones(sole_weights[side_of == sign])
        sides.append((used, blend_of(sole_points[side_of == sign], sole_weights[side_of == sign], rest, used)))

    def foot_tracks() -> list[tuple[np.ndarray, np.ndarray]]:
        return [_skinned_tracks(skin_matrices(world, positions, used), blend) for used, blend in sides]

    tracks = foot_tracks()
    lift = -float(min(t[0].min() for t in tracks))  # first the clip's lowest sole point onto the floor
    positions[..., 1] += lift
    root_translation[:, 1] += lift
    heights = np.stack([t[0] for t in tracks]) + lift
    speeds = np.stack([np.linalg.norm(t[1], axis=1) * fps for t in tracks])
    window = max(3, int(round(settings.floor_window_s * fps)) | 1)
    floor = percentile_filter(heights.min(axis=0), settings.floor_percentile, size=window, mode="nearest")
    above = heights - floor[None]
    on = (above < settings.on_height) & (speeds < settings.on_speed)
    off = (above > settings.off_height) | (speeds > settings.off_speed)
    masks = np.stack([_hysteresis(on[i], off[i]) for i in range(2)])
    offset = _root_offset(masks, heights, floor, settings.smooth_s * fps)
    positions[..., 1] += offset[:, None]
    root_translation[:, 1] += offset
    heights += offset[None]
    legs = [_Leg.of(anatomy, kids, rest, side) for side in ("l", "r")]
    passes = 2  # the second pins what the first left (soles weighted to the shin moved with the knee)
    attempt = 0
    while attempt < passes:
        if attempt:  # what the previous pass left (shin-weighted soles, a lowered root): pin it too
            tracks = foot_tracks()
            heights = np.stack([t[0] for t in tracks])
        short = np.zeros(len(offset))
        frames, targets = [], []
        for i, leg in enumerate(legs):
            slide = tracks[i][1] if pin_slide else np.zeros_like(tracks[i][1])
            pin = _corrections(masks[i], heights[i], slide, settings.blend_s * fps)
            frames.append(np.flatnonzero(np.abs(pin).max(axis=1) > 1e-6))
            targets.append(positions[frames[i], leg.ankle] + pin[frames[i]])
        for at, reached in zip(frames, _two_bone(world, positions, legs, targets, frames)):
            short[at] = np.maximum(short[at], reached)
        attempt += 1
        if attempt == 1 and short.max() > 1e-4:  # a planted foot out of reach: lower the root there
            size = max(1, int(round(settings.blend_s * fps)))
            drop = gaussian_filter1d(maximum_filter1d(short, 2 * size + 1), size / 2.0, mode="nearest")
            positions[..., 1] -= drop[:, None]
            root_translation[:, 1] -= drop
            offset -= drop
            passes = 3
    return Contacts(mask=masks, root_offset=offset, lift=lift)


def footing(feet: list[np.ndarray], masks: np.ndarray) -> dict[str, float]:
    """Figures of skinned foot vertices `feet` (per foot [F, N, 3]) over contact `masks` [2, F]:
    the median lowest point of planted feet (m), the largest and 99th-percentile slide of a planted
    foot's lowest vertex per frame (m, the same vertex on consecutive contact frames), the lowest
    point of any foot over the clip (m) and the share of frames with a foot planted."""
    lows, slides = [], []
    for soles, mask in zip(feet, masks):
        height, slide = _foot_tracks(soles)
        held = mask & np.concatenate([[False], mask[:-1]])
        lows.append(height[mask])
        slides.append(np.linalg.norm(slide[held], axis=1))
    low, slide = np.concatenate(lows), np.concatenate(slides)
    lowest = min(float(f[..., 1].min()) for f in feet)
    return {"contact_median_lowest_m": float(np.median(low)) if len(low) else float("nan"),
            "contact_slide_max_m": float(slide.max()) if len(slide) else 0.0,
            "contact_slide_p99_m": float(np.percentile(slide, 99)) if len(slide) else 0.0,
            "lowest_m": lowest, "contact_share": float(masks.any(axis=0).mean())}
