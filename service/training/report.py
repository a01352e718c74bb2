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
    for girth in range(100, 141, 10):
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
    lines += ["", "## Timings (s)", ""] + [f"- {k}: {v:.2f}" for k, v in report["timings_s"].items()]
    lines += ["", "## Latency (ms, median)", ""] + [f"- {k}: {v:.4f}" for k, v in report["latency_ms"].items()]
    lines += ["", "![errors](figures/error_distributions.png)", "", "![sweep](figures/shoulder_sweep.png)", "",
              "![bodies](figures/generated_bodies.png)", ""]
    return "\n".join(lines)


def write_report(out: Path, m_test: np.ndarray, timings: dict[str, float],
                 baselines: dict[str, np.ndarray] | None = None) -> dict:
    """Evaluate the model in `out` on held-out measurements [n, M]; `baselines` are other methods'
    predicted PCA weights [n, K] for the same targets (from the forest's inputs), compared alongside."""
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
    (out / "report.json").write_text(json.dumps(report, indent=2))
    (out / "report.md").write_text(_markdown(report))
    return report
