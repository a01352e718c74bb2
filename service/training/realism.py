"""How much a trained model's bodies look like real people: figures against the ANSUR II survey.

- `calibration`: the population's measurements per sex next to the survey's (mean, SD,
  percentiles), the largest correlation error, and the share of targets the sliders reached.
- `conditional_realism`: girths of a height + weight request against the survey's per-sex
  conditional mean E[girth | height, weight] on a grid inside the survey.
- `partial_rmse`: girths predicted from height + weight for people drawn from the survey (the
  figure the issue compares with the Anny peer).
- `reachability`: the share of survey-drawn vectors refine meets with no warning.
- `smoothness`: the share of a body's vertices whose umbrella Laplacian exceeds the mean body's
  99th percentile (lumps and dents raise it), on a grid of extreme requests.

Each request-based figure is computed twice: sex-blind (height + weight only: the per-sex figures
compare that one answer with each sex's survey statistics) and with the request's `sex` (`sexed`).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix, diags

from service.body.model import BodyModel
from service.body.template import Template
from service.training.survey import NO_WIDENING, SEXES, load_survey, sample_people

GIRTHS = ("chest_girth", "waist_girth_navel", "hip_girth", "shoulder_girth")
REACH_SEVEN = ("height", "chest_girth", "waist_girth_navel", "hip_girth", "leg_length", "shoulder_girth", "weight")
REPORT_PERCENTILES = (1.0, 50.0, 99.0)
SMOOTH_BMI = (16.0, 25.0, 35.0, 45.0)
SMOOTH_HEIGHTS = (150.0, 190.0)
REACHED_CM = 1.0


def calibration(values: np.ndarray, names: list[str], sex: np.ndarray, targets: np.ndarray) -> dict:
    """Per sex: population vs survey per measurement, max |correlation error|, reached share.

    `values` [N, M] are the population measured with the model's tape (`names`); `targets` [N, S]
    the survey vectors the bodies were solved for (survey order)."""
    survey = load_survey()
    cols = [names.index(n) for n in survey.names]
    out = {}
    for s in SEXES:
        sel = sex == s
        if sel.sum() < 3:
            continue
        stats, v = survey.by_sex[s], values[sel][:, cols]
        rows = {}
        for j, name in enumerate(survey.names):
            rows[name] = {
                "population": {"mean": float(v[:, j].mean()), "sd": float(v[:, j].std()),
                               **{f"p{p:g}": float(np.percentile(v[:, j], p)) for p in REPORT_PERCENTILES}},
                "survey": {"mean": float(stats.mean[j]), "sd": float(stats.sd[j]),
                           **{f"p{p:g}": float(stats.percentiles[list(stats.percentile_levels).index(p), j])
                              for p in REPORT_PERCENTILES}},
                "reached_within_1cm": float(np.mean(np.abs(v[:, j] - targets[sel][:, j]) <= REACHED_CM)),
            }
        corr_err = np.abs(np.corrcoef(v.T) - stats.corr)
        worst = np.unravel_index(np.argmax(corr_err), corr_err.shape)
        out[s] = {"count": int(sel.sum()), "measurements": rows,
                  "max_correlation_error": float(corr_err.max()),
                  "max_correlation_pair": [survey.names[worst[0]], survey.names[worst[1]]],
                  "all_reached_within_1cm": float(np.mean(np.all(np.abs(v - targets[sel]) <= REACHED_CM, axis=1)))}
    return out


def conditional_realism(model: BodyModel, sexed: bool = False) -> dict:
    """Per sex, on a 3 x 3 grid (stature mean +-1 SD; mass at its conditional mean +-1 conditional
    SD): the largest |girth - E[girth | height, weight, sex]| over the grid, per girth (cm); with
    `sexed`, the requests give the sex."""
    out = {}
    for s in SEXES:
        stats = load_survey().by_sex[s]
        h, w = stats.index(["height", "weight"])
        worst = {g: 0.0 for g in GIRTHS}
        for dz in (-1, 0, 1):
            height = stats.mean[h] + dz * stats.sd[h]
            mass_mean = stats.conditional_mean({"height": height})["weight"]
            mass_sd = stats.conditional_sd(["height"])["weight"]
            for dm in (-1, 0, 1):
                given = {"height": float(height), "weight": float(mass_mean + dm * mass_sd)}
                expected = stats.conditional_mean(given)
                achieved = model.solve(given, "refine", validate=False, sex=s if sexed else None).achieved
                for g in GIRTHS:
                    worst[g] = max(worst[g], abs(achieved[g] - expected[g]))
        out[s] = worst
    return out


def partial_rmse(model: BodyModel, people: int = 300, seed: int = 7, sexed: bool = False) -> dict:
    """RMSE (and bias) of each girth predicted from height + weight (+ sex with `sexed`), per sex
    and pooled, for people drawn from the survey (not widened), next to the survey's own linear
    predictor's RMSE."""
    rng = np.random.default_rng(seed)
    survey = load_survey()
    errors: dict[str, list] = {}
    out = {}
    for s in SEXES:
        stats = survey.by_sex[s]
        drawn = sample_people(stats, rng, people, NO_WIDENING)
        err = np.zeros((people, len(GIRTHS)))
        for i, row in enumerate(drawn):
            given = {"height": float(row[stats.index(["height"])[0]]), "weight": float(row[stats.index(["weight"])[0]])}
            achieved = model.solve(given, "refine", validate=False, sex=s if sexed else None).achieved
            err[i] = [achieved[g] - row[stats.index([g])[0]] for g in GIRTHS]
        errors[s] = err
        predictor = stats.conditional_sd(["height", "weight"])
        out[s] = {g: {"rmse": float(np.sqrt(np.mean(err[:, k] ** 2))), "bias": float(err[:, k].mean()),
                      "survey_linear_rmse": predictor[g]} for k, g in enumerate(GIRTHS)}
    pooled = np.concatenate(list(errors.values()))
    out["both"] = {g: {"rmse": float(np.sqrt(np.mean(pooled[:, k] ** 2))), "bias": float(pooled[:, k].mean())}
                   for k, g in enumerate(GIRTHS)}
    return out


def reachability(model: BodyModel, people: int = 200, seed: int = 11, sexed: bool = False) -> dict:
    """Shares of survey-drawn vectors refine meets (every target within tolerance), meets with no
    warning at all (not even "far out"), and meets within 5 mm: the seven (six reference, the
    survey's waist at the navel, + weight) and all the survey's measurements; with `sexed`, the
    requests give the sex they were drawn for."""
    rng = np.random.default_rng(seed)
    survey = load_survey()
    out = {}
    for label, names in (("seven", REACH_SEVEN), ("all_survey", survey.names)):
        met, quiet, within_5mm = 0, 0, 0
        for s in SEXES:
            stats = survey.by_sex[s]
            for row in sample_people(stats, rng, people // 2, NO_WIDENING):
                request = {n: float(row[stats.index([n])[0]]) for n in names}
                sol = model.solve(request, "refine", validate=False, sex=s if sexed else None)
                met += not sol.unmet
                quiet += not sol.warnings
                within_5mm += all(abs(r) <= 0.5 for r in sol.residuals.values())  # 5 mm (0.5 kg)
        out[label] = {"measurements": list(names), "met": met / people, "no_warning": quiet / people,
                      "within_5mm": within_5mm / people}
    return out


def umbrella(template: Template) -> csr_matrix:
    """The umbrella Laplacian of the body mesh: each vertex minus the mean of its edge neighbours."""
    q = template.quads
    e = np.concatenate([q[:, [0, 1]], q[:, [1, 2]], q[:, [2, 3]], q[:, [3, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    n = template.body_vertex_count
    adj = coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)).tocsr()
    degree = np.asarray(adj.sum(axis=1)).ravel()
    return (diags(np.ones(n)) - diags(1.0 / np.maximum(degree, 1)) @ adj).tocsr()


def rough_share(laplacian: csr_matrix, bodies: np.ndarray, threshold: float) -> np.ndarray:
    """[N] share of vertices whose Laplacian (scaled to the body's stature) exceeds `threshold`."""
    out = np.zeros(len(bodies))
    for i, body in enumerate(bodies):
        b = body[: laplacian.shape[0]]
        magnitude = np.linalg.norm(laplacian @ b, axis=1) / np.ptp(b[:, 1])
        out[i] = np.mean(magnitude > threshold)
    return out


def smoothness(model: BodyModel, template: Template) -> tuple[dict, np.ndarray, list[str]]:
    """Rough-vertex shares over the sex x height x BMI grid (sex only when the model takes it; the
    mean body's share is 1 % by construction); also returns the grid's bodies [G, V, 3] and labels
    for the contact sheet."""
    lap = umbrella(template)
    mean = model.decode(np.zeros(model.k))[: template.body_vertex_count]
    threshold = float(np.percentile(np.linalg.norm(lap @ mean, axis=1) / np.ptp(mean[:, 1]), 99))
    sexes = tuple(model.conditions.get("sex", ())) or (None,)
    bodies, labels, rows = [], [], []
    for sex in sexes:
        for height in SMOOTH_HEIGHTS:
            for bmi in SMOOTH_BMI:
                request = {"height": height, "weight": round(bmi * (height / 100) ** 2, 1)}
                sol = model.solve(request, "refine", validate=False, sex=sex)
                bodies.append(model.decode(sol.weights)[: template.body_vertex_count])
                labels.append(f"{sex or 'either'} {height:.0f} cm {request['weight']:.0f} kg (BMI {bmi:.0f})"
                              f"{' *' if sol.unmet else ''}")
                rows.append({"sex": sex, "height": height, "bmi": bmi, "unmet": sorted(sol.unmet)})
    shares = rough_share(lap, np.stack(bodies), threshold)
    for row, share in zip(rows, shares):
        row["rough_share"] = float(share)
    return {"threshold": threshold, "grid": rows, "max_rough_share": float(shares.max())}, np.stack(bodies), labels
