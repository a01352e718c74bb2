"""`bodies dataset plan|run|info|verify`: synthetic annotated datasets from a spec.

`run` computes the shards locally (one process per core by default) or on a Dask cluster when
`--scheduler` (or `BODIES_SCHEDULER`) names one; a rerun resumes, skipping finished shards.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from service.errors import InputRejected


def add_dataset_commands(sub) -> None:
    ds = sub.add_parser("dataset", help="synthetic annotated datasets: plan, run, info, verify")
    actions = ds.add_subparsers(dest="action", required=True)
    for name, text in (("plan", "counts, estimated bytes and time of a spec"), ("run", "compute a dataset")):
        p = actions.add_parser(name, help=text)
        p.add_argument("spec", help="dataset spec (.yaml or .json)")
        p.add_argument("--model", help="model folder (default $BODIES_MODEL or model_store/default)")
        p.add_argument("--library", help="clip library folder (default $BODIES_CLIPS or $BODIES_DATA/clips)")
        p.set_defaults(fn=cmd_plan if name == "plan" else cmd_run)
    run = actions.choices["run"]
    run.add_argument("--out", required=True, help="output folder (on a cluster: a path every worker writes)")
    run.add_argument("--scheduler", help="Dask scheduler address, e.g. tcp://10.0.0.5:8786 (default $BODIES_SCHEDULER)")
    run.add_argument("--workers", type=int, help="local worker processes (default: one per core)")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    for name, text, fn in (("info", "summarise a dataset folder", cmd_info),
                           ("verify", "check every shard against its manifest hash", cmd_verify)):
        p = actions.add_parser(name, help=text)
        p.add_argument("dir")
        p.set_defaults(fn=fn)
    actions.add_parser("schema", help="print the spec's JSON Schema").set_defaults(fn=cmd_schema)


def cmd_schema(args) -> int:
    from service.datasets.spec import spec_schema

    print(json.dumps(spec_schema(), indent=2))
    return 0


def _plan(args):
    from service.datasets.planning import make_plan
    from service.datasets.spec import load_spec

    settings = args.settings
    return make_plan(load_spec(args.spec), args.model or settings.model, args.library or settings.clips_dir)


def cmd_plan(args) -> int:
    from service.datasets.planning import estimate

    try:
        plan = _plan(args)
    except InputRejected as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(estimate(plan), indent=2))
    return 0


class ProgressBar:
    """`[#####.....] 96/192 samples  41.3 samples/s  ETA 2s` on stderr, redrawn in place."""

    def __init__(self, stream=None, width: int = 30):
        self.stream, self.width = stream or sys.stderr, width
        self.start, self.first = time.monotonic(), None

    def __call__(self, done: int, total: int) -> None:
        now = time.monotonic()
        if self.first is None:
            self.first = done  # resumed samples do not count towards the rate
        rate = (done - self.first) / max(now - self.start, 1e-9)
        eta = f"{(total - done) / rate:.0f}s" if rate > 0 else "?"
        filled = int(self.width * done / max(total, 1))
        self.stream.write(f"\r[{'#' * filled}{'.' * (self.width - filled)}] {done}/{total} samples "
                          f"{rate:7.1f} samples/s  ETA {eta}   ")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()


def _cores() -> int:
    """The CPUs this process may run on (a container's share, not the host's)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def cmd_run(args) -> int:
    from service.datasets.runner import run_dataset

    scheduler = args.scheduler or args.settings.scheduler
    workers = args.workers or _cores()
    try:
        plan = _plan(args)
        manifest = run_dataset(plan, args.out, workers=workers, scheduler=scheduler,
                               progress=None if args.quiet else ProgressBar())
    except InputRejected as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\ninterrupted: the finished shards are recorded in {args.out}/manifest.json; "
              "run the same command again to resume", file=sys.stderr)
        return 130
    where = f"Dask at {scheduler}" if scheduler else f"{workers} local process(es)"
    print(f"{len(manifest['shards'])}/{manifest['shard_count']} shards, {manifest['samples']} samples in {args.out} ({where})")
    return 0 if manifest["complete"] else 1


def cmd_info(args) -> int:
    from service.datasets.runner import read_manifest

    manifest = read_manifest(Path(args.dir))
    if manifest is None:
        print(f"error: {args.dir}: no manifest.json (not a dataset folder)", file=sys.stderr)
        return 2
    spec = manifest["spec"]
    done = sum(s["samples"] for s in manifest["shards"])
    size = sum(s["bytes"] for s in manifest["shards"])
    clips = [(c["name"], c["weight"]) for c in manifest["clips"]]
    print(f"{manifest['name']}: {done}/{manifest['samples']} samples in {len(manifest['shards'])}/"
          f"{manifest['shard_count']} shards, {size / 1e6:.1f} MB, model {manifest['model_version']}, "
          f"rig {manifest['rig']}\noutputs: {', '.join(spec['outputs'])}\nclips: "
          f"{', '.join(f'{k} (weight {v:g})' for k, v in clips)}\n"
          f"complete: {'yes' if manifest['complete'] else 'no (run again to resume)'}")
    return 0


def cmd_verify(args) -> int:
    from service.datasets.runner import verify_dataset

    problems = verify_dataset(args.dir)
    for p in problems:
        print(f"error: {p}", file=sys.stderr)
    if not problems:
        print(f"{args.dir}: every shard matches its manifest hash")
    return 1 if problems else 0
