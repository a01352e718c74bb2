"""`bodies`: the command-line edge of the project (assets, population, measure, train, make, serve,
match, clips)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

DEFAULT_MODEL = "model_store/default"


def _cmd_assets(args) -> int:
    from service.body.assets import AssetError, cache_file, ensure_assets, load_assets

    try:
        path = ensure_assets()
    except AssetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    a = load_assets()
    print(f"assets ready: {path} ({path.stat().st_size / 1e6:.1f} MB, {len(a.target_names)} targets)")
    assert path == cache_file()
    return 0


def _reference_measurements():
    from service.body.definitions import define_measurements
    from service.body.template import load_template

    template = load_template()
    base = template.base_vertices.copy()
    base[:, 1] -= base[: template.body_vertex_count, 1].min()
    return template, define_measurements(template, base)


def _cmd_population(args) -> int:
    from service.body.assets import load_assets
    from service.body.definitions import define_measurements
    from service.training.population import format_summary, sample_population, summary

    template, ms = _reference_measurements()
    pop = sample_population(load_assets(), ms, args.count, args.seed)
    mean_ms = define_measurements(template, pop.vertices.mean(axis=0))
    print(format_summary(summary(pop, mean_ms)))
    if args.preview:
        from service.training.preview import contact_sheet

        values = mean_ms.evaluate(pop.vertices, ["height", "weight"])
        labels = [f"{s} {h:.0f} cm {w:.0f} kg" for s, (h, w) in zip(pop.sex, values)]
        contact_sheet(pop.vertices[:, : template.body_vertex_count], template.triangles, labels, args.preview)
        print(f"preview written to {args.preview}")
    if args.out:
        np.savez(args.out, vertices=pop.vertices.astype(np.float32), sex=pop.sex)
    return 0


def load_mesh_vertices(path: str) -> np.ndarray:
    """Vertices of an OBJ/PLY/GLB in file order (a GLB made by us is un-split back to the template)."""
    import trimesh

    p = Path(path)
    if p.suffix.lower() == ".glb":
        from service.gltf.writer import read_glb_skinned
        from service.body.template import load_template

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


def _body_measurements(model_path: str | None):
    """The model's definitions when a model is there, else those of the MakeHuman base mesh."""
    path = Path(model_path or DEFAULT_MODEL)
    if (path / "measurements.npz").exists():
        from service.body.measure import MeasurementSet

        return MeasurementSet.load(path / "measurements.npz")
    if model_path:
        raise FileNotFoundError(f"{path}: no trained model (run `bodies train --out {path}`)")
    return _reference_measurements()[1]


def _cmd_measure(args) -> int:
    from service.body.assets import BODY_VERTEX_COUNT

    ms = _body_measurements(args.model)
    try:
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


def _cmd_train(args) -> int:
    from service.training.train import TrainConfig, train

    cfg = TrainConfig(population=args.population, scans=args.scans, units=args.units, align=args.align,
                      components=args.components, samples=args.samples, test_targets=args.test_targets,
                      trees=args.trees, depth=args.depth, split_trials=args.split_trials, min_leaf=args.min_leaf,
                      seed=args.seed, jobs=args.jobs, report=not args.no_report)
    manifest = train(args.out, cfg)
    print(f"model {manifest['model_version']} written to {args.out}")
    return 0


def _cmd_make(args) -> int:
    from service.body.model import BodyModel, RequestError

    model = BodyModel.load(args.model)
    try:
        targets = json.loads(args.measurements)
        sol = model.solve({k: float(v) for k, v in targets.items()}, args.solver)
    except (json.JSONDecodeError, TypeError, ValueError) as exc:
        errors = exc.errors if isinstance(exc, RequestError) else [{"field": "measurements", "reason": str(exc)}]
        print(json.dumps({"errors": errors}, indent=2), file=sys.stderr)
        return 2
    report = sol.report(targets)
    if args.strict and sol.unmet:
        print(json.dumps({"errors": [{"field": f"measurements.{name}", "reason": f"not met by {r:+.2f}"}
                                     for name, r in sol.unmet.items()], **report}, indent=2), file=sys.stderr)
        return 3
    _write_body(model.decode(sol.weights), args.output, args.rig)
    print(json.dumps(report, indent=2))
    return 0


def _write_body(vertices: np.ndarray, output: str, rig: str) -> None:
    suffix = Path(output).suffix.lower()
    if suffix == ".glb":
        from service.assembly.body_glb import body_glb

        Path(output).write_bytes(body_glb(vertices, rig))
        return
    import trimesh

    from service.body.template import load_template

    template = load_template()
    mesh = trimesh.Trimesh(vertices[: template.body_vertex_count], template.triangles, process=False)
    mesh.export(output)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bodies", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("assets", help="fetch and cache the MakeHuman CC0 assets").set_defaults(fn=_cmd_assets)
    pop = sub.add_parser("population", help="sample and summarise a population of registered bodies")
    pop.add_argument("--count", type=int, default=1000)
    pop.add_argument("--seed", type=int, default=0)
    pop.add_argument("--preview", help="write a contact sheet PNG")
    pop.add_argument("--out", help="write the bodies as .npz")
    pop.set_defaults(fn=_cmd_population)
    me = sub.add_parser("measure", help="print the measurements of a mesh (cm, kg) as JSON")
    me.add_argument("mesh")
    me.add_argument("--model", default=None)
    me.set_defaults(fn=_cmd_measure)
    tr = sub.add_parser("train", help="train a body model")
    src = tr.add_mutually_exclusive_group()
    src.add_argument("--scans", help="folder of registered OBJ/PLY scans")
    src.add_argument("--population", type=int, default=1000)
    tr.add_argument("--units", choices=["m", "dm", "cm", "mm"])
    tr.add_argument("--align", action="store_true", help="rigidly align scans to the first one")
    tr.add_argument("--components", type=int, default=25)
    tr.add_argument("--samples", type=int, default=10000)
    tr.add_argument("--test-targets", type=int, default=1000)
    tr.add_argument("--trees", type=int, default=50)
    tr.add_argument("--depth", type=int, default=15)
    tr.add_argument("--split-trials", type=int, default=13)
    tr.add_argument("--min-leaf", type=int, default=30)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--jobs", type=int, default=2)
    tr.add_argument("--no-report", action="store_true")
    tr.add_argument("--out", default=DEFAULT_MODEL)
    tr.set_defaults(fn=_cmd_train)
    mk = sub.add_parser("make", help="make one body from measurements")
    mk.add_argument("--measurements", required=True, help='JSON, e.g. \'{"height": 180}\' (cm, kg)')
    mk.add_argument("--solver", choices=["refine", "forest", "linear"], default="refine")
    mk.add_argument("--model", default=DEFAULT_MODEL)
    mk.add_argument("--rig", default="game_engine")
    mk.add_argument("--strict", action="store_true", help="fail (exit 3, no file) when a measurement is not met")
    mk.add_argument("-o", "--output", required=True, help="body.ply | body.obj | body.glb")
    mk.set_defaults(fn=_cmd_make)
    _add_serve(sub)
    ma = sub.add_parser("match", help="print how a BVH skeleton maps onto a rig")
    ma.add_argument("bvh")
    ma.add_argument("--rig", default="game_engine", choices=["game_engine", "mixamo", "cmu_mb", "default"])
    ma.set_defaults(fn=_cmd_match)
    cl = sub.add_parser("clips", help="the clip library: build the built-in clips, import BVH files, list")
    cl.add_argument("action", choices=["build", "import", "list"])
    cl.add_argument("directory", nargs="?", help="folder of BVH files (import)")
    cl.add_argument("--library", help="library folder (default $BODIES_CLIPS or $BODIES_DATA/clips)")
    cl.set_defaults(fn=_cmd_clips)
    return p


def _cmd_match(args) -> int:
    from service.motion.bvh import BvhError
    from service.motion.match import MatchError, match_command

    try:
        print(match_command(args.bvh, args.rig))
    except (BvhError, MatchError, OSError) as exc:
        print(f"error: {args.bvh}: {exc}", file=sys.stderr)
        return 2
    return 0


def _cmd_clips(args) -> int:
    from service.motion.clips import clips_command, default_library_dir

    return clips_command(args.action, args.directory, args.library or str(default_library_dir()))


def _add_serve(sub) -> None:
    sv = sub.add_parser("serve", help="serve the REST API with uvicorn")
    sv.add_argument("--host", default="127.0.0.1")
    sv.add_argument("--port", type=int, default=8000)
    sv.add_argument("--workers", type=int, default=1)
    sv.add_argument("--model", default=DEFAULT_MODEL)

    def serve(args) -> int:
        from service.api.server import serve as run

        return run(args.host, args.port, args.workers, args.model)

    sv.set_defaults(fn=serve)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.fn(args) or 0)
