"""Upload memory benchmark: the API process's RSS while 15 MiB BVH uploads stream in.

`run(model_path, mocap_dir)` (section `uploads` of `bench/run.py`; also `python -m bench.uploads`)
starts `bodies serve --workers 1` on loopback with a stand-in animation work (the job itself runs
in worker processes, outside the measured process, and is not what is measured here), samples the
server's VmRSS every 5 ms and reports the peak growth over the idle baseline for one upload, then
for 8 parallel uploads (per upload), and the RSS left 3 s after them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
MIB = 1 << 20


def stand_in_work(vertices, rig, bvh, options, progress=None):
    """The job's work in this benchmark: nothing (the API process's memory is what is measured)."""
    return {"data": b"glTF", "media_type": "model/gltf-binary", "frames": 1, "fps": 30.0, "duration_s": 0.0}


def big_bvh(source: Path, size: int = 15 * MIB) -> bytes:
    """A valid BVH of about `size` bytes: the clip's motion rows repeated."""
    head, _, motion = source.read_bytes().partition(b"MOTION")
    lines = motion.strip().splitlines()
    frame_time, rows = lines[1], lines[2:]
    out, total = [], 0
    while total < size - 4096:
        for row in rows:
            out.append(row)
            total += len(row) + 1
            if total >= size - 4096:
                break
    return b"".join([head, b"MOTION\nFrames: ", str(len(out)).encode(), b"\n", frame_time, b"\n",
                     b"\n".join(out), b"\n"])


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


class Sampler(threading.Thread):
    def __init__(self, pid: int):
        super().__init__(daemon=True)
        self.pid, self.peak, self.running = pid, 0.0, True

    def run(self) -> None:
        while self.running:
            self.peak = max(self.peak, rss_mib(self.pid))
            time.sleep(0.005)


def _upload(url: str, body_id: str, data: bytes, statuses: list) -> None:
    with httpx.Client(timeout=120) as client:
        r = client.post(f"{url}/bodies/{body_id}/animations", files={"file": ("big.bvh", data)},
                        data={"fps": "30"})
        statuses.append(r.status_code)


def _measure(pid: int, url: str, body_id: str, data: bytes, parallel: int) -> dict:
    base = rss_mib(pid)
    sampler = Sampler(pid)
    sampler.start()
    statuses: list = []
    threads = [threading.Thread(target=_upload, args=(url, body_id, data, statuses)) for _ in range(parallel)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    seconds = time.perf_counter() - t0
    time.sleep(3)
    sampler.running = False
    sampler.join()
    return {"parallel": parallel, "statuses": sorted(set(statuses)), "baseline_mib": round(base, 1),
            "peak_growth_mib": round(sampler.peak - base, 1),
            "peak_growth_per_upload_mib": round((sampler.peak - base) / parallel, 1),
            "left_after_3s_mib": round(rss_mib(pid) - base, 1), "seconds": round(seconds, 2)}


def run(model_path: str, mocap_dir: Path) -> dict:
    data = big_bvh(mocap_dir / "cmu_01_01.bvh")
    with tempfile.TemporaryDirectory() as tmp:
        port = 18000 + os.getpid() % 1000
        env = {**os.environ, "BODIES_DATA": tmp, "BODIES_ANIMATION_WORKERS": "1", "BODIES_QUOTA_JOBS": "0",
               "BODIES_ANIMATION_WORK": "bench.uploads:stand_in_work", "PYTHONPATH": str(ROOT)}
        proc = subprocess.Popen([sys.executable, "-m", "service", "serve", "--port", str(port), "--workers", "1",
                                 "--model", str(model_path)], cwd=ROOT, env=env, stderr=subprocess.DEVNULL)
        url = f"http://127.0.0.1:{port}"
        try:
            for _ in range(600):
                try:
                    if httpx.get(url + "/readyz").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                time.sleep(0.1)
            body_id = httpx.post(url + "/bodies", json={"measurements": {"height": 175}}).json()["id"]
            out = {"upload_mib": round(len(data) / MIB, 2)}
            # a different fps per round: each upload is a new job, not a joined one
            out["one"] = _measure(proc.pid, url, body_id, data, 1)
            out["eight"] = _measure(proc.pid, url, body_id, data, 8)
            return out
        finally:
            proc.terminate()
            proc.wait(20)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--model", default=str(ROOT / "model_store" / "default"))
    p.add_argument("--mocap", default=str(ROOT.parent / "shared" / "data" / "mocap"))
    args = p.parse_args()
    print(json.dumps(run(args.model, Path(args.mocap)), indent=2))


if __name__ == "__main__":
    main()
