"""A dataset run: the output folder, its manifest, resume, and the executor's shards.

The manifest is rewritten atomically after every finished shard, so a run stopped at any point
(Ctrl-C, a killed driver) leaves a manifest listing exactly the shards that are complete; the
next run with the same spec skips them. A folder holding another dataset (a different plan) is
refused rather than mixed.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

from service.datasets.executors import run_dask, run_local
from service.datasets.output_readme import output_readme
from service.datasets.parts import PARTS
from service.datasets.sampling import Plan
from service.datasets.worker import TMP_PREFIX
from service.errors import InputRejected

FORMAT = "semantic-bodies-dataset/1"
MANIFEST = "manifest.json"


def _atomic_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f"{TMP_PREFIX}{path.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def new_manifest(plan: Plan) -> dict:
    return {"format": FORMAT, "name": plan.spec.name, "plan_key": plan.key, "model_version": plan.model_version,
            "spec": plan.spec.model_dump(mode="json"), "rig": plan.spec.bodies.rig,
            "clips": [{"name": c.name, "sha256": c.sha256, "weight": c.weight, "windows": c.windows} for c in plan.clips],
            "parts": list(PARTS), "samples": plan.samples, "shard_count": plan.shards, "shards": [],
            "complete": False}


def read_manifest(out: Path) -> dict | None:
    try:
        return json.loads((out / MANIFEST).read_text())
    except FileNotFoundError:
        return None


def write_manifest(out: Path, manifest: dict) -> None:
    manifest["shards"].sort(key=lambda s: s["index"])
    _atomic_text(out / MANIFEST, json.dumps(manifest, indent=1) + "\n")


def _remove_partial(out: Path) -> None:
    """Delete the temporary files of shards whose worker died while writing them."""
    for stale in out.glob(f"{TMP_PREFIX}*"):
        stale.unlink(missing_ok=True)


def _prepare(plan: Plan, out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    manifest = read_manifest(out)
    if manifest is not None and manifest.get("plan_key") != plan.key:
        raise InputRejected(f"--out: {out} holds another dataset ({manifest.get('name')!r}, a different spec, "
                            "model or clips); choose an empty folder")
    if manifest is None:
        manifest = new_manifest(plan)
    _remove_partial(out)
    kept = [s for s in manifest["shards"] if (out / s["name"]).is_file() and (out / s["name"]).stat().st_size == s["bytes"]]
    manifest["shards"] = kept
    _atomic_text(out / "README.md", output_readme(plan))
    write_manifest(out, manifest)
    return manifest


def run_dataset(plan: Plan, out: str | Path, workers: int = 1, scheduler: str | None = None,
                progress: Callable[[int, int], None] | None = None, records: list | None = None,
                dask_workers: list[str] | None = None) -> dict:
    """Compute every shard not yet in the manifest; the final manifest. `progress(done, total)`
    is called in samples after each shard; `records` (if given) collects each new shard's full
    record, with its per-stage timings and the worker's peak RSS. `dask_workers` restricts a
    cluster run to those worker addresses."""
    out = Path(out).resolve()
    manifest = _prepare(plan, out)
    done = {s["index"] for s in manifest["shards"]}
    todo = [k for k in range(plan.shards) if k not in done]
    finished = sum(s["samples"] for s in manifest["shards"])
    report = progress or (lambda done_, total: None)
    report(finished, plan.samples)
    shard_records = run_dask(plan, todo, str(out), scheduler, dask_workers) if scheduler else run_local(plan, todo, str(out), workers)
    for record in shard_records:
        if records is not None:
            records.append(record)
        manifest["shards"] = [s for s in manifest["shards"] if s["index"] != record["index"]] + [_public(record)]
        finished += record["samples"]
        write_manifest(out, manifest)
        report(finished, plan.samples)
    manifest["complete"] = len(manifest["shards"]) == plan.shards
    write_manifest(out, manifest)
    if manifest["complete"]:
        _remove_partial(out)
    return manifest


def _public(record: dict) -> dict:
    return {k: record[k] for k in ("index", "name", "sha256", "bytes", "samples", "first")}


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def verify_dataset(out: str | Path) -> list[str]:
    """Problems found in a dataset folder (empty: every shard is present with its hash)."""
    out = Path(out)
    manifest = read_manifest(out)
    if manifest is None:
        return [f"{out}: no {MANIFEST}"]
    problems = []
    for s in manifest["shards"]:
        path = out / s["name"]
        if not path.is_file():
            problems.append(f"{s['name']}: missing")
        elif sha256_file(path) != s["sha256"]:
            problems.append(f"{s['name']}: sha256 differs from the manifest")
    recorded = {s["index"] for s in manifest["shards"]}
    missing = [k for k in range(manifest["shard_count"]) if k not in recorded]
    if missing:
        problems.append(f"{len(missing)} of {manifest['shard_count']} shards not finished (run again to resume)")
    return problems


__all__ = ["run_dataset", "verify_dataset", "read_manifest", "MANIFEST", "FORMAT", "sha256_file"]
