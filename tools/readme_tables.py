"""Generate the README's settings, accuracy, performance and dataset tables (`make readme`).

The figures come from snapshots committed under `docs/figures/`: `report.json` (the default model's
training report) and `bench.json` (`make bench`'s `bench/results.json`). `--snapshot` copies the
latest local ones there first. Each table sits between `<!-- NAME:begin -->` and `<!-- NAME:end -->`
in README.md; a test checks the README holds exactly what `render` makes.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
FIGURES = ROOT / "docs" / "figures"
SOURCES = {"report.json": ROOT / "model_store" / "default" / "report.json", "bench.json": ROOT / "bench" / "results.json"}

METHODS = (("forest", "forest"), ("linear", "linear"), ("sklearn_forest", "scikit-learn forest"),
           ("refine", "forest + refine"))


def settings_table() -> str:
    sys.path.insert(0, str(ROOT))
    from service.settings import Settings

    lines = ["| variable | default | meaning |", "|---|---|---|"]
    for name, field in Settings.model_fields.items():
        if field.default_factory is not None:
            default = {"cache": "`~/.cache/semantic-bodies`", "animation_workers": "one per core"}[name]
        else:
            default = {None: "unset", "": "empty"}.get(field.default, f"`{field.default}`")
            default = "`$BODIES_DATA/clips`" if name == "clips" else default
        lines.append(f"| `BODIES_{name.upper()}` | {default} | {field.description} |")
    return "\n".join(lines)


def accuracy_table(report: dict) -> str:
    methods = [(key, label) for key, label in METHODS if key in report["methods"]]
    head = " | ".join(f"{label} mean | {label} var" for _, label in methods)
    lines = [f"| measurement | {head} | refine within 2 mm |", "|---|" + "---|---|" * len(methods) + "---|"]
    for name, refine in report["methods"]["refine"].items():
        cells = [f"{report['methods'][k][name]['mean']:.4g} | {report['methods'][k][name]['variance']:.4g}"
                 for k, _ in methods]
        lines.append(f"| {name} ({refine['unit']}) | " + " | ".join(cells) + f" | {100 * refine['within_2mm']:.1f} % |")
    latency = report.get("latency_ms", {})
    lines += ["", f"{report['test_targets']} held-out targets, model `{report['model_version']}`; latency on one core: "
              f"ONNX forest {latency.get('forest_onnx_row', float('nan')):.3f} ms per row, refinement "
              f"{latency.get('refine_body', float('nan')):.2f} ms per body (median)."]
    return "\n".join(lines)


def _latency(figure: dict) -> str:
    p90 = f", p90 {figure['p90_ms']:.2f}" if "p90_ms" in figure else ""
    return f"median {figure['median_ms']:.2f} ms{p90}, p99 {figure['p99_ms']:.2f} ms, n = {figure['n']}"


def _load_row(figure: dict) -> str:
    return f"{figure['per_s']:.0f} /s; {_latency(figure)}; {figure['errors']} errors"


def _steal_note(machine: dict) -> str:
    """The host's steal share during the body sections, when the bench recorded it."""
    steal = {k: v for k, v in machine.get("steal_share", {}).items() if k in ("in_process", "http") and v is not None}
    if not steal:
        return ""
    shares = ", ".join(f"{k} {v:.0%}" for k, v in steal.items())
    return f" CPU time taken by the virtual machine's host (steal) during the runs: {shares}."


def performance_table(bench: dict) -> str:
    rows: list[tuple[str, str]] = []
    pop = bench.get("population")
    if pop:
        rows.append((f"population of {pop['bodies']:,} bodies + PCA",
                     f"{pop['total_s']:.0f} s, peak {pop['peak_rss_gib']:.1f} GiB"))
    in_process = bench.get("in_process", {})
    for key, label in (("fresh_glb", "GLB"), ("fresh_json", "JSON")):
        if key in in_process:
            rows.append((f"fresh body in process, all the HTTP path computes ({label}), one core",
                         _latency(in_process[key])))
    http = bench.get("http", {})
    for key, label in (("httpx_post_glb_w1_c1", "GLB"), ("httpx_post_json_w1_c1", "JSON")):
        if key in http:
            rows.append((f"`POST /bodies` -> {label}, fresh bodies, httpx client, 1 worker, concurrency 1",
                         _latency(http[key])))
    if "post_json_w1_c1" in http:
        rows.append(("`POST /bodies` -> JSON, fresh bodies, socket client, 1 worker, concurrency 1",
                     _load_row(http["post_json_w1_c1"])))
    for workers in (1, 2):
        for concurrency in (1, 8):
            figure = http.get(f"post_glb_w{workers}_c{concurrency}")
            if figure:
                rows.append((f"`POST /bodies` -> GLB, fresh bodies, socket client, {workers} worker(s), "
                             f"concurrency {concurrency}", _load_row(figure)))
        if workers == 1 and "post_glb_cache_hit_w1_c1" in http:
            rows.append(("`POST /bodies` -> GLB, the same body again (cache hit), 1 worker, concurrency 1",
                         _load_row(http["post_glb_cache_hit_w1_c1"])))
        cached = http.get(f"get_glb_304_w{workers}_c8")
        if cached:
            rows.append((f"cached `GET /bodies/{{id}}.glb` (304), {workers} worker(s), concurrency 8", _load_row(cached)))
        rss = http.get(f"worker_rss_mib_w{workers}")
        if rss:
            rows.append((f"resident memory per serving process, {workers} worker(s)", ", ".join(f"{r:.0f} MiB" for r in rss)))
    batch = http.get("batch_w2")
    if batch:
        rows.append((f"`POST /bodies:batch`, {batch['clients']} clients x batches of {batch['batch']}, 2 workers",
                     f"{batch['bodies_per_s']:,.0f} bodies/s ({batch['bodies']:,} bodies, {batch['errors']} errors)"))
    motion = bench.get("motion", {})
    parse = motion.get("parse_100k_frames")
    if parse:
        rows.append((f"BVH parse, {parse['frames']:,} frames x {parse['joints']} joints", f"{parse['seconds']:.2f} s"))
    clip = motion.get("cmu_01_01")
    if clip:
        rows.append((f"retarget cmu_01_01 ({clip['source_joints']} -> {clip['target_joints']} joints), one core, "
                     "ground contact and arm penetration on (the defaults)",
                     f"{clip['retarget_native_frames_per_s']:,.0f} frames/s (every frame); "
                     f"{clip['retarget_30fps_output_frames_per_s']:,.0f} output frames/s at 30 fps"))
    job = motion.get("http_job")
    if job and "median_s" in job:
        rows.append(("whole animation job over HTTP (cmu_01_01, 30 fps, GLB)",
                     f"median {job['median_s']:.2f} s (runs: {', '.join(f'{r:.2f}' for r in job['runs_s'])} s)"))
    machine = bench.get("machine", {})
    lines = ["| figure | value |", "|---|---|"] + [f"| {k} | {v} |" for k, v in rows]
    profile = in_process.get("profile_fresh_glb")
    if profile:
        lines += ["", "Where a fresh `POST /bodies` -> GLB request's time goes (medians, ms; the last row is the "
                  "httpx figure minus the in-process one):", "", "| stage | ms |", "|---|---|"]
        lines += [f"| {stage} | {ms:.3f} |" for stage, ms in profile.items()]
    lines += ["", f"Measured on {machine.get('cpus', '?')} CPUs, Python {machine.get('python', '?')}; "
              "the load client runs on the same cores as the server." + _steal_note(machine)]
    return "\n".join(lines)


def _goal(value: float, goal: float, at_least: bool = True) -> str:
    return "met" if (value >= goal if at_least else value <= goal) else "**not met**"


def dataset_table(data: dict, machine: dict) -> str:
    """`bench.dataset`'s figures against issue 10's goals, the per-frame stages and bytes."""
    geo, ren, scale = data["geometry"], data["with_renders"], data["scaling"]
    rows = [
        ("annotated frames/s per core: joints3d + keypoints2d (4 cameras) + float16 vertices",
         f"{geo['frames_per_s_per_core']:,.0f} wall (best {geo['best_frames_per_s_per_core']:,.0f}); "
         f"{geo['cpu_frames_per_s_per_core']:,.0f} CPU time", f"2,000: {_goal(geo['cpu_frames_per_s_per_core'], 2000)}"),
        ("the same with depth + segmentation + RGB renders at 320 x 240 (llvmpipe on CPU)",
         f"{ren['frames_per_s_per_core']:,.1f} wall (best {ren['best_frames_per_s_per_core']:,.1f}); "
         f"{ren['cpu_frames_per_s_per_core']:,.1f} CPU time", f"100: {_goal(ren['cpu_frames_per_s_per_core'], 100)}"),
    ]
    for kind, label in (("local", "local processes"), ("dask", "Dask workers")):
        ratio = scale[f"{kind}_speedup_2_over_1"]
        runs = " / ".join(", ".join(f"{r:,.0f}" for r in scale[f"{kind}_{w}"]["runs"]) for w in (1, 2))
        rows.append((f"2 {label} over 1 (frames/s of 1 / 2 workers: {runs})", f"{ratio:.2f}x", f"1.8x: {_goal(ratio, 1.8)}"))
    worst = min(scale["dask_over_local_1"], scale["dask_over_local_2"])
    rows.append(("Dask over local, 1 / 2 workers (medians)",
                 f"{scale['dask_over_local_1']:.2f} / {scale['dask_over_local_2']:.2f}",
                 f"within 10 %: {_goal(worst, 0.9)}"))
    big = data["run_10k_frames_2_local_workers"]
    peak = max(max(scale[m]["peak_rss_mb_per_worker"]) for m in ("local_1", "local_2", "dask_1", "dask_2"))
    rows.append((f"peak RSS per worker: {scale['local_1']['frames']:,}-frame runs / {big['frames']:,}-frame run",
                 f"{peak:.0f} MB / {max(big['peak_rss_mb_per_worker']):.0f} MB", "bounded"))
    lines = ["| figure | value | goal |", "|---|---|---|"] + [f"| {a} | {b} | {c} |" for a, b, c in rows]
    stages = ("retarget", "skin", "project", "render", "encode", "write")
    lines += ["", "Per-frame cost by stage (ms of wall time on one core; `retarget` includes building the "
              "window's body):", "", "| spec | " + " | ".join(stages) + " |", "|---|" + "---|" * len(stages)]
    for label, figure in (("geometry", geo), ("with renders", ren)):
        lines.append(f"| {label} | " + " | ".join(f"{figure['ms_per_frame'].get(s, 0.0):.3f}" for s in stages) + " |")
    sizes = ren["bytes_per_frame"]
    lines += ["", "Bytes per frame (4 cameras): " + ", ".join(f"{k} {v:,.0f}" for k, v in sizes.items()) + "."]
    steal = machine.get("steal_share", {}).get("dataset")
    lines += ["", f"Spec: {data['spec']}; {machine.get('cpus', '?')} CPUs" +
              (f", host steal {steal:.0%} during the section." if steal is not None else ".")]
    return "\n".join(lines)


def render(readme: str, figures: Path = FIGURES) -> str:
    """The README with every generated table replaced by what the current sources make."""
    tables = {"settings": settings_table()}
    if (figures / "report.json").exists():
        tables["accuracy"] = accuracy_table(json.loads((figures / "report.json").read_text()))
    if (figures / "bench.json").exists():
        bench = json.loads((figures / "bench.json").read_text())
        tables["performance"] = performance_table(bench)
        if "dataset" in bench:
            tables["dataset"] = dataset_table(bench["dataset"], bench.get("machine", {}))
    for name, table in tables.items():
        pattern = re.compile(rf"(<!-- {name}:begin -->\n).*?(<!-- {name}:end -->)", re.S)
        if not pattern.search(readme):
            raise SystemExit(f"README.md has no <!-- {name}:begin --> ... <!-- {name}:end --> block")
        readme = pattern.sub(lambda m: m.group(1) + table + "\n" + m.group(2), readme)
    return readme


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--snapshot", action="store_true", help="copy the latest report.json and bench results first")
    args = p.parse_args()
    if args.snapshot:
        FIGURES.mkdir(parents=True, exist_ok=True)
        for name, source in SOURCES.items():
            if source.exists():
                shutil.copyfile(source, FIGURES / name)
                print(f"snapshot {source} -> {FIGURES / name}")
    README.write_text(render(README.read_text()))
    print(f"tables written to {README}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
