"""Scan sets of their own topology: a remeshed population trained with `--scans`, against MakeHuman.

Population bodies (seed 7) are remeshed through one correspondence (the mean remeshed to about
`--vertices` vertices with `fast-simplification`, every body mapped by the same barycentric points),
written as OBJ scans in millimetres, and trained as a scan set of its own topology. Because each
scan is a MakeHuman body, MakeHuman's artist rig and tape on the same body are the reference:

* joints carried by the topology (each body's joints from its own vertices) against the
  `game_engine` artist rig, beside an independent auto-rig of every scan;
* the transferred measurements against MakeHuman's tape (mean absolute difference, bias,
  correlation over bodies);
* the trainer's stage times.

Writes docs/figures/scan_topology.json (other vertex counts: scan_topology_<count>.json).

    python -m bench.scan_topology [--bodies 20] [--vertices 4000]   # or bench/run.py --only scan_topology
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ROOT / "docs" / "figures"


def _scans(bodies: np.ndarray, vertices: int, folder: Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    from service.assembly.autorig_eval import remeshed
    from service.body.assets import BODY_VERTEX_COUNT
    from service.body.template import load_template
    from service.rig.surface_rig import closest_points

    triangles = load_template().triangles
    mean = bodies.mean(axis=0)[:BODY_VERTEX_COUNT]
    v, faces = remeshed(mean, triangles, vertices)
    tri, bary = closest_points(mean, triangles, v)
    scans = np.einsum("npkc,pk->npc", bodies[:, tri], bary)
    for i, scan in enumerate(scans):
        trimesh.Trimesh(scan * 1000.0, faces, process=False).export(folder / f"scan_{i:02d}.obj")
    return scans, faces


def _cm(values: np.ndarray) -> dict:
    return {"mean_cm": round(float(values.mean() * 100), 2), "p90_cm": round(float(np.percentile(values, 90) * 100), 2),
            "max_cm": round(float(values.max() * 100), 2)}


VERTICES = 4000


def run(bodies: int = 20, vertices: int = VERTICES, seed: int = 7) -> dict:
    from bench.autorig import _population
    from service.assembly.autorig_eval import ELBOWS, KNEES
    from service.assembly.autorigged import rig_mesh
    from service.assembly.scan_bodies import load_scan_topology
    from service.assembly.scan_topology import scan_topology
    from service.body.assets import load_assets
    from service.body.definitions import define_measurements
    from service.body.model import BodyModel
    from service.body.template import load_template
    from service.rig.autorig.specs import rig_spec
    from service.rig.rig import load_rig
    from service.training.train import TrainConfig, train

    population = _population(bodies, seed)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "scans"
        folder.mkdir()
        scans, faces = _scans(population, vertices, folder)
        start = time.perf_counter()
        train(Path(tmp) / "model", TrainConfig(scans=str(folder), samples=2000, test_targets=0, trees=8, depth=10,
                                               report=False), topology=scan_topology)
        train_s = time.perf_counter() - start
        timings = json.loads((Path(tmp) / "model" / "timings.json").read_text())
        manifest = json.loads((Path(tmp) / "model" / "manifest.json").read_text())
        model, topology = BodyModel.load(Path(tmp) / "model"), load_scan_topology(Path(tmp) / "model")
        carried = topology.rig("game_engine").heads(scans)
        ours = model.measurements.evaluate(scans)
    artist = load_rig("game_engine")
    compared = np.flatnonzero(rig_spec("game_engine").skinned)
    names = [artist.bones[j] for j in compared]
    truth = artist.heads(population)[:, compared]
    carried_error = np.linalg.norm(carried[:, compared] - truth, axis=2)
    own = np.stack([rig_mesh(s, faces, "game_engine").heads[compared] for s in scans])
    own_error = np.linalg.norm(own - truth, axis=2)
    pick = lambda e, group: e[:, [names.index(n) for n in group]]  # noqa: E731
    tape = define_measurements(load_template(), load_assets().standing_base_vertices())
    theirs = tape.evaluate(population)
    gap = ours - theirs
    result = {
        "bodies": bodies, "seed": seed, "vertices": int(scans.shape[1]), "faces": int(len(faces)),
        "train_s": round(train_s, 2), "stages_s": {k: round(v, 2) for k, v in timings.items()},
        "topology_step_s": manifest["topology"]["timings_s"], "warnings": manifest["topology"]["warnings"],
        "joints_vs_artist_rig": {
            "carried_by_topology": {**_cm(carried_error), "elbows": _cm(pick(carried_error, ELBOWS)),
                                    "knees": _cm(pick(carried_error, KNEES)),
                                    "spread_over_bodies_cm": round(float(carried_error.std(axis=0).mean() * 100), 2)},
            "autorigged_per_scan": {**_cm(own_error), "elbows": _cm(pick(own_error, ELBOWS)),
                                    "knees": _cm(pick(own_error, KNEES))},
            "per_joint_mean_cm": {n: round(float(e * 100), 2) for n, e in zip(names, carried_error.mean(axis=0))}},
        "measurements_vs_makehuman_tape": {
            n: {"mean_abs": round(float(np.abs(gap[:, j]).mean()), 2), "bias": round(float(gap[:, j].mean()), 2),
                "correlation": round(float(np.corrcoef(ours[:, j], theirs[:, j])[0, 1]), 3), "unit": tape[n].unit}
            for j, n in enumerate(tape.names)},
    }
    FIGURES.mkdir(parents=True, exist_ok=True)
    name = "scan_topology.json" if vertices == VERTICES else f"scan_topology_{vertices}.json"
    (FIGURES / name).write_text(json.dumps(result, indent=1) + "\n")
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bodies", type=int, default=20)
    parser.add_argument("--vertices", type=int, default=VERTICES)
    args = parser.parse_args()
    print(json.dumps(run(args.bodies, args.vertices), indent=1))


if __name__ == "__main__":
    main()
