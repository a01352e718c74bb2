"""The body commands of `bodies`: assets, population, measure, train, make.

The trainer (`service.training`: scikit-learn, matplotlib) is imported only by the commands that
train, since it is a `[train]` extra a serving image does not install.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import trimesh

from service.assembly.autorigged import rigged_glb
from service.assembly.body_glb import body_glb
from service.assembly.scan_bodies import ScanTopology, load_scan_topology
from service.body.assets import BODY_VERTEX_COUNT, AssetError, ensure_assets, load_assets
from service.body.definitions import define_measurements
from service.body.measure import MeasurementSet
from service.body.model import BodyModel, RequestError
from service.body.template import load_template
from service.gltf.reader import read_glb_skinned


def cmd_assets(args) -> int:
    try:
        path = ensure_assets()
    except AssetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    assets = load_assets()
    print(f"assets ready: {path} ({path.stat().st_size / 1e6:.1f} MB, {len(assets.target_names)} targets)")
    return 0


def reference_measurements() -> MeasurementSet:
    """The measurement definitions on MakeHuman's base mesh (what a model defines on its mean)."""
    return define_measurements(load_template(), load_assets().standing_base_vertices())


def cmd_population(args) -> int:
    from service.training.population import format_summary, sample_population, summary  # [train] extra

    template = load_template()
    pop = sample_population(load_assets(), reference_measurements(), args.count, args.seed)
    mean_ms = define_measurements(template, pop.vertices.mean(axis=0))
    print(format_summary(summary(pop, mean_ms)))
    if args.preview:
        from service.training.preview import contact_sheet  # [train] extra (matplotlib)

        values = mean_ms.evaluate(pop.vertices, ["height", "weight"])
        labels = [f"{s} {h:.0f} cm {w:.0f} kg" for s, (h, w) in zip(pop.sex, values)]
        contact_sheet(pop.vertices[:, : template.body_vertex_count], template.triangles, labels, args.preview)
        print(f"preview written to {args.preview}")
    if args.out:
        np.savez(args.out, vertices=pop.vertices.astype(np.float32), sex=pop.sex)
    return 0


def load_mesh_vertices(path: str) -> np.ndarray:
    """Vertices of an OBJ/PLY/GLB in file order (a GLB made by us is un-split back to the template)."""
    p = Path(path)
    if p.suffix.lower() == ".glb":
        data = read_glb_skinned(p.read_bytes())
        template = load_template()
        pos = np.asarray(data["positions"], dtype=np.float64)
        if len(pos) != len(template.split_vertex):
            raise ValueError(f"{p.name}: {len(pos)} vertices; a body GLB of this template has {len(template.split_vertex)}")
        body = np.zeros((template.body_vertex_count, 3))
        body[template.split_vertex] = pos
        return body
    mesh = trimesh.load(p, process=False, maintain_order=True, force="mesh")
    return np.asarray(mesh.vertices, dtype=np.float64)


def _body_measurements(model_path: str | None, default_model: Path) -> MeasurementSet:
    """The model's definitions when a model is there, else those of the MakeHuman base mesh."""
    path = Path(model_path) if model_path else default_model
    if (path / "measurements.npz").exists():
        return MeasurementSet.load(path / "measurements.npz")
    if model_path:
        raise FileNotFoundError(f"{path}: no trained model (run `bodies train --out {path}`)")
    return reference_measurements()


def cmd_measure(args) -> int:
    try:
        ms = _body_measurements(args.model, args.settings.model)
        v = load_mesh_vertices(args.mesh)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if len(v) == BODY_VERTEX_COUNT and ms.vertex_count > BODY_VERTEX_COUNT:
        v = np.concatenate([v, np.zeros((ms.vertex_count - BODY_VERTEX_COUNT, 3))])  # measures read body only
    try:
        values = ms.evaluate_dict(v)
    except ValueError as exc:
        print(f"error: {args.mesh}: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({k: round(x, 3) for k, x in values.items()}, indent=2))
    return 0


def cmd_train(args) -> int:
    from service.assembly.scan_topology import scan_topology
    from service.training.train import TrainConfig, train  # [train] extra

    cfg = TrainConfig(population=args.population, scans=args.scans, units=args.units, align=args.align,
                      components=args.components, samples=args.samples, test_targets=args.test_targets,
                      trees=args.trees, depth=args.depth, split_trials=args.split_trials, min_leaf=args.min_leaf,
                      seed=args.seed, jobs=args.jobs, report=not args.no_report)
    out = args.out or args.settings.model
    manifest = train(out, cfg, topology=scan_topology)
    print(f"model {manifest['model_version']} written to {out}")
    return 0


def cmd_make(args) -> int:
    model = BodyModel.load(args.model or args.settings.model)
    try:
        targets = json.loads(args.measurements)
        if not isinstance(targets, dict):
            raise TypeError("measurements must be a JSON object of name: value")
        sol = model.solve({k: float(v) for k, v in targets.items()}, args.solver, sex=args.sex, age=args.age)
    except (json.JSONDecodeError, TypeError, ValueError) as exc:
        errors = exc.errors if isinstance(exc, RequestError) else [{"field": "measurements", "reason": str(exc)}]
        print(json.dumps({"errors": errors}, indent=2), file=sys.stderr)
        return 2
    report = {**sol.report(targets), "sex": args.sex, "age": args.age}
    if args.strict and sol.unmet:
        errors = [{"field": f"measurements.{name}", "reason": f"not met by {r:+.2f}"} for name, r in sol.unmet.items()]
        print(json.dumps({"errors": errors, **report}, indent=2), file=sys.stderr)
        return 3
    topology = load_scan_topology(model.path)
    if topology is not None and args.rig not in topology.rigs:
        print(json.dumps({"errors": [{"field": "rig", "reason": f"this model's bodies carry {sorted(topology.rigs)}"}]},
                         indent=2), file=sys.stderr)
        return 2
    _write_body(model.decode(sol.weights), args.output, args.rig, topology)
    print(json.dumps(report, indent=2))
    return 0


def _write_body(vertices: np.ndarray, output: str, rig: str, topology: ScanTopology | None) -> None:
    """The body as GLB (rigged) or OBJ/PLY; a scan model's on its own topology with its carried rig."""
    glb = Path(output).suffix.lower() == ".glb"
    if topology is not None and glb:
        Path(output).write_bytes(rigged_glb(vertices, topology.faces, topology.rig(rig).autorig(vertices)))
    elif topology is not None:
        trimesh.Trimesh(vertices, topology.faces, process=False).export(output)
    elif glb:
        Path(output).write_bytes(body_glb(vertices, rig))
    else:
        template = load_template()
        trimesh.Trimesh(vertices[: template.body_vertex_count], template.triangles, process=False).export(output)


__all__ = ["cmd_assets", "cmd_population", "cmd_measure", "cmd_train", "cmd_make", "load_mesh_vertices",
           "reference_measurements"]
