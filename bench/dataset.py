"""Dataset benchmark (section `dataset`): annotated frames/s per core with and without renders,
scaling from 1 to 2 workers locally and on a real Dask cluster, the per-frame cost breakdown,
bytes per frame of each output and the peak RSS per worker on a 10,000-frame run.

Frames come from the CMU clips of the mocap folder. The spec of the throughput figures is the
issue's: joints3d + keypoints2d for 4 cameras + baked float16 vertices, and with the three renders
at 320 x 240 (4 cameras). Scaling rates are taken between the first shard finishing on every
worker and the last one, so process start-up and the first model load are not counted.
`python -m bench.dataset [--model DIR]` runs it alone.
"""

from __future__ import annotations

import argparse
import io
import os
import shutil
import socket
import subprocess
import sys
import tarfile
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MOCAP = ROOT.parent / "shared" / "data" / "mocap"
GEOMETRY = ["joints3d", "keypoints2d", "vertices"]
RENDERS = ["depth", "segmentation", "rgb"]
WINDOW = 240


def spec_dict(name: str, bodies: int, outputs: list[str], clips: Path, window: int = WINDOW,
              shard: int = WINDOW) -> dict:
    """The benchmark's dataset spec (4 cameras at 320 x 240, the clips of `clips`), unparsed."""
    return {"name": name, "seed": 1, "shard_size": shard, "bodies": {"count": bodies},
            "motions": {"bvh_dir": str(clips), "window": window, "fps": 30, "stride": 10},
            "cameras": {"count": 4, "focal_mm": 50, "distance": [2.5, 3.5], "resolution": [320, 240]},
            "outputs": outputs}


def _spec(name: str, bodies: int, outputs: list[str], clips: Path, window: int = WINDOW, shard: int = WINDOW):
    from service.datasets.spec import parse_spec

    return parse_spec(spec_dict(name, bodies, outputs, clips, window, shard))


def _bytes_per_output(shard: Path, samples: int) -> dict[str, float]:
    """Mean bytes per frame of each output in a shard (npz arrays counted by their raw size)."""
    sizes: dict[str, float] = defaultdict(float)
    with tarfile.open(shard) as tar:
        for member in tar.getmembers():
            kind = member.name.split(".", 1)[1]
            if kind == "npz":
                with np.load(io.BytesIO(tar.extractfile(member).read())) as z:
                    for name in z.files:
                        sizes[name] += z[name].nbytes
            else:
                sizes[kind.split(".", 1)[1] if kind.startswith("cam") else kind] += member.size
        sizes["tar_total"] = shard.stat().st_size
    return {k: round(v / samples, 1) for k, v in sorted(sizes.items())}


def _single_core(plan, shards: list[int], out: Path) -> dict:
    """Frames/s of shards computed in this process on one CPU (affinity; one BLAS thread; llvmpipe
    rasterising on the calling thread, the Rasterizer's default), after a warm-up shard. Wall
    rates and CPU-time rates (frames per second of this process' CPU time: on the shared machine
    the wall clock also counts other jobs' time slices on that CPU)."""
    from service.datasets.worker import compute_shard

    out.mkdir(parents=True, exist_ok=True)
    cpus = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {max(cpus)})
    try:
        compute_shard(plan, shards[0], str(out))  # loads the model, clips, GL context
        rates, cpu_rates, stages = [], [], defaultdict(float)
        frames = 0
        for k in shards[1:]:
            start, cpu = time.perf_counter(), time.process_time()
            record = compute_shard(plan, k, str(out))
            rates.append(record["samples"] / (time.perf_counter() - start))
            cpu_rates.append(record["samples"] / (time.process_time() - cpu))
            frames += record["samples"]
            for stage, seconds in record["timings"].items():
                stages[stage] += seconds
    finally:
        os.sched_setaffinity(0, cpus)
    name = plan.shard_name(shards[-1])
    return {"frames_per_s_per_core": round(float(np.median(rates)), 1), "best_frames_per_s_per_core": round(max(rates), 1),
            "runs": [round(r, 1) for r in rates],
            "cpu_frames_per_s_per_core": round(float(np.median(cpu_rates)), 1), "cpu_runs": [round(r, 1) for r in cpu_rates],
            "ms_per_frame": {s: round(v * 1e3 / frames, 4) for s, v in stages.items()},
            "bytes_per_frame": _bytes_per_output(out / name, record["samples"])}


def _rate(plan, out: Path, workers: int, scheduler: str | None = None, dask_workers: list[str] | None = None) -> dict:
    """Samples/s of a whole run, between the moment every worker has finished a shard and the end."""
    from service.datasets.runner import run_dataset

    stamps: list[tuple[float, int]] = []
    records: list = []
    run_dataset(plan, out, workers=workers, scheduler=scheduler, records=records, dask_workers=dask_workers,
                progress=lambda done, total: stamps.append((time.perf_counter(), done)))
    (t0, d0), (t1, d1) = stamps[workers], stamps[-1]
    rss: dict[int, float] = {}
    for r in records:
        rss[r["worker_pid"]] = max(rss.get(r["worker_pid"], 0.0), r["peak_rss_mb"])
    return {"frames_per_s": round((d1 - d0) / (t1 - t0), 1), "frames": plan.samples, "workers": workers,
            "peak_rss_mb_per_worker": sorted(round(v, 1) for v in rss.values())}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Cluster:
    """A `dask scheduler` and `workers` `dask worker` processes (one thread each) on loopback, the
    workers with the environment the README gives them (`WORKER_ENV`: no statistical profiler)."""

    def __init__(self, workers: int, logs: Path):
        from service.datasets.executors import WORKER_ENV

        port = _free_port()
        self.address = f"tcp://127.0.0.1:{port}"
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        worker_env = {**env, **WORKER_ENV}
        log = open(logs / f"dask-{workers}.log", "wb")
        self.procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port",
                                        str(port), "--dashboard-address", ":0", "--no-show"], stdout=log,
                                       stderr=subprocess.STDOUT, env=env)]
        time.sleep(1.0)
        self.procs += [subprocess.Popen([sys.executable, "-m", "dask", "worker", self.address, "--nthreads", "1",
                                         "--host", "127.0.0.1", "--dashboard-address", ":0", "--no-nanny",
                                         "--local-directory", str(logs / f"w{workers}-{i}")],
                                        stdout=log, stderr=subprocess.STDOUT, env=worker_env) for i in range(workers)]
        from distributed import Client

        with Client(self.address, timeout="60s") as client:
            client.wait_for_workers(workers, timeout=120)

    def worker_addresses(self) -> list[str]:
        from distributed import Client

        with Client(self.address, timeout="60s") as client:
            return sorted(client.scheduler_info()["workers"])

    def close(self) -> None:
        for p in reversed(self.procs):
            p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:  # a worker slow to stop on a loaded machine
                p.kill()
                p.wait()


def _scaling(make_plan_for, work: Path, repeats: int = 5) -> dict:
    """Local and Dask runs of one 9,600-frame spec, interleaved (local 1, Dask 1, local 2, Dask 2,
    `repeats` times) so the shared machine's drift reaches every mode alike; medians. One cluster
    of 2 workers serves both Dask counts (a 1-worker run is restricted to the first worker; the
    idle one costs a few per cent of the core the run leaves free)."""
    plan = make_plan_for("scale", 40)
    runs: dict[str, list[dict]] = defaultdict(list)
    cluster = _Cluster(2, work)
    try:
        first = [cluster.worker_addresses()[0]]
        for _ in range(repeats):
            for workers in (1, 2):
                runs[f"local_{workers}"].append(_rate(plan, work / "local", workers))
                shutil.rmtree(work / "local")
                runs[f"dask_{workers}"].append(_rate(plan, work / "dask", workers, scheduler=cluster.address,
                                                     dask_workers=first if workers == 1 else None))
                shutil.rmtree(work / "dask")
    finally:
        cluster.close()
    out: dict = {}
    for mode, rates in runs.items():
        median = float(np.median([r["frames_per_s"] for r in rates]))
        out[mode] = {**rates[0], "frames_per_s": round(median, 1), "runs": [r["frames_per_s"] for r in rates],
                     "peak_rss_mb_per_worker": max((r["peak_rss_mb_per_worker"] for r in rates), key=max)}
    for kind in ("local", "dask"):
        out[f"{kind}_speedup_2_over_1"] = round(out[f"{kind}_2"]["frames_per_s"] / out[f"{kind}_1"]["frames_per_s"], 3)
    for w in (1, 2):
        out[f"dask_over_local_{w}"] = round(out[f"dask_{w}"]["frames_per_s"] / out[f"local_{w}"]["frames_per_s"], 3)
    return out


def run(model_path: str, mocap_dir: Path = MOCAP) -> dict:
    from service.datasets.planning import make_plan

    work = Path(tempfile.mkdtemp(prefix="bench-dataset-"))
    clips = work / "clips"
    clips.mkdir()
    for bvh in sorted(mocap_dir.glob("cmu_*.bvh")):
        shutil.copy(bvh, clips / bvh.name)
    library = work / "library"

    def plan_for(name, bodies, outputs=GEOMETRY, window=WINDOW, shard=WINDOW):
        return make_plan(_spec(name, bodies, outputs, clips, window, shard), model_path, library)

    try:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(1):
            geometry = _single_core(plan_for("geometry", 6), list(range(6)), work / "single")
            renders = _single_core(plan_for("renders", 4, GEOMETRY + RENDERS, window=60, shard=30), list(range(8)),
                                   work / "single")
        result = {"spec": "4 cameras, 320 x 240, CMU clips, windows of 240 frames at 30 fps", "geometry": geometry,
                  "with_renders": renders, "scaling": _scaling(plan_for, work)}
        big = plan_for("memory", 42)  # 10,080 frames
        result["run_10k_frames_2_local_workers"] = _rate(big, work / "memory", 2)
        result["note"] = ("measured on a machine shared with other engineers' jobs (2 cores): rates and scaling "
                          "are noisy; the renders use Mesa llvmpipe (CPU) through EGL")
        return result
    finally:
        shutil.rmtree(work, ignore_errors=True)


def figure(model_path: str, out_png: Path, sample: int = 30) -> None:
    """The README picture: one sample of examples/datasets/small.yaml, per camera the shaded
    render with the visible keypoints (green) and the hidden in-frame ones (red), the depth and
    the part labels."""
    from PIL import Image, ImageDraw

    from service.datasets.planning import make_plan
    from service.datasets.spec import load_spec
    from service.datasets.worker import compute_shard

    work = Path(tempfile.mkdtemp(prefix="dataset-figure-"))
    try:
        plan = make_plan(load_spec(ROOT / "examples" / "datasets" / "small.yaml"), model_path, work / "library")
        record = compute_shard(plan, sample // plan.spec.shard_size, str(work))
        with tarfile.open(work / record["name"]) as tar:
            members = {m.name: tar.extractfile(m).read() for m in tar.getmembers() if m.name.startswith(f"{sample:09d}.")}
        key = f"{sample:09d}"
        with np.load(io.BytesIO(members[f"{key}.npz"])) as z:
            uv, visible, inside = z["keypoints2d"], z["visible"], z["in_frame"]
        w, h = plan.spec.cameras.resolution
        sheet = Image.new("RGB", (3 * w, len(uv) * h))
        for c in range(len(uv)):
            rgb = Image.open(io.BytesIO(members[f"{key}.cam{c}.rgb.png"])).convert("RGB")
            draw = ImageDraw.Draw(rgb)
            for (u, v), seen, framed in zip(uv[c], visible[c], inside[c]):
                if framed:
                    draw.ellipse([u - 2, v - 2, u + 2, v + 2], fill=(40, 220, 40) if seen else (230, 40, 40))
            depth = np.array(Image.open(io.BytesIO(members[f"{key}.cam{c}.depth.png"]))).astype(np.float64)
            body = depth > 0
            grey = np.zeros_like(depth)
            if body.any():
                lo, hi = depth[body].min(), depth[body].max()
                grey[body] = 255 - 200 * (depth[body] - lo) / max(hi - lo, 1.0)
            labels = np.array(Image.open(io.BytesIO(members[f"{key}.cam{c}.seg.png"])))
            palette = (np.random.default_rng(4).uniform(60, 255, (256, 3)) * (np.arange(256) > 0)[:, None]).astype(np.uint8)
            for i, image in enumerate([rgb, Image.fromarray(grey.astype(np.uint8)).convert("RGB"),
                                       Image.fromarray(palette[labels])]):
                sheet.paste(image, (i * w, c * h))
        out_png.parent.mkdir(parents=True, exist_ok=True)
        sheet.save(out_png)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main() -> int:
    import json

    p = argparse.ArgumentParser()
    p.add_argument("--model", default="model_store/default")
    p.add_argument("--mocap", default=str(MOCAP))
    p.add_argument("--figure", help="write the README's sample picture here instead of benchmarking")
    args = p.parse_args()
    if args.figure:
        figure(args.model, Path(args.figure))
        return 0
    print(json.dumps(run(args.model, Path(args.mocap)), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
