"""Refinement of one body (the served path: `_iterate_one`) takes the batched loop's steps."""

from __future__ import annotations

import numpy as np
import pytest

from service.body.refine import refine, refine_batch

REQUESTS = [{"height": 181.0, "weight": 77.0}, {"height": 158.0, "weight": 95.0},
            {"height": 172.0, "chest_girth": 101.0, "waist_girth": 84.0}, {"height": 199.0, "weight": 45.0}]


@pytest.mark.parametrize("targets", REQUESTS)
@pytest.mark.parametrize("condition", [(None, None), ("female", 34.0)])
def test_one_body_matches_the_batch(small_model, targets, condition):
    sex, age = condition
    start = small_model.conditional_start(targets, sex, age)
    plausible = small_model.plausible(sex, age)
    mean = small_model._prior_means(sex, [age])
    one = refine_batch(small_model.reduced, [targets], start[None], plausible, mean)[0]
    pair = refine_batch(small_model.reduced, [targets, targets], np.stack([start, start]), plausible,
                        np.concatenate([mean, mean]))[0]
    assert one.iterations == pair.iterations and one.unmet.keys() == pair.unmet.keys()
    np.testing.assert_allclose(one.weights, pair.weights, rtol=0, atol=1e-10)
    assert max(abs(one.achieved[n] - pair.achieved[n]) for n in one.achieved) < 1e-9
    assert one.warnings == pair.warnings


def test_one_body_meets_its_targets(small_model):
    targets = REQUESTS[0]
    sol = refine(small_model.reduced, targets, small_model.conditional_start(targets), small_model.plausible())
    assert not sol.unmet and 0 < sol.iterations < 12
    assert all(abs(sol.achieved[n] - v) < 1e-3 for n, v in targets.items())
