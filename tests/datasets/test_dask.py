"""The Dask executor on a real cluster (a `dask scheduler` and two `dask worker` processes on
loopback): the same bytes as the local executor with one or two workers, a worker killed with
SIGKILL mid-run, and resume."""

from __future__ import annotations

import json
import os
import shutil
import signal
import tarfile

import pytest

from service.datasets.runner import read_manifest, run_dataset, sha256_file, verify_dataset

pytestmark = pytest.mark.slow


def _shard_hashes(out) -> dict[str, str]:
    return {p.name: sha256_file(p) for p in sorted(out.glob("small-*.tar"))}


def _workers(address: str) -> dict[str, int]:
    from distributed import Client

    with Client(address, timeout="30s") as client:
        return client.run(os.getpid)


def test_two_workers_write_the_local_executors_bytes(dask_cluster, small_plan, local_run, tmp_path):
    records: list = []
    manifest = run_dataset(small_plan, tmp_path / "dask2", scheduler=dask_cluster, records=records)
    assert manifest["complete"] and verify_dataset(tmp_path / "dask2") == []
    assert _shard_hashes(tmp_path / "dask2") == _shard_hashes(local_run)
    assert len({r["worker_pid"] for r in records}) == 2  # both workers took shards


def test_one_worker_writes_the_same_bytes(dask_cluster, small_plan, local_run, tmp_path):
    one = sorted(_workers(dask_cluster))[:1]
    records: list = []
    run_dataset(small_plan, tmp_path / "dask1", scheduler=dask_cluster, records=records, dask_workers=one)
    assert len({r["worker_pid"] for r in records}) == 1
    assert _shard_hashes(tmp_path / "dask1") == _shard_hashes(local_run)


def test_a_worker_killed_mid_run_loses_and_duplicates_no_sample(dask_cluster, small_plan, local_run, tmp_path):
    from distributed import Client

    killed: list[int] = []

    def kill_a_busy_worker(done: int, total: int) -> None:
        if done == 0 or killed:
            return
        with Client(dask_cluster, timeout="30s") as client:
            busy = [w for w, tasks in client.processing().items() if tasks]
            pids = client.run(os.getpid, workers=busy[:1])
        for pid in pids.values():
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    out = tmp_path / "killed"
    manifest = run_dataset(small_plan, out, scheduler=dask_cluster, progress=kill_a_busy_worker)
    assert killed, "no worker was busy after the first shard"
    assert manifest["complete"] and verify_dataset(out) == []
    assert _shard_hashes(out) == _shard_hashes(local_run)
    keys = []
    for shard in sorted(out.glob("small-*.tar")):
        with tarfile.open(shard) as tar:
            keys += [m.name.split(".")[0] for m in tar.getmembers() if m.name.endswith(".json")]
    assert keys == [f"{i:09d}" for i in range(small_plan.samples)]
    assert not list(out.glob(".tmp-*"))


def test_resume_on_the_cluster_redoes_only_unfinished_shards(dask_cluster, small_plan, local_run, tmp_path):
    out = tmp_path / "resume"
    shutil.copytree(local_run, out)
    manifest = read_manifest(out)
    manifest["shards"] = [s for s in manifest["shards"] if s["index"] in (0, 3)]
    (out / "manifest.json").write_text(json.dumps(manifest))
    records: list = []
    final = run_dataset(small_plan, out, scheduler=dask_cluster, records=records)
    assert sorted(r["index"] for r in records) == [1, 2]
    assert final["complete"] and _shard_hashes(out) == _shard_hashes(local_run)
