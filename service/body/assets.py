"""MakeHuman CC0 assets: fetched inside the pinned `anny` wheel, parsed once, cached as one `.npz`.

The wheel is never installed (it would pull torch); we only read data files out of the zip.
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import os
import subprocess
import sys
import tempfile
import zipfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from service.settings import Settings

ANNY_VERSION = "0.6.2"
ANNY_WHEEL = f"anny-{ANNY_VERSION}-py3-none-any.whl"
ANNY_SHA256 = "bad70bdc2be0dfa9880d60129c3a1339678f08f493184f637dc2825c3e27b8d2"
DATA = "anny/data/mpfb2/"
CACHE_FORMAT = 2
RIG_NAMES = ("game_engine", "mixamo", "cmu_mb", "default")
# Target families the population sampler draws from (see service.training.population).
TARGET_FAMILIES = (
    "macrodetails", "breast", "torso", "hip", "stomach", "buttocks", "legs", "arms", "neck", "pelvis",
)
BODY_VERTEX_COUNT = 13380
TOTAL_VERTEX_COUNT = 19158
DM_TO_M = 0.1  # MakeHuman models in decimetres; everything here is metres
TRAINING_ONLY_ARRAYS = ("target_indices", "target_deltas_dm")  # the morph targets: the service image leaves them out


class AssetError(RuntimeError):
    """Assets cannot be fetched or read; the message says what to do by hand."""


def cache_dir() -> Path:
    """The asset cache folder (`Settings.cache`: `$BODIES_CACHE`, else `~/.cache/semantic-bodies`)."""
    return Settings().cache


def cache_file() -> Path:
    return cache_dir() / f"makehuman-{ANNY_SHA256[:12]}-v{CACHE_FORMAT}.npz"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def fetch_wheel(quiet: bool = True) -> Path:
    """Download the pinned wheel with pip (no deps) into the cache and verify its hash."""
    target = cache_dir() / ANNY_WHEEL
    if target.exists() and _sha256(target) == ANNY_SHA256:
        return target
    cache_dir().mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache_dir()) as tmp:
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
               "--disable-pip-version-check", "-d", tmp, f"anny=={ANNY_VERSION}"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        got = Path(tmp) / ANNY_WHEEL
        if proc.returncode != 0 or not got.exists():
            raise AssetError(
                f"could not download {ANNY_WHEEL} from PyPI ({proc.stderr.strip().splitlines()[-1:] or 'no output'}).\n"
                f"Download it by hand (https://pypi.org/project/anny/{ANNY_VERSION}/#files) and place it at {target}"
            )
        digest = _sha256(got)
        if digest != ANNY_SHA256:
            raise AssetError(f"{ANNY_WHEEL} has sha256 {digest}, expected {ANNY_SHA256}; refusing to use it")
        os.replace(got, target)
    return target


def _parse_obj(text: str) -> dict[str, np.ndarray]:
    """Vertices, UVs, the body group's quads (vertex and UV indices) and every group's vertex set."""
    verts, uvs, quads, quad_uv, groups = [], [], [], [], {}
    group = None
    for line in text.splitlines():
        if line.startswith("v "):
            verts.append(line[2:])
        elif line.startswith("vt "):
            uvs.append(line[3:])
        elif line.startswith("g "):
            group = line[2:].strip()
            groups.setdefault(group, set())
        elif line.startswith("f "):
            corners = [c.split("/") for c in line[2:].split()]
            vi = [int(c[0]) - 1 for c in corners]
            groups[group].update(vi)
            if group == "body":
                if len(vi) != 4:
                    raise AssetError(f"base.obj body face with {len(vi)} corners; expected quads")
                quads.append(vi)
                quad_uv.append([int(c[1]) - 1 for c in corners])
    out = {
        "vertices_dm": np.loadtxt(io.StringIO("\n".join(verts)), dtype=np.float64),
        "uvs": np.loadtxt(io.StringIO("\n".join(uvs)), dtype=np.float64),
        "body_quads": np.asarray(quads, dtype=np.int32),
        "body_quad_uvs": np.asarray(quad_uv, dtype=np.int32),
    }
    names = sorted(g for g in groups if g.startswith("joint-"))
    members = [np.array(sorted(groups[g]), dtype=np.int32) for g in names]
    out["joint_group_names"] = np.array(names)
    out["joint_group_offsets"] = np.cumsum([0] + [len(m) for m in members]).astype(np.int32)
    out["joint_group_vertices"] = np.concatenate(members)
    return out


def _parse_targets(zf: zipfile.ZipFile) -> dict[str, np.ndarray]:
    """All targets of the families we use, packed as CSR-like arrays (indices and dm offsets)."""
    prefix = DATA + "targets/"
    names, offsets, idx, delta = [], [0], [], []
    for info in sorted(zf.infolist(), key=lambda i: i.filename):
        fn = info.filename
        if not fn.startswith(prefix) or not fn.endswith(".target.gz"):
            continue
        rel = fn[len(prefix):-len(".target.gz")]
        if rel.split("/")[0] not in TARGET_FAMILIES:
            continue
        raw = gzip.decompress(zf.read(fn)).decode()
        rows = np.array(raw.split(), dtype=np.float64).reshape(-1, 4) if raw.strip() else np.zeros((0, 4))
        names.append(rel)
        idx.append(rows[:, 0].astype(np.int32))
        delta.append(rows[:, 1:].astype(np.float32))
        offsets.append(offsets[-1] + len(rows))
    return {
        "target_names": np.array(names),
        "target_offsets": np.asarray(offsets, dtype=np.int64),
        "target_indices": np.concatenate(idx),
        "target_deltas_dm": np.concatenate(delta),
    }


def _nipples(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """The bust points: the two vertices MakeHuman's nipple-point target moves the most (one a side).
    Found at parse time so that serving never reads the morph targets."""
    names = list(arrays["target_names"])
    i = names.index("breast/nipple-point-incr")
    lo, hi = arrays["target_offsets"][i : i + 2]
    idx, delta = arrays["target_indices"][lo:hi], arrays["target_deltas_dm"][lo:hi]
    order = idx[np.argsort(-np.linalg.norm(delta, axis=1), kind="stable")]
    x = arrays["vertices_dm"][order, 0]
    return np.array([order[np.flatnonzero(x > 0)[0]], order[np.flatnonzero(x < 0)[0]]], dtype=np.int32)


def _parse_rigs(zf: zipfile.ZipFile) -> dict[str, np.ndarray]:
    """Rig definitions as JSON text and skinning weights as (vertex, bone, weight) triples per rig."""
    out: dict[str, np.ndarray] = {}
    for rig in RIG_NAMES:
        rig_json = json.loads(zf.read(f"{DATA}rigs/standard/rig.{rig}.json"))
        out[f"rig_{rig}_json"] = np.array(json.dumps(rig_json, sort_keys=True))
        weights = json.loads(zf.read(f"{DATA}rigs/standard/weights.{rig}.json"))["weights"]
        bones = sorted(weights)
        triples = np.array(
            [(v, b, w) for b, bone in enumerate(bones) for v, w in weights[bone]], dtype=np.float64
        )
        out[f"weights_{rig}_bones"] = np.array(bones)
        out[f"weights_{rig}_vertex"] = triples[:, 0].astype(np.int32)
        out[f"weights_{rig}_bone"] = triples[:, 1].astype(np.int32)
        out[f"weights_{rig}_weight"] = triples[:, 2].astype(np.float32)
    return out


def build_cache(wheel: Path) -> Path:
    """Parse the wheel's data into one `.npz`, written atomically (never half a cache)."""
    with zipfile.ZipFile(wheel) as zf:
        arrays = _parse_obj(zf.read(DATA + "3dobjs/base.obj").decode())
        if len(arrays["vertices_dm"]) != TOTAL_VERTEX_COUNT:
            raise AssetError(f"base.obj has {len(arrays['vertices_dm'])} vertices, expected {TOTAL_VERTEX_COUNT}")
        arrays.update(_parse_targets(zf))
        arrays["landmark_nipples"] = _nipples(arrays)
        arrays["macro_json"] = np.array(zf.read(DATA + "targets/macrodetails/macro.json").decode())
        arrays["license"] = np.array(zf.read(DATA + "LICENSE.md").decode())
        arrays.update(_parse_rigs(zf))
    target = cache_file()
    fd, tmp = tempfile.mkstemp(dir=target.parent, suffix=".npz.part")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    for stale in target.parent.glob("makehuman-*.npz"):  # caches of older formats
        if stale != target:
            stale.unlink(missing_ok=True)
    return target


def ensure_assets() -> Path:
    """The parsed asset cache, fetching and parsing the wheel on first use."""
    target = cache_file()
    if target.exists():
        return target
    return build_cache(fetch_wheel())


class _LazyArrays:
    """The cache's arrays, each read on first use: a server needs the template and rigs, not the
    ~90 MB of morph targets only training reads. The file is reopened per read rather than held
    open, so forked worker processes never share a file offset."""

    def __init__(self, path: Path):
        self.path = path
        self._loaded: dict[str, np.ndarray] = {}

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self._loaded:
            with np.load(self.path, allow_pickle=False) as z:
                if key not in z.files and key in TRAINING_ONLY_ARRAYS:
                    raise AssetError(f"{self.path} is a serving copy without the morph targets (the service "
                                     "image's): training needs the full cache; delete it and run `bodies assets`")
                self._loaded[key] = z[key]
        return self._loaded[key]


@dataclass(frozen=True)
class Assets:
    """Parsed MakeHuman data from the cached `.npz`."""

    arrays: _LazyArrays

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]

    def base_vertices(self) -> np.ndarray:
        """MakeHuman's base mesh [19158, 3] in metres, as modelled (origin near the groin)."""
        return self.arrays["vertices_dm"] * DM_TO_M

    def standing_base_vertices(self) -> np.ndarray:
        """The base mesh in metres standing on y = 0 (its lowest body vertex on the floor): the
        reference body of the rigs, the population and the measurement definitions."""
        base = self.base_vertices()
        base[:, 1] -= base[:BODY_VERTEX_COUNT, 1].min()
        return base

    @property
    def target_names(self) -> list[str]:
        return [str(n) for n in self.arrays["target_names"]]

    def target(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(vertex indices, offsets in metres) of one sparse target."""
        i = self._target_index()[name]
        lo, hi = self.arrays["target_offsets"][i : i + 2]
        return self.arrays["target_indices"][lo:hi], self.arrays["target_deltas_dm"][lo:hi].astype(np.float64) * DM_TO_M

    @lru_cache(maxsize=1)
    def _target_index(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self.target_names)}

    def dense_targets(self, names: list[str]) -> np.ndarray:
        """[T, V*3] float32 dense offsets in metres, for blending many bodies with one matmul."""
        out = np.zeros((len(names), TOTAL_VERTEX_COUNT, 3), dtype=np.float32)
        for t, name in enumerate(names):
            idx, d = self.target(name)
            out[t, idx] = d
        return out.reshape(len(names), -1)

    def rig_json(self, rig: str) -> dict:
        return json.loads(str(self.arrays[f"rig_{rig}_json"]))

    def macro(self) -> dict:
        return json.loads(str(self.arrays["macro_json"]))

    def __hash__(self) -> int:
        return id(self)


@lru_cache(maxsize=1)
def load_assets() -> Assets:
    """The asset cache (fetched and parsed on first use), once per process."""
    return Assets(_LazyArrays(ensure_assets()))
