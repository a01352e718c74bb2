"""BVH reader and writer that returns motion in one canonical frame.

Canonical frame: metres, Y up, the character facing +Z with its left side towards
+X (right-handed; the glTF convention).  Files differ in units (m, cm, inches, the
CMU unit), in up axis and in facing, so :func:`parse_bvh` detects those from the
rest skeleton and converts positions *and* rotations (each local rotation is
conjugated by the axis change, never re-labelled Euler channels).

BVH semantics used here:

* Rotation channels are intrinsic Euler angles in degrees applied in the listed
  order, ``R = R_c0 @ R_c1 @ R_c2``, on the joint's local frame.
* A joint's world transform is ``parent_world @ translate(t) @ R`` where ``t`` is
  its OFFSET, or, when the joint has position channels, the per-frame channel
  values (channels *replace* the offset; axes without a channel keep the offset
  value).  For the root that per-frame translation is ``Motion.root_positions``;
  for other joints it is stored in ``Motion.translations[joint]``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from service.motion import quat

MIB = 1 << 20

#: Metres per file unit.  CMU's ASF files declare ``length 0.45``: one unit is
#: 1/0.45 inch, about 0.0564 m (hips sit 17-18 units above the floor).
UNIT_SCALES: dict[str, float] = {
    "m": 1.0,
    "dm": 0.1,
    "cm": 0.01,
    "mm": 0.001,
    "inch": 0.0254,
    "cmu": 0.0254 / 0.45,
}

#: Plausible standing height of a human rest skeleton, metres.  Units are chosen
#: so the height lands closest (in log scale) to the middle of this range.
HUMAN_HEIGHT_RANGE = (1.2, 2.2)

_AXIS_NAMES = "XYZ"
_CHANNELS = {f"{a}{kind}": (kind, i) for i, a in enumerate("xyz") for kind in ("position", "rotation")}
_KEYWORDS = {"JOINT", "ROOT", "END", "OFFSET", "CHANNELS", "{", "}", "MOTION"}
# "LeftArm", "LHipJoint", "lShldr", "Bip01 L Thigh", "hand.L", "arm_l"; not "LowerBack".
_LEFT = re.compile(r"(?i:left)|(?:^|(?<=[_.\s:-]))[lL](?=[A-Z_.\s:-]|$)")
_RIGHT = re.compile(r"(?i:right)|(?:^|(?<=[_.\s:-]))[rR](?=[A-Z_.\s:-]|$)")


class BvhError(ValueError):
    """Malformed or over-limit BVH input; ``line`` is 1-based (None: whole file)."""

    def __init__(self, message: str, line: int | None = None) -> None:
        self.line = line
        super().__init__(f"BVH line {line}: {message}" if line is not None else f"BVH: {message}")


@dataclass(frozen=True)
class BvhLimits:
    """Resource limits, checked before the expensive work so hostile uploads fail fast."""

    max_bytes: int = 64 * MIB
    max_frames: int = 200_000
    max_joints: int = 256


@dataclass
class Motion:
    """A skeleton and its animation in the canonical frame (see module docstring).

    Arrays: ``parents [J]`` (-1 for the root, which is index 0; parent < child),
    ``offsets [J, 3]`` metres, ``root_positions [F, 3]`` metres,
    ``rotations [F, J, 4]`` local rotations (x, y, z, w), ``translations``
    ``{joint: [F, 3]}`` per-frame local translations replacing ``offsets[joint]``
    for non-root joints that had position channels, ``end_sites {joint: [3]}``.
    Parsed rotation tracks are sign-continuous over time (see ``quat.make_continuous``).
    The remaining fields describe the source file: its unit name and ``scale``
    (metres per file unit), its up and forward axes (e.g. ``"+Z"``, ``"-Y"``),
    ``axis_rotation`` (the quaternion taking file axes to canonical axes) and how
    the facing was found (``"feet"``, ``"names"``, ``"default"`` or ``"override"``).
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


# --------------------------------------------------------------------------- kinematics


def forward_kinematics(motion: Motion) -> tuple[np.ndarray, np.ndarray]:
    """World positions ``[F, J, 3]`` and rotations ``[F, J, 4]``; loops over joints only."""
    frames, count = motion.num_frames, motion.num_joints
    positions = np.empty((frames, count, 3))
    rotations = np.empty((frames, count, 4))
    positions[:, 0] = motion.root_positions
    rotations[:, 0] = motion.rotations[:, 0]
    for j in range(1, count):
        p = motion.parents[j]
        local = motion.translations.get(j, motion.offsets[j])
        positions[:, j] = positions[:, p] + quat.rotate(rotations[:, p], local)
        rotations[:, j] = quat.multiply(rotations[:, p], motion.rotations[:, j])
    return positions, rotations


def end_site_positions(
    motion: Motion, world_positions: np.ndarray, world_rotations: np.ndarray
) -> dict[int, np.ndarray]:
    """World positions ``{joint: [F, 3]}`` of the end sites (toe tips, head top)."""
    return {
        j: world_positions[:, j] + quat.rotate(world_rotations[:, j], site)
        for j, site in motion.end_sites.items()
    }


def rest_positions(motion: Motion) -> np.ndarray:
    """Joint positions ``[J, 3]`` with every rotation zero and the offsets as bones."""
    return _chain_offsets(motion.parents, motion.offsets)


def _chain_offsets(parents: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    points = np.array(offsets, dtype=float)
    for j in range(1, len(parents)):
        points[j] += points[parents[j]]
    return points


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


# --------------------------------------------------------------------------- header


@dataclass
class _Skeleton:
    names: list[str] = field(default_factory=list)
    parents: list[int] = field(default_factory=list)
    offsets: list[list[float]] = field(default_factory=list)
    channels: list[list[tuple[str, int]]] = field(default_factory=list)
    end_sites: dict[int, list[float]] = field(default_factory=dict)
    lines: list[int] = field(default_factory=list)

    @property
    def width(self) -> int:
        return sum(len(c) for c in self.channels)


class _HeaderParser:
    """Parser over lazily produced (token, line) pairs of the HIERARCHY section.

    Iterative (an explicit stack of open joints) so deep hierarchies cannot hit
    Python's recursion limit, and lazy so the joint limit stops a hostile header
    before the rest of it is even tokenised.
    """

    def __init__(self, tokens: Iterator[tuple[str, int]], end_line: int, limits: BvhLimits) -> None:
        self.tokens = tokens
        self.ahead = next(tokens, None)
        self.end_line = end_line
        self.limits = limits
        self.skeleton = _Skeleton()
        self.open: list[int] = []  # joints whose '}' is still to come

    def parse(self) -> _Skeleton:
        self._expect("HIERARCHY")
        self._open_joint(-1, self._expect("ROOT"))
        while self.open:
            self._statement()
        if self.ahead is not None:
            token, line = self.ahead
            if token.upper() == "ROOT":
                raise BvhError("several roots: a BVH file must have exactly one ROOT", line)
            if token == "}":
                raise BvhError("unbalanced braces: '}' closes no open block", line)
            raise BvhError(f"expected MOTION after the root joint, found {token!r}", line)
        return self.skeleton

    def _statement(self) -> None:
        sk, index = self.skeleton, self.open[-1]
        name, opened = sk.names[index], sk.lines[index]
        token, line = self._next(f"'}}' closing joint {name!r} (opened at line {opened})")
        word = token.upper()
        if word == "}":
            if not sk.offsets[index]:
                raise BvhError(f"joint {name!r} has no OFFSET", opened)
            self.open.pop()
        elif word == "OFFSET":
            sk.offsets[index] = [self._number(f"OFFSET of {name!r}") for _ in range(3)]
        elif word == "CHANNELS":
            sk.channels[index] = self._channels(name)
        elif word == "JOINT":
            self._open_joint(index, line)
        elif word == "END":
            self._end_site(index, name, line)
        elif word == "ROOT":
            raise BvhError("several roots: ROOT inside another joint", line)
        else:
            expected = "OFFSET, CHANNELS, JOINT, End Site or '}'"
            raise BvhError(f"expected {expected} in {name!r}, found {token!r}", line)

    def _next(self, expected: str) -> tuple[str, int]:
        if self.ahead is None:
            raise BvhError(f"expected {expected} before MOTION (unbalanced braces?)", self.end_line)
        current, self.ahead = self.ahead, next(self.tokens, None)
        return current

    def _expect(self, word: str) -> int:
        token, line = self._next(repr(word))
        if token.upper() != word.upper():
            raise BvhError(f"expected {word!r}, found {token!r}", line)
        return line

    def _number(self, what: str) -> float:
        token, line = self._next(what)
        try:
            value = float(token)
        except ValueError:
            raise BvhError(f"expected a number for {what}, found {token!r}", line) from None
        if not math.isfinite(value):
            raise BvhError(f"{what} must be finite, found {token!r}", line)
        return value

    def _open_joint(self, parent: int, line: int) -> None:
        """Joint names may contain spaces: the name is the rest of the line up to '{'."""
        sk = self.skeleton
        words = []
        while self.ahead is not None and self.ahead[1] == line and self.ahead[0] != "{":
            words.append(self._next("a joint name")[0])
        name = " ".join(words)
        if not name:
            raise BvhError("expected a joint name", line)
        if name in sk.names:
            first = sk.lines[sk.names.index(name)]
            raise BvhError(f"joint {name!r} is named twice (first at line {first})", line)
        if len(sk.names) >= self.limits.max_joints:
            raise BvhError(f"more than {self.limits.max_joints} joints", line)
        self.open.append(len(sk.names))
        sk.names.append(name)
        sk.parents.append(parent)
        sk.offsets.append([])
        sk.channels.append([])
        sk.lines.append(line)
        self._expect("{")

    def _channels(self, name: str) -> list[tuple[str, int]]:
        token, line = self._next("a channel count")
        if not token.isdigit() or int(token) > 6:
            raise BvhError(f"expected a channel count 0-6, found {token!r}", line)
        channels: list[tuple[str, int]] = []
        for _ in range(int(token)):
            word, wline = self._next("a channel name")
            if word.upper() in _KEYWORDS:
                message = f"CHANNELS of {name!r} declares {token} channels but lists {len(channels)}"
                raise BvhError(message, wline)
            channel = _CHANNELS.get(word.lower())
            if channel is None:
                raise BvhError(f"unknown channel {word!r} (expected X/Y/Z + position/rotation)", wline)
            if channel in channels:
                raise BvhError(f"channel {word!r} listed twice for {name!r}", wline)
            channels.append(channel)
        return channels

    def _end_site(self, index: int, name: str, line: int) -> None:
        self._expect("Site")
        if index in self.skeleton.end_sites:
            raise BvhError(f"joint {name!r} has more than one End Site", line)
        opened = self._expect("{")
        self._expect("OFFSET")
        self.skeleton.end_sites[index] = [self._number(f"End Site OFFSET of {name!r}") for _ in range(3)]
        token, close_line = self._next(f"'}}' closing the End Site opened at line {opened}")
        if token != "}":
            raise BvhError(f"expected '}}' closing the End Site of {name!r}, found {token!r}", close_line)


def _decode(line: bytes) -> str:
    try:
        return line.decode("utf-8")
    except UnicodeDecodeError:
        return line.decode("latin-1")


def _tokenize(lines: list[bytes]) -> Iterator[tuple[str, int]]:
    for number, raw in enumerate(lines, start=1):
        text = _decode(raw).replace("{", " { ").replace("}", " } ")
        for token in text.split():
            yield token, number


# --------------------------------------------------------------------------- motion data


def _find_motion(lines: list[bytes]) -> int:
    for index, line in enumerate(lines):
        words = line.split(None, 1)
        if words and words[0].upper() == b"MOTION":
            return index
    raise BvhError("missing MOTION section", max(len(lines), 1))


def _header_value(lines: list[bytes], start: int, pattern: bytes, expected: str) -> tuple[bytes, int]:
    """Next non-blank line at or after ``start`` must match ``pattern``; returns (value, index)."""
    index = start
    while index < len(lines) and not lines[index].strip():
        index += 1
    if index == len(lines):
        raise BvhError(f"expected {expected!r}, found the end of the file", len(lines))
    match = re.match(rb"\s*" + pattern + rb"\s*:?\s*(\S*)\s*$", lines[index], re.IGNORECASE)
    if match is None or not match.group(1):
        raise BvhError(f"expected {expected!r}, found {_decode(lines[index].strip())!r}", index + 1)
    return match.group(1), index


def _frame_count(value: bytes, line: int, limits: BvhLimits) -> int:
    if not value.isdigit() or int(value) < 1:
        raise BvhError(f"expected a positive whole number of frames, found {_decode(value)!r}", line)
    frames = int(value)
    if frames > limits.max_frames:
        raise BvhError(f"{frames} frames exceed the limit of {limits.max_frames}", line)
    return frames


def _frame_time(value: bytes, line: int) -> float:
    try:
        seconds = float(value)
    except ValueError:
        raise BvhError(f"expected a frame time in seconds, found {_decode(value)!r}", line) from None
    if not math.isfinite(seconds) or seconds <= 0:
        raise BvhError(f"frame time must be positive and finite, found {_decode(value)!r}", line)
    return seconds


def _row_error(raw: bytes, line: int, width: int) -> BvhError:
    """Explain why a row failed the fast path; only runs on bad input."""
    words = raw.split()
    for position, word in enumerate(words, start=1):
        try:
            float(word)
        except ValueError:
            return BvhError(f"expected a number, found {_decode(word)!r} (value {position} of the row)", line)
    if len(words) != width:
        return BvhError(f"expected {width} values (the CHANNELS total), the row has {len(words)}", line)
    return BvhError("row is not a list of plain decimal numbers", line)


def _parse_rows(lines: list[bytes], start: int, frames: int, width: int) -> np.ndarray:
    """Numbers ``[frames, width]`` from ``lines[start:]``; blank lines are skipped.

    numpy's C ``loadtxt`` reads every row in one call (about twice as fast as
    per-row ``np.fromstring``) and rejects ragged rows; when it fails,
    :func:`_locate_bad_row` re-reads the rows one by one for a precise message.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # "input contained no data" is an error here
            values = np.loadtxt(lines[start:], dtype=float, comments=None, ndmin=2)
    except (ValueError, UserWarning):
        values = None
    if values is None or values.shape != (frames, width):
        raise _locate_bad_row(lines, start, frames, width)
    bad = ~np.isfinite(values)
    if bad.any():
        row, column = np.argwhere(bad)[0]
        line = _row_line(lines, start, int(row))
        raise BvhError(f"non-finite value {values[row, column]} (value {column + 1} of the row)", line)
    return values


def _locate_bad_row(lines: list[bytes], start: int, frames: int, width: int) -> BvhError:
    """The first problem in the data rows (error path only)."""
    rows = 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # older numpy only warns about trailing junk
        for index in range(start, len(lines)):
            raw = lines[index]
            if not raw or raw.isspace():
                continue  # np.fromstring would read a blank string as [-1.0]
            if rows == frames:
                return BvhError(f"more data rows than the {frames} frames declared", index + 1)
            try:
                size = np.fromstring(raw, sep=" ").size
            except (ValueError, DeprecationWarning):
                size = -1
            if size != width:
                return _row_error(raw, index + 1, width)
            rows += 1
    return BvhError(f"{frames} frames declared but only {rows} data rows found", len(lines))


def _row_line(lines: list[bytes], start: int, row: int) -> int:
    """1-based line of the ``row``-th non-blank data row (error path only)."""
    seen = -1
    for index in range(start, len(lines)):
        if lines[index].strip():
            seen += 1
            if seen == row:
                return index + 1
    return len(lines)


def _animate(sk: _Skeleton, values: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray]]:
    """Split channel columns into root positions, local rotations and translations (file units)."""
    frames, count = values.shape[0], len(sk.names)
    groups: _Groups = {}
    translations: dict[int, np.ndarray] = {}
    column = 0
    for j, channels in enumerate(sk.channels):
        rot_cols = [column + k for k, (kind, _) in enumerate(channels) if kind == "rotation"]
        if rot_cols:
            order = "".join(_AXIS_NAMES[axis] for kind, axis in channels if kind == "rotation")
            joints, cols = groups.setdefault(order, ([], []))
            joints.append(j)
            cols.append(rot_cols)
        pos = [(column + k, axis) for k, (kind, axis) in enumerate(channels) if kind == "position"]
        if pos or j == 0:
            local = np.tile(np.asarray(sk.offsets[j], dtype=float), (frames, 1))
            for col, axis in pos:
                local[:, axis] = values[:, col]
            translations[j] = local
        column += len(channels)
    return translations.pop(0), _rotations(values, groups, frames, count), translations


_Groups = dict[str, tuple[list[int], list[list[int]]]]  # order -> (joints, their angle columns)


def _rotations(values: np.ndarray, groups: _Groups, frames: int, count: int) -> np.ndarray:
    """Local rotations ``[F, J, 4]``, one batched Euler conversion per channel order."""

    def convert(order: str, cols: list[list[int]]) -> np.ndarray:
        angles = values[:, np.asarray(cols)]
        angles *= math.pi / 180.0
        return quat.from_euler(angles, order)

    if len(groups) == 1 and next(iter(groups.values()))[0] == list(range(count)):
        (order, (_, cols)), = groups.items()
        rotations = convert(order, cols)  # the usual case: no identity fill, no scatter copy
    else:
        rotations = quat.identity((frames, count))
        for order, (joints, cols) in groups.items():
            rotations[:, joints] = convert(order, cols)
    # Euler angles wrapping past 180 degrees flip the quaternion sign; interpolation
    # and glTF output need a sign-continuous track.
    return quat.make_continuous(rotations, axis=0)


# --------------------------------------------------------------------------- axes and units


def _axis_vector(name: str) -> np.ndarray:
    text = name.strip().upper()
    match = re.fullmatch(r"([+-]?)([XYZ])", text)
    if match is None:
        raise ValueError(f"axis must look like 'Y', '+Z' or '-Y', got {name!r}")
    vector = np.zeros(3)
    vector[_AXIS_NAMES.index(match.group(2))] = -1.0 if match.group(1) == "-" else 1.0
    return vector


def _axis_name(vector: np.ndarray) -> str:
    index = int(np.argmax(np.abs(vector)))
    return ("+" if vector[index] > 0 else "-") + _AXIS_NAMES[index]


def _snap(vector: np.ndarray, exclude: np.ndarray | None = None) -> np.ndarray:
    """Nearest signed coordinate axis, optionally ignoring the axis ``exclude`` lies on."""
    v = np.array(vector, dtype=float)
    if exclude is not None:
        v[np.abs(exclude) > 0.5] = 0.0
    out = np.zeros(3)
    index = int(np.argmax(np.abs(v)))
    out[index] = 1.0 if v[index] >= 0 else -1.0
    return out


@dataclass
class _Pose:
    """Reference pose in file units and axes, with the body parts detection needs."""

    joints: np.ndarray
    points: np.ndarray  # joints and end sites together, for the height
    names: list[str]
    torso_tips: np.ndarray | None = None  # leaf points of the branch holding head and hands
    leg_tips: np.ndarray | None = None  # leaf points of the other branches (feet)
    leg_tops: np.ndarray | None = None  # where each of those branches starts (hips)


def _reference_pose(sk: _Skeleton, translations: dict[int, np.ndarray]) -> _Pose:
    """Rest pose with first-frame translations where a joint has position channels.

    Exporters that key every joint's position often leave the offsets at zero, so
    the channel values are the only reliable bone vectors there.
    """
    offsets = np.asarray(sk.offsets, dtype=float)
    for j, t in translations.items():
        offsets[j] = t[0]
    joints = _chain_offsets(np.asarray(sk.parents), offsets)
    tips = {j: joints[j] + np.asarray(site) for j, site in sk.end_sites.items()}
    pose = _Pose(joints=joints, points=np.vstack([joints, *tips.values()]), names=sk.names)
    _find_body_parts(pose, sk.parents, tips)
    return pose


def _find_body_parts(pose: _Pose, parents: list[int], tips: dict[int, np.ndarray]) -> None:
    """Split the leaf chains at the first branching joint (the pelvis).

    The branch with the most leaves holds head and fingers (upper body); the
    others are legs.  Plain chains or ties leave the pose without body parts.
    """
    children: list[list[int]] = [[] for _ in parents]
    for j, p in enumerate(parents[1:], start=1):
        children[p].append(j)
    pelvis = 0
    while len(children[pelvis]) == 1:
        pelvis = children[pelvis][0]
    groups = sorted(((top, _leaves(top, children)) for top in children[pelvis]), key=lambda g: -len(g[1]))
    if len(groups) < 2 or len(groups[0][1]) == len(groups[1][1]):
        return
    pose.torso_tips = np.array([tips.get(j, pose.joints[j]) for j in groups[0][1]])
    legs = [(top, leaf) for top, leaves in groups[1:] for leaf in leaves]
    pose.leg_tips = np.array([tips.get(leaf, pose.joints[leaf]) for _, leaf in legs])
    pose.leg_tops = np.array([pose.joints[top] for top, _ in legs])


def _leaves(top: int, children: list[list[int]]) -> list[int]:
    stack, leaves = [top], []
    while stack:
        j = stack.pop()
        if children[j]:
            stack.extend(children[j])
        else:
            leaves.append(j)
    return leaves


def _detect_up(pose: _Pose) -> np.ndarray:
    """Head and hands lie above the feet: up is the axis from leg tips to torso tips."""
    if pose.torso_tips is None:
        return np.array([0.0, 1.0, 0.0])
    return _snap(pose.torso_tips.mean(axis=0) - pose.leg_tips.mean(axis=0))


def _detect_forward(pose: _Pose, up: np.ndarray) -> tuple[np.ndarray, str]:
    """Toes point forward; failing that, left-named joints lie left of right-named ones."""
    if pose.leg_tips is not None:
        legs = pose.leg_tips - pose.leg_tops
        flat = legs - np.outer(legs @ up, up)
        spread = pose.leg_tips - pose.leg_tips.mean(axis=0)
        spread -= np.outer(spread @ up, up)
        forward = flat.mean(axis=0)
        if len(legs) > 1 and np.linalg.norm(spread) > 1e-9:
            lateral = np.linalg.svd(spread)[2][0]
            forward -= (forward @ lateral) * lateral  # splayed legs must not count
        if np.linalg.norm(forward) > 0.05 * np.linalg.norm(legs, axis=1).mean():
            return _snap(forward, exclude=up), "feet"
    left = [j for j, n in enumerate(pose.names) if _LEFT.search(n) and not _RIGHT.search(n)]
    right = [j for j, n in enumerate(pose.names) if _RIGHT.search(n) and not _LEFT.search(n)]
    if left and right:
        leftward = pose.joints[left].mean(axis=0) - pose.joints[right].mean(axis=0)
        leftward -= (leftward @ up) * up
        if np.linalg.norm(leftward) > 1e-9:
            return _snap(np.cross(leftward, up), exclude=up), "names"
    return _default_forward(up), "default"


def _default_forward(up: np.ndarray) -> np.ndarray:
    """Y-up tools face +Z; Z-up tools (Blender, 3ds Max) face -Y."""
    return np.array([0.0, -1.0, 0.0]) if abs(up[2]) > 0.5 else np.array([0.0, 0.0, 1.0])


def _detect_units(height: float) -> str:
    centre = math.sqrt(HUMAN_HEIGHT_RANGE[0] * HUMAN_HEIGHT_RANGE[1])
    if height <= 0:
        return "m"
    return min(UNIT_SCALES, key=lambda unit: abs(math.log(height * UNIT_SCALES[unit] / centre)))


def _orientation(pose: _Pose, up: str | None, forward: str | None) -> tuple[np.ndarray, np.ndarray, str]:
    up_vec = _axis_vector(up) if up else _detect_up(pose)
    if forward:
        forward_vec, source = _axis_vector(forward), "override"
        if abs(forward_vec @ up_vec) > 0.5:
            raise ValueError(f"forward axis {forward!r} must be perpendicular to up {_axis_name(up_vec)!r}")
    else:
        forward_vec, source = _detect_forward(pose, up_vec)
    return up_vec, forward_vec, source


# --------------------------------------------------------------------------- public parser


def _read(data: bytes | str, limits: BvhLimits) -> tuple[_Skeleton, float, np.ndarray]:
    """Skeleton, frame time and channel values ``[F, C]`` in file units; sizes first."""
    if len(data) > limits.max_bytes:  # a str has at most as many characters as bytes
        raise BvhError(f"file is larger than {limits.max_bytes} bytes")
    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    if len(raw) > limits.max_bytes:
        raise BvhError(f"file is larger than {limits.max_bytes} bytes")
    lines = raw.removeprefix(b"\xef\xbb\xbf").splitlines()
    motion_index = _find_motion(lines)
    sk = _HeaderParser(_tokenize(lines[:motion_index]), motion_index + 1, limits).parse()
    if sk.width == 0:
        raise BvhError("the hierarchy declares no channels", motion_index + 1)
    frames_value, index = _header_value(lines, motion_index + 1, rb"Frames", "Frames: <count>")
    frames = _frame_count(frames_value, index + 1, limits)
    time_value, index = _header_value(lines, index + 1, rb"Frame\s+Time", "Frame Time: <seconds>")
    frame_time = _frame_time(time_value, index + 1)
    return sk, frame_time, _parse_rows(lines, index + 1, frames, sk.width)



def parse_bvh(
    data: bytes | str,
    *,
    units: str | None = None,
    up: str | None = None,
    forward: str | None = None,
    limits: BvhLimits = BvhLimits(),
) -> Motion:
    """Parse BVH text into a canonical :class:`Motion` (metres, Y up, facing +Z).

    ``units`` (a key of :data:`UNIT_SCALES`), ``up`` and ``forward`` (file axes such
    as ``"Z"`` or ``"-Y"``) override detection.  Raises :class:`BvhError`.
    """
    if units is not None and units not in UNIT_SCALES:
        raise ValueError(f"units must be one of {sorted(UNIT_SCALES)}, got {units!r}")
    sk, frame_time, values = _read(data, limits)
    root_positions, rotations, translations = _animate(sk, values)
    pose = _reference_pose(sk, translations)
    up_vec, forward_vec, facing = _orientation(pose, up, forward)
    height = float(np.ptp(pose.points @ up_vec))
    unit = units or _detect_units(height)
    axes = np.stack([np.cross(up_vec, forward_vec), up_vec, forward_vec])  # rows: left, up, forward
    axis_rotation = quat.from_matrix(axes)
    motion = Motion(
        names=sk.names,
        parents=np.asarray(sk.parents),
        offsets=np.asarray(sk.offsets, dtype=float),
        frame_time=frame_time,
        root_positions=root_positions,
        rotations=rotations,
        end_sites={j: np.asarray(site, dtype=float) for j, site in sk.end_sites.items()},
        translations=translations,
        source_units=unit,
        scale=UNIT_SCALES[unit],
        up_axis=_axis_name(up_vec),
        forward_axis=_axis_name(forward_vec),
        axis_rotation=axis_rotation,
        facing_source=facing,
    )
    return reorient(motion, axis_rotation, UNIT_SCALES[unit])


# --------------------------------------------------------------------------- writer


def _file_axes(up: str) -> np.ndarray:
    """Rotation from canonical axes to a file's: Y-up keeps them, Z-up faces -Y."""
    if up.strip().upper().lstrip("+") == "Y":
        return quat.identity()
    if up.strip().upper().lstrip("+") == "Z":
        return quat.from_axis_angle([1.0, 0.0, 0.0], math.pi / 2)
    raise ValueError(f"write_bvh supports up='Y' or up='Z', got {up!r}")


def _dfs_order(parents: np.ndarray) -> list[int]:
    children: list[list[int]] = [[] for _ in parents]
    for j in range(1, len(parents)):
        children[parents[j]].append(j)
    order, stack = [], [0]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    return order


def _fmt(values: np.ndarray) -> str:
    values = np.where(np.abs(values) < 1e-12, 0.0, values)
    return " ".join(f"{v:.9g}" for v in values)


def _hierarchy(motion: Motion, order: str) -> list[str]:
    rotation_channels = " ".join(f"{axis}rotation" for axis in order.upper())
    out = ["HIERARCHY"]
    depth_of = {0: 0}
    stack: list[int] = []  # open joints, innermost last
    for j in _dfs_order(motion.parents):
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
    for j in _dfs_order(motion.parents):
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
    if sorted(order.upper()) != list(_AXIS_NAMES):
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
