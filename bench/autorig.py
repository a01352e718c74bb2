"""Auto-rigging benchmark and evaluation (`bench/run.py --only autorig`).

Against MakeHuman's game_engine rig on 20 population bodies (seed 7; the transfer offsets were
fitted on seed 0): joint errors, skin weight L1, the same CMU clip (first 2 s) through both rigs
and, on the first `--causes` bodies, that distance by cause (the artist's joints or weights swapped
in) and by body region;
stage timings on one core on a 20k-vertex remesh of the template; the template remeshed to ~8k
vertices (another topology) auto-rigged and animated. Writes docs/figures/autorig.json and the
contact sheets docs/autorig_population.png and docs/autorig_remesh.png.

    python -m bench.autorig [--bodies 20] [--no-figures] [--causes 5]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MOCAP = ROOT.parent / "shared" / "data" / "mocap"
FIGURES = ROOT / "docs" / "figures"
CLIP = "cmu_01_01.bvh"


def _population(count: int, seed: int) -> np.ndarray:
    from service.body.assets import load_assets
    from service.body.definitions import define_measurements
    from service.body.template import load_template
    from service.training.population import sample_population

    assets, template = load_assets(), load_template()
    return sample_population(assets, define_measurements(template, assets.standing_base_vertices()), count, seed).vertices


def _timed_20k() -> dict:
    from threadpoolctl import threadpool_limits

    from service.assembly.autorig_eval import remeshed
    from service.assembly.autorigged import rig_mesh
    from service.body.assets import BODY_VERTEX_COUNT, load_assets
    from service.body.template import load_template

    base = load_assets().standing_base_vertices()[:BODY_VERTEX_COUNT]
    v, f = remeshed(base, load_template().triangles, 20_000)
    with threadpool_limits(1):
        rig_mesh(v, f)  # warm: imports, rig spec
        start = time.perf_counter()
        rigged = rig_mesh(v, f)
        total = time.perf_counter() - start
    return {"vertices": len(v), "triangles": len(f), "total_s": total, "stages_s": rigged.timings}


def _remesh_8k(bvh: bytes) -> tuple[dict, tuple]:
    from service.assembly.animate import AnimationOptions
    from service.assembly.autorig_eval import remeshed, score_body
    from service.assembly.autorigged import animate_rigged, rig_mesh
    from service.body.assets import BODY_VERTEX_COUNT, load_assets
    from service.body.template import load_template
    from service.rig.rig import load_rig

    full = load_assets().standing_base_vertices()
    v, f = remeshed(full[:BODY_VERTEX_COUNT], load_template().triangles, 8_000)
    rigged = rig_mesh(v, f)
    rig = load_rig("game_engine")
    compared = [rig.index(n) for n in score_body(full).joint_names]
    error = np.linalg.norm(rigged.heads - rig.heads(full), axis=1)[compared] * 100
    hm08 = score_body(full).joint_error_m.mean() * 100
    glb = animate_rigged(v, f, rigged, bvh, AnimationOptions(end=4.0))
    return ({"vertices": len(v), "triangles": len(f), "joint_mean_cm_vs_base_rig": float(error.mean()),
             "joint_mean_cm_hm08_base_mesh": float(hm08),
             "animated_glb_bytes": len(glb.data), "frames": glb.frames}, (v, f, rigged))


def _causes(population: np.ndarray, scores: list, bvh: bytes) -> dict:
    """The clip distance split by cause (joints or weights swapped for the artist's) and by region."""
    from service.assembly.autorig_eval import clip_causes

    parts = [clip_causes(v, s.rigged, bvh) for v, s in zip(population, scores)]
    cm = {k: np.concatenate([p[k] for p in parts], axis=0) * 100 for k in parts[0] if k != "region"}
    out = {k: {"p95_cm": float(np.percentile(d, 95)), "median_cm": float(np.median(d))} for k, d in cm.items()}
    d, region = cm["auto_rig"], parts[0]["region"]
    top = d > np.percentile(d, 95)
    out["auto_rig_by_region"] = {
        r: {"vertices": int(np.sum(region == r)), "median_cm": round(float(np.median(d[:, region == r])), 2),
            "p95_cm": round(float(np.percentile(d[:, region == r], 95)), 2),
            "share_of_top_5pct": round(float(top[:, region == r].sum() / top.sum()), 3)}
        for r in sorted(set(region))}
    out["bodies"] = len(parts)
    return out


def run(bodies: int = 20, seed: int = 7, figures: bool = True, causes: int = 5) -> dict:
    from service.assembly.autorig_eval import score_body, summarise

    bvh = (MOCAP / CLIP).read_bytes()
    population = _population(bodies, seed)
    scores = [score_body(v, bvh) for v in population]
    result = {"population": {**summarise(scores), "seed": seed, "clip": CLIP, "clip_seconds": 2.0}}
    if causes:
        result["clip_causes"] = _causes(population[:causes], scores[:causes], bvh)
    result["timing_20k_one_core"] = _timed_20k()
    result["remesh_8k"], remesh = _remesh_8k(bvh)
    FIGURES.mkdir(parents=True, exist_ok=True)
    (FIGURES / "autorig.json").write_text(json.dumps(result, indent=1) + "\n")
    if figures:
        from bench.autorig_figures import population_sheet, remesh_sheet

        population_sheet(population[:6], scores[:6], ROOT / "docs" / "autorig_population.png")
        remesh_sheet(*remesh, bvh, ROOT / "docs" / "autorig_remesh.png")
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bodies", type=int, default=20)
    parser.add_argument("--no-figures", action="store_true")
    parser.add_argument("--causes", type=int, default=5, help="bodies for the clip distance by cause (0: none)")
    args = parser.parse_args()
    print(json.dumps(run(args.bodies, figures=not args.no_figures, causes=args.causes), indent=1))


if __name__ == "__main__":
    main()
