"""The weight-space measurements (`ReducedMeasurements`, refinement's hot path) agree with the
vertex-space definitions they reduce: values on decoded bodies, Jacobians by central differences,
for single bodies and batches, with vertical measurements that share their sole candidates."""

from __future__ import annotations

import numpy as np
import pytest

from service.body import measure as M

SETS = [["height", "weight"], ["leg_length", "height", "chest_girth", "weight"], None]  # None: all


@pytest.fixture(scope="module")
def weights(small_model):
    return np.random.default_rng(3).normal(size=(6, small_model.k)) * 1.5


def test_values_are_the_decoded_bodies_measurements(small_model, weights):
    reduced = small_model.reduced
    full = small_model.measurements.evaluate(small_model.decode(weights))
    np.testing.assert_allclose(reduced.values_batch(weights), full, rtol=0, atol=1e-6)
    np.testing.assert_allclose(reduced.values_batch(weights[:1])[0], full[0], rtol=0, atol=1e-6)


@pytest.mark.parametrize("names", SETS)
def test_evaluate_matches_values_and_differences(small_model, weights, names):
    reduced = small_model.reduced
    names = names or small_model.names
    values, jac = reduced.evaluate_batch(weights, names)
    every = reduced.values_batch(weights)
    np.testing.assert_allclose(values, every[:, [small_model.names.index(n) for n in names]], rtol=0, atol=1e-9)
    one, one_jac = reduced.evaluate(weights[2], names)
    np.testing.assert_allclose(one, values[2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(one_jac, jac[2], rtol=0, atol=1e-9)
    assert reduced.evaluate_batch(weights, names, grad=False)[1] is None
    eps = 1e-5
    for k in range(0, small_model.k, 6):
        step = np.zeros(small_model.k)
        step[k] = eps
        fd = (reduced.evaluate_batch(weights + step, names, grad=False)[0]
              - reduced.evaluate_batch(weights - step, names, grad=False)[0]) / (2 * eps)
        # piecewise smooth (hull vertices and extreme vertices switch): most bodies, not every one
        close = np.isclose(fd, jac[:, :, k], rtol=1e-3, atol=1e-4)
        assert close.mean() > 0.9, (names, k)


def test_shared_candidates_are_stacked_once(small_model):
    """Height and leg length both end at the soles: one block of candidate heights for both."""
    reduced = small_model.reduced
    r0, _, plan = reduced._stack(["height", "leg_length"])
    (_, _, (_, sole)), (_, _, (_, leg_sole)) = plan
    assert sole == leg_sole and len(r0) < sum(len(y) for n in ("height", "leg_length")
                                              for y, _, _ in reduced._affine[n])


def test_hull_perimeter_matches_scipy_on_a_circle_and_its_gradient_on_random_points():
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(0)
    angles = np.sort(rng.uniform(0, 2 * np.pi, 40))
    circle = np.c_[np.cos(angles), np.sin(angles)] * 0.15 + rng.normal(size=(40, 2)) * 0.002
    hull = ConvexHull(circle)
    exact = np.linalg.norm(np.diff(circle[np.r_[hull.vertices, hull.vertices[0]]], axis=0), axis=1).sum()
    batch = np.stack([circle, circle * 1.1 + 0.3])
    perimeter, grad = M.hull_perimeter(batch)
    assert abs(perimeter[0] - exact) < 1e-4 and abs(perimeter[1] - 1.1 * perimeter[0]) < 1e-9
    np.testing.assert_allclose(M._hull_length(batch), perimeter, rtol=0, atol=1e-12)
    eps, direction = 1e-7, rng.normal(size=batch.shape)
    fd = (M._hull_length(batch + eps * direction) - M._hull_length(batch - eps * direction)) / (2 * eps)
    np.testing.assert_allclose(fd, (grad * direction).sum(axis=(1, 2)), rtol=1e-5)


def test_one_body_forms_match_the_batched_ones(small_model, weights):
    """`values_one` / `evaluate_one` (the served body's path) give the batched results."""
    reduced = small_model.reduced
    every = reduced.values_batch(weights)
    for names in SETS:
        names = names or small_model.names
        values, jac = reduced.evaluate_batch(weights, names)
        for i, w in enumerate(weights):
            np.testing.assert_allclose(reduced.values_one(w), every[i], rtol=0, atol=1e-9)
            one = reduced.evaluate_one(w, names)
            np.testing.assert_allclose(one.values, values[i], rtol=0, atol=1e-9)
            np.testing.assert_allclose(one.jac, jac[i], rtol=0, atol=1e-9)
            np.testing.assert_allclose(reduced.values_one(w, one), every[i], rtol=0, atol=1e-9)  # reusing it
            assert reduced.evaluate_one(w, names, grad=False).jac is None


def test_near_rows_keep_every_extreme_within_their_ball(small_model):
    """The pruned candidate rows give the same extreme heights and rows as all candidates for
    weights with ||w|| up to NEAR_NORM (on its sphere too), and fewer rows; beyond it the full
    rows are used."""
    from service.body.reduced import NEAR_NORM

    reduced = small_model.reduced
    full, near = reduced._rows, reduced._near
    assert len(near.r0) < len(full.r0)
    rng = np.random.default_rng(5)
    w = rng.normal(size=(2000, small_model.k))
    w *= NEAR_NORM * rng.uniform(0.0, 1.0, (len(w), 1)) ** 0.2 / np.linalg.norm(w, axis=1, keepdims=True)
    w[:200] *= NEAR_NORM / np.linalg.norm(w[:200], axis=1, keepdims=True)
    y_full, y_near = w @ full.bt + full.r0, w @ near.bt + near.r0
    for (lo, hi, extreme, top), (nlo, nhi, _, _) in zip(full.ends, near.ends):
        if extreme:
            pick = np.argmax if top else np.argmin
            i, j = lo + pick(y_full[:, lo:hi], axis=1), nlo + pick(y_near[:, nlo:nhi], axis=1)
            np.testing.assert_array_equal(full.row_map[i], near.row_map[j])
            np.testing.assert_allclose(y_full[np.arange(len(w)), i], y_near[np.arange(len(w)), j], rtol=0, atol=1e-12)
    assert reduced._stack_for(NEAR_NORM**2 * 1.01) is full and reduced._stack_for(NEAR_NORM**2) is near
