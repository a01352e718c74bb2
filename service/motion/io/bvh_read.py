"""BVH reader: text in, a `Motion` in the canonical frame out (metres, Y up, facing +Z).

The file's unit, up axis and facing are detected from its rest skeleton (`orientation`), and
positions *and* rotations are converted (each local rotation is conjugated by the axis change,
never re-labelled Euler channels). Malformed or over-limit input raises `BvhError` naming the line.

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

import numpy as np

from service.errors import InputRejected
from service.geometry import quat
from service.motion.ops import reorient
from service.motion.orientation import check_units, detect_frame
from service.motion.reference import standing_rest
from service.motion.skeleton import Motion

MIB = 1 << 20

_AXIS_NAMES = "XYZ"
_CHANNELS = {f"{a}{kind}": (kind, i) for i, a in enumerate("xyz") for kind in ("position", "rotation")}
_KEYWORDS = {"JOINT", "ROOT", "END", "OFFSET", "CHANNELS", "{", "}", "MOTION"}


class BvhError(InputRejected):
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


# --------------------------------------------------------------------------- header


@dataclass
class _Hierarchy:
    """The HIERARCHY section as read: per joint (file order) its name, parent, OFFSET, channels
    and the line that opened it (for error messages)."""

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
        self.skeleton = _Hierarchy()
        self.open: list[int] = []  # joints whose '}' is still to come

    def parse(self) -> _Hierarchy:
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


def _animate(sk: _Hierarchy, values: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray]]:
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


# --------------------------------------------------------------------------- public parser


def _read(data: bytes | str, limits: BvhLimits) -> tuple[_Hierarchy, float, np.ndarray]:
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

    ``units`` (a key of ``orientation.UNIT_SCALES``), ``up`` and ``forward`` (file axes such
    as ``"Z"`` or ``"-Y"``) override detection.  Raises :class:`BvhError` for the file,
    ``InputRejected`` for the overrides.
    """
    check_units(units)
    sk, frame_time, values = _read(data, limits)
    root_positions, rotations, translations = _animate(sk, values)
    motion = Motion(names=sk.names, parents=np.asarray(sk.parents), offsets=np.asarray(sk.offsets, dtype=float),
                    frame_time=frame_time, root_positions=root_positions, rotations=rotations,
                    end_sites={j: np.asarray(site, dtype=float) for j, site in sk.end_sites.items()},
                    translations=translations)
    # A rest that is no standing pose (LAFAN1): the most standing frame becomes the rest.
    motion, bones, reference = standing_rest(motion, _reference_bones(sk, translations))
    frame = detect_frame(sk.names, motion.parents, bones, motion.end_sites, units=units, up=up, forward=forward)
    motion = dataclasses.replace(
        motion, source_units=frame.units, scale=frame.scale, up_axis=frame.up_axis,
        forward_axis=frame.forward_axis, axis_rotation=frame.rotation, facing_source=frame.facing_source,
        reference_frame=reference.frame, reference_reason=reference.reason)
    return reorient(motion, frame.rotation, frame.scale)


def _reference_bones(sk: _Hierarchy, translations: dict[int, np.ndarray]) -> np.ndarray:
    """Rest bone vectors, with the first frame's translation where a joint has position channels.

    Exporters that key every joint's position often leave the offsets at zero, so
    the channel values are the only reliable bone vectors there.
    """
    bones = np.asarray(sk.offsets, dtype=float)
    for j, t in translations.items():
        bones[j] = t[0]
    return bones


__all__ = ["MIB", "BvhError", "BvhLimits", "parse_bvh"]
