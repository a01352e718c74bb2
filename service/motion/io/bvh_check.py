"""Checking a BVH file as `parse_bvh` would read it, without decoding its whole motion.

The API checks every uploaded clip before queuing it, and a 15 MiB clip decoded whole (lines,
values, rotations, positions) took ~150 MiB for the moment of the check. `check_bvh_file` reads
the file as a stream: it parses the header with the reader's own functions, checks the data rows
with the same `np.loadtxt` in batches of `BATCH` rows (only one batch in memory at a time), and decodes a motion from the first
`SAMPLE_FRAMES` frames only (enough for skeleton checks: they use the rest pose). Whenever that
fast path finds a fault, the file is parsed whole by `parse_bvh`, so the error (its message and
line) is exactly the one a worker would report.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from itertools import islice
from pathlib import Path

import numpy as np

from service.motion.io.bvh_read import (BvhError, BvhLimits, _find_motion, _frame_count, _frame_time, _header_value,
                                        _HeaderParser, _tokenize, parse_bvh)
from service.motion.skeleton import Motion

BATCH = 4096
SAMPLE_FRAMES = 120


def _head(lines: Iterator[bytes]) -> list[bytes]:
    """The lines up to the frame time: hierarchy, MOTION, then two non-blank lines (Frames, Frame Time)."""
    head: list[bytes] = []
    after_motion = -1
    for line in lines:
        head.append(line)
        if after_motion < 0:
            words = line.split(None, 1)
            after_motion = 0 if words and words[0].upper() == b"MOTION" else -1
        elif line.strip():
            after_motion += 1
            if after_motion == 2:
                break
    return head


def _rows(lines: Iterator[bytes], width: int, frames: int) -> list[bytes] | None:
    """The first SAMPLE_FRAMES data rows once every row proved to hold `width` finite plain numbers
    (read as `parse_bvh` reads them, BATCH rows at a time) and there are `frames` of them; else None."""
    sample: list[bytes] = []
    count = 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        while batch := [line for line in islice(lines, BATCH) if line.strip()] or None:
            try:
                values = np.loadtxt(batch, dtype=float, comments=None, ndmin=2)
            except (ValueError, UserWarning):
                return None
            if values.shape[1] != width or not np.isfinite(values).all():
                return None
            count += len(batch)
            sample.extend(batch[:max(SAMPLE_FRAMES - len(sample), 0)])
    return sample if count == frames else None


def _scan(lines: Iterator[bytes], limits: BvhLimits) -> tuple[Motion, float] | None:
    """(motion of the first frames, duration in seconds), or None at the first fault."""
    head = _head(lines)
    if not head:
        return None
    head[0] = head[0].removeprefix(b"\xef\xbb\xbf")
    motion_index = _find_motion(head)
    sk = _HeaderParser(_tokenize(head[:motion_index]), motion_index + 1, limits).parse()
    frames_value, index = _header_value(head, motion_index + 1, rb"Frames", "Frames: <count>")
    frames = _frame_count(frames_value, index + 1, limits)
    time_value, time_index = _header_value(head, index + 1, rb"Frame\s+Time", "Frame Time: <seconds>")
    frame_time = _frame_time(time_value, time_index + 1)
    sample = _rows(lines, sk.width, frames) if sk.width else None
    if sample is None:
        return None
    text = b"".join([*head[:motion_index + 1], b"Frames: %d\n" % len(sample), head[time_index].rstrip(b"\r\n"),
                     b"\n", *(row if row.endswith(b"\n") else row + b"\n" for row in sample)])
    return parse_bvh(text, limits=limits), frames * frame_time


def check_bvh_file(path: Path, limits: BvhLimits = BvhLimits()) -> tuple[Motion, float]:
    """(the clip's first frames as a Motion, its duration in seconds); `BvhError` as `parse_bvh`
    raises it for the whole file."""
    if path.stat().st_size > limits.max_bytes:
        raise BvhError(f"file is larger than {limits.max_bytes} bytes")
    try:
        with open(path, "rb") as f:
            scanned = _scan(iter(f), limits)
    except BvhError:
        scanned = None
    if scanned is not None:
        return scanned
    motion = parse_bvh(path.read_bytes(), limits=limits)  # the exact error (or a file the fast path misjudged)
    return motion, motion.num_frames * motion.frame_time


__all__ = ["check_bvh_file", "BATCH", "SAMPLE_FRAMES"]
