"""The dataset's layout and its random draws, each a pure function of (seed, index).

A dataset is `bodies.count` bodies x `sequences_per_body` motion windows x `window` frames; sample
i is frame `i % window` of sequence `i // window`, and sequence s belongs to body
`s // sequences_per_body`. Shard k holds samples [k * shard_size, (k + 1) * shard_size). Every
draw takes its own generator seeded with (seed, stream, index), so a shard computes exactly what
it needs, on any worker, in any order, and gets the same numbers.
"""

from __future__ import annotations

import csv
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.datasets.spec import DatasetSpec
from service.errors import InputRejected
from service.motion.io.bvh_read import parse_bvh
from service.motion.library import ClipLibrary

_BODY, _SEQUENCE, _CAMERA = 1, 2, 3


@dataclass(frozen=True)
class ClipSource:
    name: str
    path: str  # a path every worker reads (shared storage on a cluster)
    sha256: str
    weight: float
    windows: int  # possible window starts at the spec's fps and stride


@dataclass(frozen=True)
class BodyDraw:
    sex: str | None
    age: float | None
    targets: dict[str, float]  # measurements to meet (cm, kg); empty: a population draw
    normal: np.ndarray  # [K] standard normal draw (the population body's whitened weights)


@dataclass(frozen=True)
class SequenceDraw:
    body: int
    clip: int  # index into Plan.clips
    start: int  # first frame at the spec's fps
    cameras: np.ndarray  # [C, 3] azimuth (deg), elevation (deg), distance (m)


@dataclass(frozen=True)
class Plan:
    """Everything a worker needs to compute any shard (small and picklable)."""

    spec: DatasetSpec
    model_dir: str
    model_version: str
    components: int
    conditioned: bool  # the model takes sex and age
    clips: tuple[ClipSource, ...]
    csv_rows: tuple[dict[str, float | str], ...] = ()

    @property
    def sequences(self) -> int:
        return self.spec.bodies.count * self.spec.motions.sequences_per_body

    @property
    def samples(self) -> int:
        return self.sequences * self.spec.motions.window

    @property
    def shards(self) -> int:
        return math.ceil(self.samples / self.spec.shard_size)

    def shard_samples(self, shard: int) -> range:
        size = self.spec.shard_size
        return range(shard * size, min((shard + 1) * size, self.samples))

    @property
    def key(self) -> str:
        """A digest of everything that fixes the output's bytes."""
        text = "\n".join([self.spec.model_dump_json(), self.model_dir, self.model_version,
                          *(f"{c.name}:{c.sha256}:{c.weight}" for c in self.clips), repr(self.csv_rows)])
        return hashlib.sha256(text.encode()).hexdigest()

    def shard_name(self, shard: int) -> str:
        return f"{self.spec.name}-{shard:06d}.tar"


def _rng(seed: int, stream: int, index: int) -> np.random.Generator:
    return np.random.default_rng([seed, stream, index])


def _uniform(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    lo, hi = lo_hi
    return float(lo + (hi - lo) * rng.random())


def draw_body(plan: Plan, index: int) -> BodyDraw:
    spec = plan.spec.bodies
    rng = _rng(plan.spec.seed, _BODY, index)
    sexes, weights = list(spec.sex), np.array(list(spec.sex.values()))
    sex = sexes[int(rng.choice(len(sexes), p=weights / weights.sum()))]
    age = _uniform(rng, spec.age)
    targets = {name: _uniform(rng, r) for name, r in spec.measurements.items()}
    if plan.csv_rows:
        row = dict(plan.csv_rows[index % len(plan.csv_rows)])
        sex = str(row.pop("sex", sex))
        age = float(row.pop("age", age))
        targets = {k: float(v) for k, v in row.items()}
    normal = rng.standard_normal(plan.components)
    if not plan.conditioned:
        sex, age = None, None
    return BodyDraw(sex, age, targets, normal)


def draw_sequence(plan: Plan, index: int) -> SequenceDraw:
    motions, cams = plan.spec.motions, plan.spec.cameras
    rng = _rng(plan.spec.seed, _SEQUENCE, index)
    weights = np.array([c.weight for c in plan.clips])
    clip = int(rng.choice(len(plan.clips), p=weights / weights.sum()))
    start = int(rng.integers(plan.clips[clip].windows)) * motions.stride
    crng = _rng(plan.spec.seed, _CAMERA, index)
    cameras = np.array([[_uniform(crng, cams.azimuth), _uniform(crng, cams.elevation), _uniform(crng, cams.distance)]
                        for _ in range(cams.count)])
    return SequenceDraw(index // motions.sequences_per_body, clip, start, cameras)


def _windows(name: str, data: bytes, spec: DatasetSpec) -> int:
    """Window starts that fit in the clip (a possible calibration first frame and one frame of
    margin are not counted as motion)."""
    motion = parse_bvh(data)
    usable = (motion.num_frames - 2) * motion.frame_time
    frames = math.floor(usable * spec.motions.fps + 1e-9) + 1
    count = (frames - spec.motions.window) // spec.motions.stride + 1
    if count < 1:
        raise InputRejected(f"motions: clip {name!r} has {frames} frames at {spec.motions.fps:g} fps, "
                            f"fewer than the window of {spec.motions.window}")
    return count


def _source(name: str, path: Path, weight: float, spec: DatasetSpec) -> ClipSource:
    data = path.read_bytes()
    return ClipSource(name, str(path.resolve()), hashlib.sha256(data).hexdigest(), weight, _windows(name, data, spec))


def resolve_clips(spec: DatasetSpec, library_dir: Path) -> tuple[ClipSource, ...]:
    """The spec's clips: library clips by id, then every BVH of `bvh_dir` (sorted by name)."""
    library = ClipLibrary(library_dir)
    out = []
    for i, clip in enumerate(spec.motions.clips):
        try:
            path = library.path(clip.name)
        except KeyError:
            raise InputRejected(f"motions.clips.{i}.name: no clip {clip.name!r} in the library {library_dir} "
                                f"(have: {', '.join(library.ids())})") from None
        out.append(_source(clip.name, path, clip.weight, spec))
    if spec.motions.bvh_dir is not None:
        folder = spec.motions.bvh_dir
        files = sorted(folder.glob("*.bvh")) if folder.is_dir() else []
        if not files:
            raise InputRejected(f"motions.bvh_dir: no .bvh files in {folder}")
        out += [_source(p.stem, p, spec.motions.bvh_weight, spec) for p in files]
    return tuple(out)


def read_csv(path: Path, names: list[str]) -> tuple[dict[str, float | str], ...]:
    """Rows of measurement vectors; `InputRejected` for an unknown column or a bad value."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise InputRejected(f"bodies.csv: cannot read {path}: {exc.strerror}") from None
    allowed = set(names) | {"sex", "age"}
    out = []
    for n, row in enumerate(rows, start=2):
        unknown = set(row) - allowed
        if unknown:
            raise InputRejected(f"bodies.csv: unknown column(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
        try:
            out.append({k: (v.strip() if k == "sex" else float(v)) for k, v in row.items() if v not in ("", None)})
        except ValueError:
            raise InputRejected(f"bodies.csv line {n}: not a number in {row}") from None
    if not out:
        raise InputRejected(f"bodies.csv: {path} has no rows")
    return tuple(out)


__all__ = ["ClipSource", "BodyDraw", "SequenceDraw", "Plan", "draw_body", "draw_sequence", "resolve_clips", "read_csv"]
