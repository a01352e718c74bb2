"""The built-in clips: parametric motions authored by the project itself, generated procedurally.

Nothing here is captured or downloaded. Each clip is generated on one canonical human skeleton
(`SKELETON`: 22 joints, metres, Y up, facing +Z, +X the character's left, hips at 0.95 m, T-pose
rest, joint names in the common Mixamo/MotionBuilder style so retargeters recognise them):

* the legs are posed by analytic two-bone IK from planned foot trajectories: a stance foot stays
  planted on the floor (y = 0 under the ball and toes), rolls from heel to toe, and the pelvis
  height is the highest one both legs can reach (a smooth minimum), so feet touch the floor without
  sliding or sinking;
* gaits alternate the legs half a cycle apart, the arms counter-swing against them and the pelvis
  and thorax counter-rotate;
* looping clips hold a whole number of cycles and leave out the frame that would repeat the
  first one (the root of `walk` and `run` keeps moving forward; `in_place` removes that).

`BUILTIN` lists them; `service.motion.library` writes them as BVH files.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from service.geometry import quat
from service.motion.skeleton import Motion

FPS = 30.0

# ----------------------------------------------------------------------------- the skeleton

# name, parent, offset (m, T-pose). Parents come before children (the BVH parser's order).
SKELETON: tuple[tuple[str, str | None, tuple[float, float, float]], ...] = (
    ("Hips", None, (0.0, 0.95, 0.0)),
    ("LeftUpLeg", "Hips", (0.09, -0.06, 0.0)),
    ("LeftLeg", "LeftUpLeg", (0.0, -0.41, 0.0)),
    ("LeftFoot", "LeftLeg", (0.0, -0.40, 0.0)),
    ("LeftToeBase", "LeftFoot", (0.0, -0.08, 0.13)),
    ("RightUpLeg", "Hips", (-0.09, -0.06, 0.0)),
    ("RightLeg", "RightUpLeg", (0.0, -0.41, 0.0)),
    ("RightFoot", "RightLeg", (0.0, -0.40, 0.0)),
    ("RightToeBase", "RightFoot", (0.0, -0.08, 0.13)),
    ("Spine", "Hips", (0.0, 0.10, 0.0)),
    ("Spine1", "Spine", (0.0, 0.12, 0.0)),
    ("Spine2", "Spine1", (0.0, 0.13, 0.0)),
    ("Neck", "Spine2", (0.0, 0.16, 0.0)),
    ("Head", "Neck", (0.0, 0.10, 0.01)),
    ("LeftShoulder", "Spine2", (0.03, 0.12, 0.0)),
    ("LeftArm", "LeftShoulder", (0.15, 0.0, 0.0)),
    ("LeftForeArm", "LeftArm", (0.28, 0.0, 0.0)),
    ("LeftHand", "LeftForeArm", (0.26, 0.0, 0.0)),
    ("RightShoulder", "Spine2", (-0.03, 0.12, 0.0)),
    ("RightArm", "RightShoulder", (-0.15, 0.0, 0.0)),
    ("RightForeArm", "RightArm", (-0.28, 0.0, 0.0)),
    ("RightHand", "RightForeArm", (-0.26, 0.0, 0.0)),
)
END_SITES = {"LeftToeBase": (0.0, 0.0, 0.06), "RightToeBase": (0.0, 0.0, 0.06), "Head": (0.0, 0.19, 0.0),
             "LeftHand": (0.17, 0.0, 0.0), "RightHand": (-0.17, 0.0, 0.0)}
NAMES = [s[0] for s in SKELETON]
J = {name: i for i, name in enumerate(NAMES)}
PARENTS = np.array([-1 if p is None else J[p] for _, p, _ in SKELETON])
OFFSETS = np.array([o for _, _, o in SKELETON], dtype=float)

THIGH = 0.41
SHIN = 0.40
HIP_HEIGHT = 0.95
BALL = np.array([0.0, -0.08, 0.13])  # ball of the foot from the ankle (foot frame); on the floor at rest
HEEL = np.array([0.0, -0.08, -0.05])  # heel from the ankle: on the floor at rest
FOOT_LENGTH = float(BALL[2] - HEEL[2])
ARM_DOWN = 78.0  # degrees the arms are lowered from the T-pose when hanging


def _rot(axis: str, degrees: ArrayLike) -> np.ndarray:
    """Rotations [F, 4] (or [4]) about a canonical axis by angles in degrees."""
    a = np.asarray(degrees, dtype=float)
    vec = np.zeros((*a.shape, 3))
    vec[..., "XYZ".index(axis)] = 1.0
    return quat.from_axis_angle(vec, np.radians(a))


def _mul(*qs: np.ndarray) -> np.ndarray:
    out = qs[0]
    for q in qs[1:]:
        out = quat.multiply(out, q)
    return out


def _smoothstep(x: ArrayLike) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _ramp(t: ArrayLike, t0: float, t1: float) -> np.ndarray:
    """0 before t0, 1 after t1, smooth in between."""
    return _smoothstep((np.asarray(t, dtype=float) - t0) / (t1 - t0))


def _softmin(values: np.ndarray, tau: float, axis: int = 0) -> np.ndarray:
    """Smooth minimum, never above the true minimum."""
    m = values.min(axis=axis, keepdims=True)
    return (m - tau * np.log(np.exp(-(values - m) / tau).sum(axis=axis, keepdims=True))).squeeze(axis)


class _PoseTracks:
    """A clip being authored: per-frame local rotations and root position, set joint by joint."""

    def __init__(self, frames: int):
        self.frames = frames
        self.rot = quat.identity((frames, len(NAMES)))
        self.root = np.tile(OFFSETS[0], (frames, 1))

    def set(self, name: str, q: np.ndarray) -> None:
        self.rot[:, J[name]] = np.broadcast_to(q, (self.frames, 4))

    def motion(self) -> Motion:
        return Motion(names=list(NAMES), parents=PARENTS.copy(), offsets=OFFSETS.copy(), frame_time=1.0 / FPS,
                      root_positions=self.root.copy(), rotations=quat.make_continuous(quat.normalize(self.rot)),
                      end_sites={J[n]: np.array(o) for n, o in END_SITES.items()})


# ----------------------------------------------------------------------------- legs


@dataclass
class _Foot:
    """Planned foot: the ball's world position [F, 3], pitch (deg, + = heel up) and toe bend (deg)."""

    ball: np.ndarray
    pitch: np.ndarray
    toe: np.ndarray

    def rotation(self) -> np.ndarray:
        return _rot("X", self.pitch)

    def ankle(self) -> np.ndarray:
        """Ankle target: the foot pivots about the ball (heel up) or the heel (toes up)."""
        q = self.rotation()
        heel_pivot = self.ball + np.array([0.0, 0.0, -FOOT_LENGTH])
        about_ball = self.ball - quat.rotate(q, BALL)
        about_heel = heel_pivot - quat.rotate(q, HEEL)
        return np.where((self.pitch >= 0)[:, None], about_ball, about_heel)


def _hip_joint(pose: _PoseTracks, side: str) -> np.ndarray:
    return pose.root + quat.rotate(pose.rot[:, 0], OFFSETS[J[f"{side}UpLeg"]])


def _reach_bound(pose: _PoseTracks, side: str, ankle: np.ndarray, reach: float) -> np.ndarray:
    """Highest root y [F] at which the leg still reaches `ankle` with length `reach`."""
    offset = quat.rotate(pose.rot[:, 0], OFFSETS[J[f"{side}UpLeg"]])
    horizontal = ankle[:, [0, 2]] - (pose.root[:, [0, 2]] + offset[:, [0, 2]])
    flat = np.minimum(np.linalg.norm(horizontal, axis=1), 0.999 * reach)
    return ankle[:, 1] - offset[:, 1] + np.sqrt(reach ** 2 - flat ** 2)


def _solve_leg(pose: _PoseTracks, side: str, foot: _Foot) -> None:
    """Two-bone IK: hip abduction (Z) then flexion (X), knee flexion (X), ankle to the foot's rotation."""
    ankle = foot.ankle()
    root_q = pose.rot[:, 0]
    d = quat.rotate(quat.conjugate(root_q), ankle - _hip_joint(pose, side))  # in the pelvis frame
    beta = np.arctan2(d[:, 0], -d[:, 1])
    d = quat.rotate(quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), -beta), d)
    dist = np.clip(np.linalg.norm(d, axis=1), abs(THIGH - SHIN) + 1e-3, (THIGH + SHIN) * (1 - 1e-6))
    phi = np.arctan2(d[:, 2], -d[:, 1])
    alpha = np.arccos(np.clip((THIGH ** 2 + dist ** 2 - SHIN ** 2) / (2 * THIGH * dist), -1, 1))
    knee = math.pi - np.arccos(np.clip((THIGH ** 2 + SHIN ** 2 - dist ** 2) / (2 * THIGH * SHIN), -1, 1))
    z, x = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    upleg = quat.multiply(quat.from_axis_angle(z, beta), quat.from_axis_angle(x, -(phi + alpha)))
    leg = quat.from_axis_angle(x, knee)
    pose.set(f"{side}UpLeg", upleg)
    pose.set(f"{side}Leg", leg)
    shin_world = _mul(root_q, upleg, leg)
    pose.set(f"{side}Foot", quat.multiply(quat.conjugate(shin_world), foot.rotation()))
    pose.set(f"{side}ToeBase", _rot("X", foot.toe))


def _standing_foot(frames: int, side: str) -> _Foot:
    x = OFFSETS[J[f"{side}UpLeg"], 0] * 1.05
    ball = np.tile([x, 0.0, BALL[2]], (frames, 1))
    return _Foot(ball, np.zeros(frames), np.zeros(frames))


def _legs(pose: _PoseTracks, feet: dict[str, _Foot], reach: float, tau: float,
          ceiling: ArrayLike | None = None) -> None:
    """Set the root height (highest both legs reach, at most `ceiling`) and solve both legs."""
    bounds = [_reach_bound(pose, side, foot.ankle(), reach) for side, foot in feet.items()]
    if ceiling is not None:
        bounds.append(np.asarray(ceiling, dtype=float))
    pose.root[:, 1] = _softmin(np.stack(bounds), tau)
    for side, foot in feet.items():
        _solve_leg(pose, side, foot)


def _gait_foot(t: np.ndarray, period: float, offset: float, stride: float, speed: float, stance: float,
               lift: float, x: float, lead: float, heel_strike: float, toe_off: float, roll: float) -> _Foot:
    """One foot of a gait. Phase 0 is its touchdown; it is planted until `stance` (fraction of the
    cycle) and swings forward by `stride` (m) in the rest. `lead`: how far ahead of the pelvis (m)
    the ball lands; `roll`: phase at which the heel starts to lift before toe-off."""
    phase_total = t / period + offset
    cycle = np.floor(phase_total)
    p = phase_total - cycle
    plant = cycle * stride + lead + speed * period * (-offset)  # ball z while planted in this cycle
    swing = np.clip((p - stance) / (1.0 - stance), 0.0, 1.0)
    in_swing = p >= stance
    z = np.where(in_swing, plant + stride * _smoothstep(swing), plant)
    y = np.where(in_swing, lift * np.sin(math.pi * swing ** 0.8) ** 1.5, 0.0)
    # pitch: toes up at touchdown, flat, heel rising from `roll` to toe-off, back to toes up in the air
    pitch = np.where(p < 0.08, -heel_strike * (1 - _smoothstep(p / 0.08)), 0.0)
    pitch = np.where((p >= roll) & ~in_swing, toe_off * _smoothstep((p - roll) / (stance - roll)), pitch)
    pitch = np.where(in_swing, toe_off + (-heel_strike - toe_off) * _smoothstep(swing / 0.7), pitch)
    toe = np.where(~in_swing, -np.maximum(pitch, 0.0), -toe_off * (1 - _smoothstep(swing / 0.3)))
    ball = np.stack([np.full_like(t, x), y, z], axis=1)
    return _Foot(ball, pitch, toe)


# ----------------------------------------------------------------------------- upper body


def _arms(pose: _PoseTracks, swing_l: ArrayLike, swing_r: ArrayLike, elbow_l: ArrayLike, elbow_r: ArrayLike,
          down_l: ArrayLike = ARM_DOWN, down_r: ArrayLike = ARM_DOWN) -> None:
    """Hanging arms: lowered from the T-pose, swung about X (+ = backwards), elbows bent forwards."""
    pose.set("LeftArm", _mul(_rot("X", swing_l), _rot("Z", -np.asarray(down_l, dtype=float))))
    pose.set("RightArm", _mul(_rot("X", swing_r), _rot("Z", np.asarray(down_r, dtype=float))))
    pose.set("LeftForeArm", _rot("Y", -np.asarray(elbow_l, dtype=float)))
    pose.set("RightForeArm", _rot("Y", np.asarray(elbow_r, dtype=float)))
    pose.set("LeftHand", _rot("Z", -5.0))
    pose.set("RightHand", _rot("Z", 5.0))


def _torso(pose: _PoseTracks, lean: ArrayLike, twist: ArrayLike, side_bend: ArrayLike = 0.0,
           head_pitch: ArrayLike = 0.0, head_yaw: ArrayLike = 0.0) -> None:
    """Spine lean (+ = forwards, about X), thorax twist (about Y) and bend (about Z), spread over
    the three spine joints; neck and head keep the gaze level."""
    lean, twist, side_bend = (np.asarray(v, dtype=float) for v in (lean, twist, side_bend))
    for name, share in (("Spine", 0.3), ("Spine1", 0.35), ("Spine2", 0.35)):
        pose.set(name, _mul(_rot("Y", twist * share), _rot("X", lean * share), _rot("Z", side_bend * share)))
    pose.set("Neck", _mul(_rot("Y", -0.5 * twist), _rot("X", -0.4 * lean), _rot("Z", -0.5 * side_bend)))
    pose.set("Head", _mul(_rot("Y", np.asarray(head_yaw) - 0.3 * twist),
                          _rot("X", np.asarray(head_pitch) - 0.4 * lean), _rot("Z", -0.5 * side_bend)))


def _times(seconds: float) -> np.ndarray:
    return np.arange(int(round(seconds * FPS))) / FPS


# ----------------------------------------------------------------------------- the clips


def _gait(cycles: int, period: float, speed: float, stance: float, lift: float, reach: float, lean: float,
          arm_swing: float, elbow: float, elbow_swing: float, pelvis_yaw: float, pelvis_roll: float,
          bob: float | None, heel_strike: float, toe_off: float, roll: float, lead: float, width: float) -> Motion:
    t = _times(cycles * period)
    pose = _PoseTracks(len(t))
    w = 2 * math.pi * t / period  # left foot touches down at w = 0
    stride = speed * period
    pose.root[:, 0] = 0.015 * np.sin(w + 0.5 * math.pi) * (1.0 if bob is None else 0.3)  # over the stance foot
    pose.root[:, 2] = speed * t
    yaw = -pelvis_yaw * np.cos(w)  # left hip forwards at left touchdown
    roll_angle = pelvis_roll * np.sin(2 * w - 0.3)
    pose.set("Hips", _mul(_rot("Y", yaw), _rot("Z", roll_angle), _rot("X", 0.4 * lean)))
    feet = {side: _gait_foot(t, period, offset, stride, speed, stance, lift,
                             sign * width, lead, heel_strike, toe_off, roll)
            for side, offset, sign in (("Left", 0.0, 1.0), ("Right", -0.5, -1.0))}
    ceiling = None
    if bob is not None:  # running: lowest at mid-stance, highest in flight
        mid = 0.5 * stance
        ceiling = HIP_HEIGHT - 0.06 - bob * np.cos(2 * (w - 2 * math.pi * mid))
    _legs(pose, feet, reach, 0.008, ceiling)
    _torso(pose, 0.6 * lean, -1.2 * yaw, 0.0, head_pitch=0.0)
    swing = arm_swing * np.cos(w)  # left arm back when the left leg is forwards
    _arms(pose, swing, -swing, elbow + elbow_swing * (1 - np.cos(w)) / 2, elbow + elbow_swing * (1 + np.cos(w)) / 2)
    return pose.motion()


def walk() -> Motion:
    return _gait(cycles=3, period=1.0, speed=1.2, stance=0.6, lift=0.06, reach=0.985 * (THIGH + SHIN), lean=3.0,
                 arm_swing=18.0, elbow=12.0, elbow_swing=14.0, pelvis_yaw=5.0, pelvis_roll=3.0, bob=None,
                 heel_strike=15.0, toe_off=35.0, roll=0.40, lead=0.40, width=0.085)


def run() -> Motion:
    return _gait(cycles=4, period=0.7, speed=3.0, stance=0.3, lift=0.22, reach=0.985 * (THIGH + SHIN), lean=9.0,
                 arm_swing=35.0, elbow=80.0, elbow_swing=15.0, pelvis_yaw=8.0, pelvis_roll=4.0, bob=0.035,
                 heel_strike=8.0, toe_off=40.0, roll=0.14, lead=0.30, width=0.07)


def jump() -> Motion:
    """A standing vertical jump: crouch with the arms back, push off, ~0.2 m flight, land, stand."""
    t = _times(2.6)
    frames = len(t)
    pose = _PoseTracks(frames)
    standing = HIP_HEIGHT - 0.005
    crouch = _ramp(t, 0.35, 0.9) - _ramp(t, 0.9, 1.08)  # 0 -> 1 -> 0 (push-off)
    takeoff, land = 1.10, 1.50
    g = 9.81
    v0 = g * (land - takeoff) / 2  # flight of 0.4 s: apex ~0.2 m
    flying = (t > takeoff) & (t < land)
    tf = np.clip(t - takeoff, 0.0, land - takeoff)
    flight = np.where(flying, v0 * tf - 0.5 * g * tf ** 2, 0.0)
    absorb = _ramp(t, land, land + 0.12) - _ramp(t, land + 0.25, 2.2)
    target = standing - 0.30 * crouch - 0.2 * absorb + flight + 0.02 * (_ramp(t, 1.0, 1.1) - _ramp(t, 1.45, 1.52))
    lean = 25.0 * crouch + 15.0 * absorb
    pose.set("Hips", _rot("X", 0.8 * lean))
    feet = {}
    for side in ("Left", "Right"):
        foot = _standing_foot(frames, side)
        heel_up = 35.0 * (_ramp(t, 0.98, 1.1) - _ramp(t, 1.40, 1.5))  # toes last to leave, first to land
        foot.pitch = heel_up
        foot.toe = -np.where(flying, 0.3, 1.0) * heel_up
        airborne = np.where(flying, flight, 0.0)
        foot.ball = foot.ball + np.outer(airborne, [0.0, 1.0, 0.0])
        feet[side] = foot
    pose.root[:, 1] = target
    bounds = [_reach_bound(pose, side, foot.ankle(), 0.985 * (THIGH + SHIN)) for side, foot in feet.items()]
    pose.root[:, 1] = _softmin(np.stack([*bounds, target]), 0.005)
    for side, foot in feet.items():
        _solve_leg(pose, side, foot)
    _torso(pose, 0.5 * lean, 0.0, head_pitch=-0.3 * lean)
    arms = -60.0 * crouch * (t < 0.95) + 150.0 * (_ramp(t, 0.9, 1.15) - _ramp(t, 1.3, 1.9)) - 50.0 * absorb
    arms = np.clip(arms, -60.0, 150.0)  # + = forwards and up
    down = ARM_DOWN - 0.25 * np.maximum(arms, 0.0)
    _arms(pose, -arms, -arms, 20.0 + 20.0 * crouch, 20.0 + 20.0 * crouch, down, down)
    return pose.motion()


def wave() -> Motion:
    """Standing, the right arm raised and the forearm waving side to side (looping)."""
    t = _times(3.0)
    frames = len(t)
    pose = _PoseTracks(frames)
    w = 2 * math.pi * t / 3.0
    pose.root[:, 0] = -0.015 + 0.005 * np.sin(w)  # weight a little on the left leg
    pose.set("Hips", _rot("Z", 1.5 + 0.5 * np.sin(w)))
    feet = {side: _standing_foot(frames, side) for side in ("Left", "Right")}
    _legs(pose, feet, 0.99 * (THIGH + SHIN), 0.004, np.full(frames, HIP_HEIGHT - 0.005))
    _torso(pose, 2.0, 4.0 * np.sin(w), -3.0 + np.sin(w), head_pitch=-2.0, head_yaw=-8.0)
    _arms(pose, 2.0 * np.sin(w), 0.0, 15.0 + 3 * np.sin(w), 0.0)
    oscillation = 25.0 * np.sin(2 * math.pi * 2.0 * t)  # 2 Hz wave
    pose.set("RightArm", _mul(_rot("Y", 25.0), _rot("Z", -15.0 + 3.0 * np.sin(w))))  # raised, a bit forwards
    pose.set("RightForeArm", _rot("Z", -70.0 + oscillation))  # upright, waving in the frontal plane
    pose.set("RightHand", _rot("Z", 0.4 * oscillation))
    return pose.motion()


def idle() -> Motion:
    """Standing at ease: breathing, a slow weight shift between the legs, small head movements."""
    t = _times(4.0)
    frames = len(t)
    pose = _PoseTracks(frames)
    w = 2 * math.pi * t / 4.0
    breath = np.sin(2 * w)  # two breaths per loop
    pose.root[:, 0] = 0.025 * np.sin(w)
    pose.set("Hips", _mul(_rot("Z", -2.0 * np.sin(w)), _rot("Y", 2.0 * np.sin(w + 1.0))))
    feet = {side: _standing_foot(frames, side) for side in ("Left", "Right")}
    _legs(pose, feet, 0.99 * (THIGH + SHIN), 0.004, HIP_HEIGHT - 0.01 + 0.003 * breath)
    _torso(pose, 1.5 - 1.0 * breath, -2.0 * np.sin(w + 1.0), 2.5 * np.sin(w),
           head_pitch=2.0 * np.sin(w + 2.0), head_yaw=6.0 * np.sin(w - 0.5))
    _arms(pose, 3.0 * np.sin(w + 0.5), 3.0 * np.sin(w + 2.0), 10.0 + 2 * breath, 10.0 - 2 * breath,
          ARM_DOWN + 2.0 * np.sin(w), ARM_DOWN - 2.0 * np.sin(w))
    return pose.motion()


@dataclass(frozen=True)
class BuiltinClip:
    """A clip the service authors: its library id, display name and description, whether it
    loops, and the function that generates it."""

    id: str
    name: str
    description: str
    loop: bool
    make: Callable[[], Motion]


BUILTIN = (
    BuiltinClip("walk", "Walk", "A steady walk, 1.2 m/s, three cycles, moving along +Z.", True, walk),
    BuiltinClip("run", "Run", "A jog at 3 m/s with flight phases, four cycles, moving along +Z.", True, run),
    BuiltinClip("jump", "Jump", "A standing vertical jump: crouch, push-off, 0.2 m flight, landing.", False, jump),
    BuiltinClip("wave", "Wave", "Standing, waving with the right hand.", True, wave),
    BuiltinClip("idle", "Idle", "Standing at ease: breathing and a slow weight shift.", True, idle),
)
BUILTIN_IDS = tuple(c.id for c in BUILTIN)


__all__ = ["SKELETON", "BUILTIN", "BUILTIN_IDS", "BuiltinClip", "walk", "run", "jump", "wave", "idle"]
