"""ANSUR II statistics in the package: marginals, copula draws, widening, conditional predictor."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import norm

from service.training.survey import NO_WIDENING, SURVEY_FILE, Widening, load_survey, sample_people


def test_packaged_data_cites_its_source_and_uses_our_names():
    raw = json.loads(SURVEY_FILE.read_text())
    assert "NATICK/TR-15/007" in raw["citation"] and "Gordon" in raw["citation"]
    survey = load_survey()
    assert "waist_girth_navel" in survey.names and "waist_girth" not in survey.names
    assert "omphalion" in survey.definitions["waist_girth_navel"].lower()
    for stats in survey.by_sex.values():
        assert np.all(np.linalg.eigvalsh(stats.corr) > 0)
        np.testing.assert_allclose(np.diag(stats.corr), 1.0)


@pytest.mark.parametrize("sex", ["male", "female"])
def test_marginals_meet_the_percentiles(sex):
    stats = load_survey().by_sex[sex]
    z = norm.ppf(stats.percentile_levels / 100)[:, None] * np.ones(len(stats.names))
    assert np.abs(stats.quantile(z) - stats.percentiles).max() < 1.0  # cm / kg
    grid = np.linspace(-6, 6, 241)[:, None] * np.ones(len(stats.names))
    assert np.all(np.diff(stats.quantile(grid), axis=0) > 0)  # monotone, tails included


@pytest.mark.parametrize("sex", ["male", "female"])
def test_copula_draws_follow_the_survey(sex):
    stats = load_survey().by_sex[sex]
    people = sample_people(stats, np.random.default_rng(0), 20000, NO_WIDENING)
    assert np.abs(people.mean(axis=0) - stats.mean).max() < 0.3
    assert np.abs(people.std(axis=0) / stats.sd - 1).max() < 0.08
    assert np.abs(np.corrcoef(people.T) - stats.corr).max() < 0.03


@pytest.mark.parametrize("sex", ["male", "female"])
def test_a_population_sized_draw_keeps_the_survey_correlations(sex):
    """Moment-matched normal scores: 500 independent draws would miss some of the 55 correlations
    by 0.08-0.13 by chance alone."""
    stats = load_survey().by_sex[sex]
    for seed in range(3):
        people = sample_people(stats, np.random.default_rng(seed), 500)
        assert np.abs(np.corrcoef(people.T) - stats.corr).max() < 0.07
        plain = sample_people(stats, np.random.default_rng(seed), 500, NO_WIDENING)
        assert np.abs(np.corrcoef(plain.T) - stats.corr).max() < 0.03


def test_widening_reaches_the_general_adult_bmi_range():
    stats = load_survey().by_sex["female"]
    wide = Widening()
    people = sample_people(stats, np.random.default_rng(1), 20000, wide)
    h, w = stats.index(["height", "weight"])
    bmi = people[:, w] / (people[:, h] / 100) ** 2
    assert bmi.min() >= wide.bmi[0] and bmi.max() <= wide.bmi[1]
    assert bmi.min() < 17 and bmi.max() > 45
    assert np.abs(people.std(axis=0) / stats.sd - 1).max() < 0.15  # the SD stays within the figure


def test_conditional_predictor_matches_the_issue_figures():
    """The survey's per-sex linear predictor from height and weight: hip 2.7, shoulder 3.2 cm."""
    survey = load_survey()
    male = survey.by_sex["male"]
    sd = male.conditional_sd(["height", "weight"])
    assert sd["hip_girth"] == pytest.approx(2.7, abs=0.15) and sd["shoulder_girth"] == pytest.approx(3.2, abs=0.15)
    at_mean = male.conditional_mean({"height": float(male.mean[0]), "weight": float(male.mean[1])})
    for name, value in at_mean.items():
        assert value == pytest.approx(male.mean[male.names.index(name)])
