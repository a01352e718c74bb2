"""The evaluation report: the reference's Tables 1-2 and Figures 4 and 6, on held-out targets."""

from __future__ import annotations

import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from service.body.model import BodyModel  # noqa: E402
from service.body.refine import TOLERANCE  # noqa: E402
from service.body.template import load_template  # noqa: E402
from service.training.preview import contact_sheet  # noqa: E402
from service.training.input_sets import FOREST_SET, INPUT_SETS, REFERENCE_SIX, REFINE_SET  # noqa: E402
from service.training import realism  # noqa: E402

# The nearest open peer (Anny: MakeHuman data, sliders fitted to height and weight, measured with
# our tape) on ANSUR II people, from issue 9: RMSE (bias) in cm.
PEER_RMSE = {"hip_girth": (6.8, 6.1), "shoulder_girth": (4.8, 2.9), "chest_girth": (3.9, -0.1),
             "waist_girth_navel": (5.7, 0.1)}
MEASURE_CHUNK = 200


def _errors(model: BodyModel, targets: np.ndarray, solver: str, inputs: list[str]) -> np.ndarray:
    """Measured-minus-requested [n, M] for every measurement (non-inputs: minus the held-out truth)."""
    names = model.names
    out = np.zeros((len(targets), len(names)))
    for i, row in enumerate(targets):
        sol = model.solve({n: float(row[names.index(n)]) for n in inputs}, solver, validate=False)
        out[i] = np.array([sol.achieved[n] for n in names]) - row
    return out


def _baseline_errors(model: BodyModel, targets: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Measured-minus-requested [n, M] of the bodies a baseline predicted as PCA weights [n, K]."""
    return model.measurements.evaluate(model.decode(weights)) - targets


def _stats(model: BodyModel, err: np.ndarray) -> dict:
    out = {}
    for j, name in enumerate(model.names):
        unit = model.measurements[name].unit
        e = err[:, j]
        out[name] = {"unit": unit, "mean": float(e.mean()), "variance": float(e.var()),
                     "within_2mm": float(np.mean(np.abs(e) <= TOLERANCE[unit]))}
    return out


def _latency(model: BodyModel, targets: np.ndarray, runs: int = 200) -> dict[str, float]:
    """Medians on one core (one BLAS thread), as each server worker runs."""
    with threadpool_limits(1):
        return _timed(model, targets, runs)


def _timed(model: BodyModel, targets: np.ndarray, runs: int) -> dict[str, float]:
    names = model.names
    cols = [names.index(n) for n in INPUT_SETS[FOREST_SET]]
    reg = model._regressors[f"forest:{FOREST_SET}"]
    t_forest = []
    for row in targets[:runs]:
        x = row[cols][None]
        s = time.perf_counter()
        reg.predict(x)
        t_forest.append(time.perf_counter() - s)
    t_refine = []
    for row in targets[:runs]:
        req = {n: float(row[names.index(n)]) for n in INPUT_SETS[REFINE_SET]}
        s = time.perf_counter()
        model.solve(req, "refine", validate=False)
        t_refine.append(time.perf_counter() - s)
    return {"forest_onnx_row": float(np.median(t_forest) * 1e3), "refine_body": float(np.median(t_refine) * 1e3)}


def _figures(out: Path, model: BodyModel, errs: dict[str, np.ndarray], targets: np.ndarray) -> None:
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    fig, axes = plt.subplots(1, len(REFERENCE_SIX), figsize=(18, 3))
    for ax, name in zip(axes, REFERENCE_SIX):
        j = model.names.index(name)
        for method, e in errs.items():
            ax.hist(e[:, j], bins=50, alpha=0.5, label=method)
        ax.set_title(f"{name} error (cm)")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(fig_dir / "error_distributions.png", dpi=80)
    plt.close(fig)
    template = load_template()
    base = {n: v for n, v in model.mean_values().items() if n in REFERENCE_SIX}
    sweep, labels = [], []
    lo, hi = model.ranges["shoulder_girth"]
    for girth in np.linspace(lo, hi, 7)[1:-1].round():
        sol = model.solve({**base, "shoulder_girth": float(girth)}, "refine")
        sweep.append(model.decode(sol.weights)[: template.body_vertex_count])
        labels.append(f"requested {girth} / measured {sol.achieved['shoulder_girth']:.1f} cm")
    contact_sheet(np.stack(sweep), template.triangles, labels, fig_dir / "shoulder_sweep.png", columns=5)
    bodies, labels = [], []
    for row in targets[:12]:
        req = {n: float(row[model.names.index(n)]) for n in INPUT_SETS[REFINE_SET]}
        sol = model.solve(req, "refine", validate=False)
        bodies.append(model.decode(sol.weights)[: template.body_vertex_count])
        labels.append(f"h{req['height']:.0f} c{req['chest_girth']:.0f} w{req['waist_girth']:.0f} "
                      f"hip{req['hip_girth']:.0f} {req['weight']:.0f}kg")
    contact_sheet(np.stack(bodies), template.triangles, labels, fig_dir / "generated_bodies.png")


def _markdown(report: dict) -> str:
    lines = [f"# Model report `{report['model_version']}`", "",
             f"{report['test_targets']} held-out feasible targets (measurements of fresh random bodies).",
             f"Forest, linear and the scikit-learn baseline (constant leaves) use the inputs {INPUT_SETS[FOREST_SET]}; "
             f"refinement meets {INPUT_SETS[REFINE_SET]}.", "",
             "| measurement | unit | " + " | ".join(f"{m} mean | {m} var | {m} within 2 mm" for m in report["methods"]) + " |",
             "|---|---|" + "---|---|---|" * len(report["methods"])]
    for name in report["methods"]["forest"]:
        cells = []
        for m in report["methods"].values():
            s = m[name]
            cells.append(f"{s['mean']:.4g} | {s['variance']:.4g} | {100 * s['within_2mm']:.1f} %")
        lines.append(f"| {name} | {report['methods']['forest'][name]['unit']} | " + " | ".join(cells) + " |")
    lines += _survey_markdown(report)
    lines += ["", "## Timings (s)", ""] + [f"- {k}: {v:.2f}" for k, v in report["timings_s"].items()]
    lines += ["", "## Latency (ms, median)", ""] + [f"- {k}: {v:.4f}" for k, v in report["latency_ms"].items()]
    lines += ["", "![errors](figures/error_distributions.png)", "", "![sweep](figures/shoulder_sweep.png)", "",
              "![bodies](figures/generated_bodies.png)", ""]
    return "\n".join(lines)


def _survey_markdown(report: dict) -> list[str]:
    """The ANSUR II sections: calibration, conditional realism, partial requests, reach, smoothness."""
    lines: list[str] = []
    for sex, cal in report.get("calibration", {}).items():
        lines += ["", f"## Calibration: {sex} ({cal['count']} bodies vs ANSUR II)", "",
                  f"Largest correlation error {cal['max_correlation_error']:.3f} "
                  f"({' / '.join(cal['max_correlation_pair'])}); all survey targets reached within 1 cm "
                  f"(1 kg) by {100 * cal['all_reached_within_1cm']:.1f} % of bodies.", "",
                  "| measurement | mean | survey | SD | survey | SD ratio | p1 | survey | p50 | survey | p99 | survey "
                  "| reached within 1 cm |", "|---|" + "---|" * 12]
        for name, row in cal["measurements"].items():
            p, q = row["population"], row["survey"]
            lines.append(f"| {name} | {p['mean']:.1f} | {q['mean']:.1f} | {p['sd']:.2f} | {q['sd']:.2f} | "
                         f"{p['sd'] / q['sd']:.2f} | {p['p1']:.1f} | {q['p1']:.1f} | {p['p50']:.1f} | {q['p50']:.1f} | "
                         f"{p['p99']:.1f} | {q['p99']:.1f} | {100 * row['reached_within_1cm']:.1f} % |")
    for key, given in (("conditional_realism", "height + weight request"),
                       ("conditional_realism_sex", "height + weight + sex request")):
        if key not in report:
            continue
        lines += ["", f"## Conditional realism ({given})", "",
                  "Largest |girth - E[girth | height, weight, sex]| over a 3 x 3 grid inside the survey (cm).", "",
                  "| sex | " + " | ".join(realism.GIRTHS) + " |", "|---|" + "---|" * len(realism.GIRTHS)]
        for sex, row in report[key].items():
            lines.append(f"| {sex} | " + " | ".join(f"{row[g]:.2f}" for g in realism.GIRTHS) + " |")
    for key, given in (("partial_rmse", "height + weight"), ("partial_rmse_sex", "height + weight + sex")):
        if key not in report:
            continue
        lines += ["", f"## Girths from {given}, people drawn from ANSUR II: RMSE (bias), cm", "",
                  "| girth | male | female | both | survey linear predictor m / f | Anny (peer) |", "|---|---|---|---|---|---|"]
        pr = report[key]
        for g in realism.GIRTHS:
            cells = [f"{pr[s][g]['rmse']:.2f} ({pr[s][g]['bias']:+.2f})" for s in ("male", "female", "both")]
            lines.append(f"| {g} | " + " | ".join(cells) + f" | {pr['male'][g]['survey_linear_rmse']:.2f} / "
                         f"{pr['female'][g]['survey_linear_rmse']:.2f} | {PEER_RMSE[g][0]} ({PEER_RMSE[g][1]:+}) |")
    for key, given in (("reachability", "sex-blind"), ("reachability_sex", "with the sex")):
        if key not in report:
            continue
        lines += ["", f"## Reachability (survey-drawn vectors, refine, {given})", ""]
        for label, row in report[key].items():
            lines.append(f"- {label} ({len(row['measurements'])} measurements): met {100 * row['met']:.1f} %, "
                         f"no warning {100 * row['no_warning']:.1f} %, all within 5 mm {100 * row['within_5mm']:.1f} %")
    if "smoothness" in report:
        sm = report["smoothness"]
        lines += ["", "## Smoothness of extreme requests", "",
                  f"Share of vertices whose umbrella Laplacian (per metre of stature) exceeds the mean body's 99th "
                  f"percentile ({sm['threshold']:.5f}); the mean body has 1 %. `*`: a request refine could not meet.", "",
                  "| sex | height | BMI | rough share | unmet |", "|---|---|---|---|---|"]
        for row in sm["grid"]:
            lines.append(f"| {row.get('sex') or 'either'} | {row['height']:.0f} | {row['bmi']:.0f} | "
                         f"{100 * row['rough_share']:.2f} % | {', '.join(row['unmet']) or '-'} |")
        lines += ["", "![extremes](figures/extreme_requests.png)"]
    return lines


def _survey_figures(out: Path, model: BodyModel, population: dict | None) -> dict:
    """The report's ANSUR II sections (calibration only for a sampled population, not scans)."""
    template = load_template()
    smooth, bodies, labels = realism.smoothness(model, template)
    contact_sheet(bodies, template.triangles, labels, out / "figures" / "extreme_requests.png",
                  columns=len(realism.SMOOTH_BMI))
    report = {"conditional_realism": realism.conditional_realism(model), "partial_rmse": realism.partial_rmse(model),
              "reachability": realism.reachability(model), "smoothness": smooth}
    if model.conditions:
        report.update({"conditional_realism_sex": realism.conditional_realism(model, sexed=True),
                       "partial_rmse_sex": realism.partial_rmse(model, sexed=True),
                       "reachability_sex": realism.reachability(model, sexed=True)})
    if population is not None and "targets" in population:
        vertices = population["vertices"]
        values = np.concatenate([model.measurements.evaluate(vertices[lo : lo + MEASURE_CHUNK].astype(np.float64))
                                 for lo in range(0, len(vertices), MEASURE_CHUNK)])
        report["calibration"] = realism.calibration(values, model.names, population["sex"], population["targets"])
    return report


def write_report(out: Path, m_test: np.ndarray, timings: dict[str, float],
                 baselines: dict[str, np.ndarray] | None = None, population: dict | None = None) -> dict:
    """Evaluate the model in `out` on held-out measurements [n, M]; `baselines` are other methods'
    predicted PCA weights [n, K] for the same targets (from the forest's inputs), compared alongside;
    `population` (vertices, sex, targets) adds the calibration table."""
    model = BodyModel.load(out)
    errs = {
        "forest": _errors(model, m_test, "forest", INPUT_SETS[FOREST_SET]),
        "linear": _errors(model, m_test, "linear", INPUT_SETS[FOREST_SET]),
        "refine": _errors(model, m_test, "refine", INPUT_SETS[REFINE_SET]),
        **{name: _baseline_errors(model, m_test, w) for name, w in (baselines or {}).items()},
    }
    report = {
        "model_version": model.version,
        "test_targets": int(len(m_test)),
        "methods": {k: _stats(model, e) for k, e in errs.items()},
        "timings_s": dict(timings),
        "latency_ms": _latency(model, m_test),
    }
    _figures(out, model, errs, m_test)
    report.update(_survey_figures(out, model, population))
    (out / "report.json").write_text(json.dumps(report, indent=2))
    (out / "report.md").write_text(_markdown(report))
    return report
