"""The clip library: BVH clips in one folder, the built-in ones and those a user imported.

The folder holds `<id>.bvh` files plus `library.json` (id -> name, description, loop, source,
duration_s, fps, joints, frames, sha256). `build_library(dir)` writes the built-in clips
(`service.motion.synth`) and their entries; `ClipLibrary(dir)` lists and serves the clips and
imports user BVH files (validated with `parse_bvh`). Every file is replaced atomically.

The index is only ever updated, never rewritten from scratch: an index that cannot be read as
entries raises `CorruptIndexError` naming the file rather than being taken for an empty one
(the next write would then have dropped every entry it held).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import tempfile
import threading
from pathlib import Path

from service.motion.io.bvh_read import BvhError, BvhLimits, parse_bvh
from service.motion.io.bvh_write import write_bvh
from service.motion.skeleton import Motion
from service.motion.synth import BUILTIN, BUILTIN_IDS

log = logging.getLogger("service.clips")

INDEX = "library.json"
CLIP_ID = re.compile(r"[a-z0-9][a-z0-9_-]{0,63}")
IMPORT_LIMITS = BvhLimits(max_bytes=16 << 20)  # the API's upload limit


class CorruptIndexError(Exception):
    """`library.json` exists but is not a JSON object of clip entries. Not an `OSError`: no
    caller may take it for a missing or read-only library and carry on."""

    def __init__(self, path: Path, reason: str) -> None:
        self.path = path
        super().__init__(f"the clip library index {path} is corrupt ({reason}); repair or delete it "
                         "(the clips stay; without an index their entries are read from the BVH files)")


def build_library(directory: str | Path) -> list[dict]:
    """Write the built-in clips (`<id>.bvh`) and their entries in `library.json`; the entries."""
    return ClipLibrary(directory, auto_build=False).build()


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def clip_id_of(stem: str) -> str:
    """A clip id from a file name: lower case, runs of other characters become '-'."""
    slug = re.sub(r"[^a-z0-9_]+", "-", stem.lower()).strip("-_")[:64]
    return slug or "clip"


def describe(motion: Motion) -> dict:
    """The index fields that come from the motion itself."""
    frames = motion.num_frames
    return {"duration_s": round(frames * motion.frame_time, 4), "fps": round(1.0 / motion.frame_time, 4),
            "joints": motion.num_joints, "frames": frames}


class ClipLibrary:
    """The clips in `directory`. With `auto_build` the built-in clips are written the first time
    the library is read and a built-in clip is missing."""

    def __init__(self, directory: str | Path, auto_build: bool = True):
        self.dir = Path(directory)
        self.auto_build = auto_build
        self._lock = threading.RLock()
        self._checked = False

    # -- reading

    def _index(self) -> dict[str, dict]:
        """The index entries; {} when there is no index yet; `CorruptIndexError` when unreadable."""
        path = self.dir / INDEX
        try:
            data = json.loads(path.read_bytes())
        except FileNotFoundError:
            return {}
        except ValueError as exc:  # not JSON, or not UTF-8
            raise CorruptIndexError(path, str(exc)) from exc
        if not isinstance(data, dict) or not all(isinstance(e, dict) for e in data.values()):
            raise CorruptIndexError(path, "not an object of clip entries")
        return data

    def _ensure(self) -> None:
        if self.auto_build and not self._checked:
            with self._lock:
                if not self._checked:
                    if any(not (self.dir / f"{c}.bvh").is_file() for c in BUILTIN_IDS):
                        try:
                            self.build()
                        except OSError as exc:  # a read-only library: serve what is there
                            log.warning("cannot write the built-in clips", extra={"fields": {
                                "event": "clip_build_failed", "dir": str(self.dir), "error": str(exc)}})
                    self._checked = True

    def list(self) -> list[dict]:
        """Every clip present: {id, name, duration_s, fps, joints, frames, loop, builtin, description};
        built-in clips first, then the others by id."""
        self._ensure()
        index = self._index()
        out = []
        for path in sorted(self.dir.glob("*.bvh")):
            cid = path.stem
            if not CLIP_ID.fullmatch(cid):
                continue
            entry = index.get(cid)
            if entry is None or "frames" not in entry:
                try:
                    entry = {"name": cid, "description": "", "loop": False, "source": "file",
                             **describe(parse_bvh(path.read_bytes(), limits=IMPORT_LIMITS))}
                except (BvhError, OSError):
                    continue
            out.append({"id": cid, "name": entry.get("name", cid), "duration_s": entry["duration_s"],
                        "fps": entry["fps"], "joints": entry["joints"], "frames": entry["frames"],
                        "loop": bool(entry.get("loop", False)), "builtin": cid in BUILTIN_IDS,
                        "description": entry.get("description", "")})
        rank = {c: i for i, c in enumerate(BUILTIN_IDS)}
        return sorted(out, key=lambda e: (rank.get(e["id"], len(rank)), e["id"]))

    def ids(self) -> list[str]:
        return [e["id"] for e in self.list()]

    def path(self, clip_id: str) -> Path:
        if not isinstance(clip_id, str) or not CLIP_ID.fullmatch(clip_id):
            raise KeyError(clip_id)
        self._ensure()
        path = self.dir / f"{clip_id}.bvh"
        if not path.is_file():
            raise KeyError(clip_id)
        return path

    def get(self, clip_id: str) -> bytes:
        """The BVH bytes of a clip; KeyError when there is none."""
        return self.path(clip_id).read_bytes()

    # -- writing

    def _write_index(self, update: dict[str, dict]) -> None:
        """Merge `update` into the index as it is on disk now (another process may have written)."""
        index = self._index()
        index.update(update)
        _atomic_write(self.dir / INDEX, (json.dumps(index, indent=1, sort_keys=True) + "\n").encode())

    def build(self) -> list[dict]:
        """(Re)write the built-in clips; their entries."""
        with self._lock:
            self._index()  # a corrupt index fails the build before any file is written
            self.dir.mkdir(parents=True, exist_ok=True)
            entries = {}
            for clip in BUILTIN:
                text = write_bvh(clip.make()).encode()
                _atomic_write(self.dir / f"{clip.id}.bvh", text)
                entries[clip.id] = {"name": clip.name, "description": clip.description, "loop": clip.loop,
                                    "source": "built-in", "sha256": hashlib.sha256(text).hexdigest(),
                                    **describe(parse_bvh(text))}
            self._write_index(entries)
            self._checked = True
            return [{"id": k, **v} for k, v in entries.items()]

    def import_dir(self, src_dir: str | Path) -> list[dict]:
        """Copy every valid `*.bvh` of `src_dir` (not recursive) into the library.

        One report per file: {file, id, status, error?}: status `imported`, `replaced`,
        `unchanged` or `invalid` (with the parser's message, naming the line). Ids come from the
        file names; the built-in ids are reserved (an import named `walk` becomes `walk-1`, ...).
        """
        src = Path(src_dir)
        if not src.is_dir():
            raise NotADirectoryError(f"{src} is not a folder")
        reports, entries = [], {}
        with self._lock:
            self._ensure()
            self.dir.mkdir(parents=True, exist_ok=True)
            index = self._index()
            for path in sorted(p for p in src.iterdir() if p.suffix.lower() == ".bvh" and p.is_file()):
                report = {"file": str(path)}
                try:
                    data = path.read_bytes()
                    motion = parse_bvh(data, limits=IMPORT_LIMITS)
                except BvhError as exc:
                    reports.append({**report, "status": "invalid", "error": str(exc), "line": exc.line})
                    continue
                except OSError as exc:
                    reports.append({**report, "status": "invalid", "error": f"cannot read: {exc}", "line": None})
                    continue
                digest = hashlib.sha256(data).hexdigest()
                cid = base = clip_id_of(path.stem)
                n = 0
                while cid in BUILTIN_IDS or (cid in entries):
                    n += 1
                    cid = f"{base[:60]}-{n}"
                target = self.dir / f"{cid}.bvh"
                existed = target.is_file()
                if existed and index.get(cid, {}).get("sha256") == digest:
                    reports.append({**report, "id": cid, "status": "unchanged"})
                    entries[cid] = index[cid]
                    continue
                _atomic_write(target, data)
                entries[cid] = {"name": path.stem, "description": f"imported from {path.name}", "loop": False,
                                "source": "import", "sha256": digest, **describe(motion)}
                reports.append({**report, "id": cid, "status": "replaced" if existed else "imported"})
            if entries:
                self._write_index(entries)
        return reports


__all__ = ["INDEX", "CLIP_ID", "IMPORT_LIMITS", "CorruptIndexError", "ClipLibrary", "build_library",
           "clip_id_of", "describe"]
