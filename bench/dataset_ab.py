"""A/B of dataset shards between a git revision and the working tree, in one process pinned to one
CPU, alternated shard by shard (`bench.fresh_ab` exports the revision's `service` package).

The shared machine's speed moves by tens of percent within minutes, so two `bench.dataset` runs
minutes apart do not compare; alternating old and new on the same shards does. Reports per side the
median wall and CPU-time frames/s and the per-stage ms a frame, the paired new/old ratios, and
whether every shard's SHA-256 agrees (a speed change must leave the bytes alone).

    python -m bench.dataset_ab --model model_store/default --rev main [--rounds 4] [--renders]
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.dataset import GEOMETRY, MOCAP, RENDERS, spec_dict
from bench.fresh_ab import PACKAGES, export_revision

SHARDS = 6  # one body and one 240-frame window each (60 frames with renders); the first warms up


def _side(package: str, spec: dict, model: str, work: Path):
    """(plan, compute_shard, output folder) of one package."""
    parse_spec = importlib.import_module(f"{package}.datasets.spec").parse_spec
    plan = importlib.import_module(f"{package}.datasets.planning").make_plan(parse_spec(spec), model, work / "library")
    out = work / "shards"
    out.mkdir(parents=True)
    return plan, importlib.import_module(f"{package}.datasets.worker").compute_shard, out


def run(model: str, rev: str, rounds: int, renders: bool) -> dict:
    from threadpoolctl import threadpool_limits

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        clips = work / "clips"
        clips.mkdir()
        for bvh in sorted(MOCAP.glob("cmu_*.bvh")):
            shutil.copy(bvh, clips / bvh.name)
        export_revision(rev, work / "old")
        sys.path.insert(0, str(work / "old"))
        outputs, window = (GEOMETRY + RENDERS, 60) if renders else (GEOMETRY, 240)
        spec = spec_dict("ab", SHARDS, outputs, clips, window, window)
        sides = {side: _side(package, spec, model, work / side) for side, package in PACKAGES.items()}
        wall: dict[str, list[float]] = {"old": [], "new": []}
        cpu: dict[str, list[float]] = {"old": [], "new": []}
        stages: dict[str, dict[str, list[float]]] = {"old": {}, "new": {}}
        hashes: dict[str, dict[int, str]] = {"old": {}, "new": {}}
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
        with threadpool_limits(1):
            for plan, compute, out in sides.values():
                compute(plan, 0, str(out))  # loads the model, clips, GL context
            for r in range(rounds):
                for k in range(1, SHARDS):
                    for side in ("old", "new") if (r + k) % 2 else ("new", "old"):
                        plan, compute, out = sides[side]
                        start, clock = time.perf_counter(), time.process_time()
                        record = compute(plan, k, str(out))
                        frames = record["samples"]
                        cpu[side].append(frames / (time.process_time() - clock))
                        wall[side].append(frames / (time.perf_counter() - start))
                        hashes[side][k] = record["sha256"]
                        for stage, seconds in record["timings"].items():
                            stages[side].setdefault(stage, []).append(seconds / frames * 1e3)
    result: dict = {"rev": rev, "renders": renders, "rounds": rounds}
    for side in ("old", "new"):
        result[side] = {"wall_frames_per_s": round(float(np.median(wall[side])), 1),
                        "cpu_frames_per_s": round(float(np.median(cpu[side])), 1),
                        "ms_per_frame": {k: round(float(np.median(v)), 4) for k, v in stages[side].items()}}
    for kind, rates in (("wall", wall), ("cpu", cpu)):
        result[f"paired_new_over_old_{kind}"] = round(float(np.median(np.divide(rates["new"], rates["old"]))), 3)
    result["shards_identical"] = hashes["old"] == hashes["new"]
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--rev", required=True, help="the revision to compare the working tree against")
    parser.add_argument("--rounds", type=int, default=4, help="passes over the shards (each pass alternates sides)")
    parser.add_argument("--renders", action="store_true", help="the spec with depth, segmentation and RGB renders")
    args = parser.parse_args()
    print(json.dumps(run(args.model, args.rev, args.rounds, args.renders), indent=1))


if __name__ == "__main__":
    main()
