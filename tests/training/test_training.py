"""The trained model: manifest, refinement to exact measurements, solvers, plausibility, stage cache."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from service.body.model import BodyModel, RequestError
from service.body.prior import AGE_RANGE, fit_gaussians
from service.body.refine import TOLERANCE, Plausible, refine


def test_manifest_describes_the_model(small_model_dir):
    manifest = json.loads((small_model_dir / "manifest.json").read_text())
    names = [m["name"] for m in manifest["measurements"]]
    for required in ("height", "chest_girth", "waist_girth", "hip_girth", "leg_length", "shoulder_girth", "weight",
                     "arm_length", "shoulder_width", "neck_girth", "thigh_girth", "upper_arm_girth"):
        assert required in names
    assert set(manifest["input_sets"]) == {"reference6", "reference6_weight"}
    assert manifest["template_vertex_count"] == 19158
    for name, (lo, hi) in manifest["ranges"].items():
        assert lo < hi, name
    assert len(manifest["model_version"]) == 16
    for f in ("forest_reference6.onnx", "linear_reference6.onnx", "pca_components.npy", "measurements.npz"):
        assert (small_model_dir / f).exists()


def _inside(model: BodyModel, rng, names):
    """A feasible target: the measurements of a random plausible body."""
    w = rng.standard_normal(model.k) * 0.7
    values = model.measurements.evaluate(model.decode(w))
    return {n: float(values[model.names.index(n)]) for n in names}


@pytest.mark.parametrize("names", [
    ["height"],
    ["waist_girth", "hip_girth", "weight"],
    ["height", "chest_girth", "waist_girth", "hip_girth", "leg_length", "shoulder_girth", "weight"],
])
def test_refine_meets_any_subset_exactly(small_model, names):
    rng = np.random.default_rng(len(names))
    for _ in range(3):
        targets = _inside(small_model, rng, names)
        sol = small_model.solve(targets, "refine", validate=False)
        assert not sol.unmet
        for n in names:
            assert abs(sol.residuals[n]) < TOLERANCE[small_model.measurements[n].unit]
            assert sol.achieved[n] == pytest.approx(targets[n], abs=0.02)


def test_forest_and_linear_need_a_full_input_set(small_model):
    targets = _inside(small_model, np.random.default_rng(5), small_model.input_sets["reference6"])
    for solver in ("forest", "linear"):
        sol = small_model.solve(targets, solver, validate=False)
        assert abs(sol.residuals["height"]) < 5
    with pytest.raises(RequestError, match="needs all of"):
        small_model.solve({"height": 170.0}, "forest")


def test_implausible_request_gets_closest_body_and_warning(small_model):
    lo, hi = small_model.ranges["waist_girth"]
    h_lo, _ = small_model.ranges["height"]
    sol = small_model.solve({"height": h_lo, "waist_girth": hi, "hip_girth": small_model.ranges["hip_girth"][0]})
    assert sol.mahalanobis <= small_model.manifest["plausible_radius"] + 1e-6
    assert sol.unmet, "an impossible combination must be reported"


def test_out_of_range_and_unknown_are_rejected(small_model):
    lo, hi = small_model.ranges["height"]
    with pytest.raises(RequestError) as exc:
        small_model.solve({"height": hi + 50, "wingspan": 3.0})
    fields = {e["field"]: e for e in exc.value.errors}
    assert fields["measurements.height"]["max"] == hi and fields["measurements.height"]["unit"] == "cm"
    assert "height" in fields["measurements.wingspan"]["allowed"]


def test_mean_request_gives_mean_body(small_model):
    sol = small_model.solve({})
    assert sol.mahalanobis == 0.0


def test_serving_path_imports_no_trainer(small_model_dir):
    code = ("import sys; from service.body.model import BodyModel; "
            f"m = BodyModel.load({str(small_model_dir)!r}); m.solve({{'height': 170.0}}); "
            "m.regress('forest', {n: 0.0 for n in m.input_sets['reference6']}); "
            "bad = [k for k in sys.modules if k.startswith(('sklearn', 'service.training'))]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.slow
def test_stages_are_cached(small_model_dir, tmp_path):
    from service.training.train import TrainConfig, train

    cfg = TrainConfig(population=12, samples=300, test_targets=0, trees=2, depth=4, min_leaf=30, report=False)
    out = tmp_path / "again"
    first = train(out, cfg)
    second = train(out, cfg)
    assert first["model_version"] == second["model_version"]
    timings = json.loads((out / "timings.json").read_text())
    assert timings["samples"] < 1.0 and timings["forest"] < 1.0


@pytest.mark.slow
def test_train_on_a_scan_folder(small_model, tmp_path):
    """`bodies train --scans DIR`: registered meshes (here, bodies of the small model, in mm) train a model."""
    import trimesh

    from service.body.template import load_template
    from service.training.train import TrainConfig, train

    scans = tmp_path / "scans"
    scans.mkdir()
    rng = np.random.default_rng(7)
    for i in range(6):
        body = small_model.decode(rng.standard_normal(small_model.k))
        trimesh.Trimesh(body * 1000.0, load_template().triangles, process=False).export(scans / f"s{i}.ply")
    cfg = TrainConfig(scans=str(scans), samples=300, test_targets=0, trees=2, depth=4, min_leaf=30, report=False)
    manifest = train(tmp_path / "mine", cfg)
    assert manifest["components"] == 5 and manifest["template_vertex_count"] == 19158
    model = BodyModel.load(tmp_path / "mine")
    sol = model.solve({"height": float(np.mean(model.ranges["height"]))}, validate=False)
    assert not sol.unmet


@pytest.mark.slow
def test_report_compares_methods_with_the_sklearn_baseline(tmp_path):
    """The training report evaluates forest, linear, refinement and scikit-learn's constant-leaf
    forest on the same held-out targets; refinement meets its inputs, the baseline cannot."""
    from service.training.train import TrainConfig, train

    cfg = TrainConfig(population=16, samples=400, test_targets=12, trees=2, depth=4, min_leaf=30, report=True)
    out = tmp_path / "reported"
    train(out, cfg)
    report = json.loads((out / "report.json").read_text())
    assert set(report["methods"]) == {"forest", "linear", "refine", "sklearn_forest"}
    for method in report["methods"].values():
        assert all(np.isfinite(s["mean"]) and np.isfinite(s["variance"]) for s in method.values())
    assert report["methods"]["refine"]["height"]["within_2mm"] == 1.0
    assert report["methods"]["sklearn_forest"]["height"]["within_2mm"] < 1.0
    assert "sklearn_forest" in (out / "report.md").read_text()
    assert (out / "figures" / "error_distributions.png").stat().st_size > 0
    for key in ("conditional_realism", "partial_rmse", "reachability"):  # sex-blind and with the sex input
        assert set(report[f"{key}_sex"]) == set(report[key])
    assert "height + weight + sex request" in (out / "report.md").read_text()


def test_ranges_admit_every_surveyed_adult(small_model):
    """Every value between the survey's minimum and maximum (either sex) is valid on every survey
    measurement; beyond it, a 422 names the range."""
    from service.training.survey import load_survey

    survey = load_survey()
    for j, name in enumerate(survey.names):
        lo = min(s.minimum[j] for s in survey.by_sex.values())
        hi = max(s.maximum[j] for s in survey.by_sex.values())
        r_lo, r_hi = small_model.ranges[name]
        assert r_lo <= lo + 1e-6 and r_hi >= hi - 1e-6, name
        small_model.validate({name: float(lo)})
        small_model.validate({name: float(hi)})
    with pytest.raises(RequestError) as err:
        small_model.validate({"height": 260.0})
    assert err.value.errors[0]["max"] == small_model.ranges["height"][1]


def test_requests_without_sex_or_age_keep_the_pooled_prior(small_model):
    prior = small_model.prior()
    assert prior.name == "pooled" and np.array_equal(prior.mean, np.zeros(small_model.k))
    assert np.array_equal(prior.chol, np.eye(small_model.k))


@pytest.mark.parametrize("sex", ["female", "male"])
def test_sex_and_age_condition_the_body(small_model, sex):
    """Per-sex prior (conditioned on age): the targets are met, and the unspecified measurements
    follow the sex (and age) instead of the pooled population."""
    targets = {"height": 170.0, "weight": 70.0}
    pooled = small_model.solve(targets)
    for age in (None, 25.0, 80.0):
        sol = small_model.solve(targets, sex=sex, age=age)
        assert sol.prior == sex and not sol.unmet and not sol.warnings
        assert sol.mahalanobis == pytest.approx(small_model.prior(sex, age).mahalanobis(sol.weights))
        assert sol.achieved["hip_girth"] != pytest.approx(pooled.achieved["hip_girth"], abs=1e-3)
    young, old = (small_model.prior(sex, a) for a in (20.0, 85.0))
    assert not np.allclose(young.mean, old.mean)
    full = {n: small_model.mean_values()[n] for n in small_model.input_sets["reference6_weight"]}
    for solver in ("forest", "linear", "refine"):
        assert small_model.solve(full, solver, sex=sex, age=40.0).prior == sex
    assert small_model.solve({}, sex=sex).weights == pytest.approx(small_model.prior(sex).mean)


def test_sex_and_age_are_validated(small_model):
    with pytest.raises(RequestError) as exc:
        small_model.solve({"height": 170.0}, sex="other", age=10.0)
    fields = {e["field"]: e for e in exc.value.errors}
    assert fields["sex"]["allowed"] == ["female", "male"]
    assert (fields["age"]["min"], fields["age"]["max"], fields["age"]["unit"]) == (18.0, 90.0, "years")


def test_age_range_is_the_populations():
    from service.training.population import AGE_YEARS

    assert AGE_RANGE == AGE_YEARS


def test_far_out_bodies_are_flagged(small_model):
    """A met body beyond the far radius gets one warning naming the prior; an unmet one names what
    moved, by how much and under which prior."""
    targets = {"height": 170.0, "weight": 70.0}
    plausible = small_model.plausible("female", 30.0)
    start = small_model.prior("female", 30.0).mean
    near = refine(small_model.reduced, targets, start, plausible)
    far = refine(small_model.reduced, targets, start, Plausible(plausible.prior, plausible.radius, 0.0))
    assert not near.warnings and np.array_equal(near.weights, far.weights)
    assert len(far.warnings) == 1 and "far from the population" in far.warnings[0] and "female prior" in far.warnings[0]
    tight = refine(small_model.reduced, {"height": 195.0, "weight": 45.0}, start, Plausible(plausible.prior, 1.0, 0.5))
    assert tight.unmet and tight.mahalanobis == pytest.approx(1.0)
    assert [w.split()[0] for w in tight.warnings] == list(tight.unmet)
    assert all("to stay a plausible body" in w and "female prior" in w for w in tight.warnings)


def test_gaussians_of_a_tiny_population_are_positive_definite():
    rng = np.random.default_rng(0)
    weights, sex, age = rng.standard_normal((9, 6)), np.array(["female"] * 4 + ["male"] * 5), rng.uniform(18, 90, 9)
    gaussians = fit_gaussians(weights, sex, age)
    assert set(gaussians) == {"pooled", "female", "male"}
    for name, g in gaussians.items():
        assert np.all(np.linalg.eigvalsh(g.cov) > 0)
        assert g.prior(name, 50.0).chol.shape == (6, 6)
