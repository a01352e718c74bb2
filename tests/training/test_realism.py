"""Bodies that look like people: smooth surfaces at extreme requests, survey figures computable."""

from __future__ import annotations

import numpy as np

from service.body.template import load_template
from service.training import realism

# A guard against gross lumps on the tiny test model (40 bodies: 5.6 % worst over the grid); the
# default model's grid is in its training report (the mean body is 1 % by construction).
MAX_ROUGH_SHARE = 0.08


def test_mean_body_defines_the_roughness_threshold(small_model):
    template = load_template()
    lap = realism.umbrella(template)
    mean = small_model.decode(np.zeros(small_model.k))
    stats, _, _ = realism.smoothness(small_model, template)
    share = realism.rough_share(lap, mean[None], stats["threshold"])[0]
    assert abs(share - 0.01) < 0.002


def test_extreme_requests_stay_smooth(small_model):
    """BMI 16, 25, 35, 45 x both sexes x 150 and 190 cm."""
    stats, bodies, labels = realism.smoothness(small_model, load_template())
    assert {row["sex"] for row in stats["grid"]} == {"female", "male"}
    assert len(stats["grid"]) == 2 * len(realism.SMOOTH_BMI) * len(realism.SMOOTH_HEIGHTS) == len(bodies) == len(labels)
    assert stats["max_rough_share"] < MAX_ROUGH_SHARE, stats["grid"]


def test_calibration_table_compares_with_the_survey():
    survey = realism.load_survey()
    rng = np.random.default_rng(0)
    sex = np.array(["male"] * 50 + ["female"] * 50)
    targets = np.concatenate([realism.sample_people(survey.by_sex[s], rng, 50) for s in ("male", "female")])
    names = list(survey.names)
    table = realism.calibration(targets + 0.5, names, sex, targets)
    assert table["male"]["measurements"]["height"]["reached_within_1cm"] == 1.0
    assert table["female"]["max_correlation_error"] < 0.35
    assert set(table["male"]["measurements"]) == set(survey.names)


def test_request_figures_with_the_sex_input(small_model):
    """The sexed variants answer each sex's requests with that sex's prior and report the same keys."""
    blind, sexed = (realism.conditional_realism(small_model, sexed=s) for s in (False, True))
    assert set(blind) == set(sexed) == {"male", "female"} and blind != sexed
    assert all(np.isfinite(v) and v >= 0 for row in sexed.values() for v in row.values())
    reach = realism.reachability(small_model, people=4, sexed=True)
    for row in reach.values():
        assert set(row) == {"measurements", "met", "no_warning", "within_5mm"}
        assert 0 <= row["no_warning"] <= row["met"] <= 1
