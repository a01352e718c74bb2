"""Linear-leaf forest: training invariants, ONNX parity and the serving wrapper."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from service.body.forest_runtime import OnnxRegressor
from service.training.forest import ForestParams, LinearLeafForest, LinearMap, fit_forest, fit_linear
from service.training.onnx_export import forest_to_onnx, linear_to_onnx

REPO = Path(__file__).resolve().parents[2]
SMALL = ForestParams(n_trees=5, max_depth=8, min_leaf=30, n_jobs=1, seed=3)


def _measurements(rng: np.random.Generator, n: int) -> np.ndarray:
    """Body-like inputs in cm/kg: height, weight, four girths."""
    return np.column_stack(
        [rng.uniform(150, 200, n), rng.uniform(40, 120, n)] + [rng.uniform(60, 140, n) for _ in range(4)]
    )


def _nonlinear(X: np.ndarray) -> np.ndarray:
    z = (X - [175, 80, 100, 100, 100, 100]) / [25, 40, 40, 40, 40, 40]  # each in [-1, 1]
    return np.column_stack([np.abs(z[:, 0]) + np.abs(z[:, 1]), np.sin(3 * z[:, 2]), z[:, 0] * z[:, 3], np.tanh(4 * z[:, 1])])


@pytest.fixture(scope="module")
def data() -> tuple[np.ndarray, np.ndarray]:
    X = _measurements(np.random.default_rng(0), 2000)
    return X, _nonlinear(X)


@pytest.fixture(scope="module")
def forest(data: tuple[np.ndarray, np.ndarray]) -> LinearLeafForest:
    return fit_forest(*data, SMALL)


def _leaf_depths(forest: LinearLeafForest) -> list[int]:
    depths = []
    for t in range(forest.n_trees):
        lo = forest.node_offset[t]
        stack = [(0, 0)]
        while stack:
            node, depth = stack.pop()
            if forest.leaf[lo + node] >= 0:
                depths.append(depth)
            else:
                stack += [(forest.left[lo + node], depth + 1), (forest.right[lo + node], depth + 1)]
    return depths


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


def test_onnx_parity(forest: LinearLeafForest) -> None:
    X = _measurements(np.random.default_rng(1), 1000)
    onnx_y = OnnxRegressor(forest_to_onnx(forest)).predict(X)
    assert onnx_y.dtype == np.float64 and onnx_y.shape == (1000, 4)
    assert np.abs(onnx_y - forest.predict(X)).max() <= 1e-4


def test_linear_onnx_parity_and_single_row(data: tuple[np.ndarray, np.ndarray]) -> None:
    linear = fit_linear(*data)
    model = OnnxRegressor(linear_to_onnx(linear))
    X = _measurements(np.random.default_rng(2), 1000)
    assert np.abs(model.predict(X) - linear.predict(X)).max() <= 1e-4
    assert model.predict(X[0]).shape == (1, 4)


def test_forest_beats_linear_on_nonlinear_data(forest: LinearLeafForest, data: tuple[np.ndarray, np.ndarray]) -> None:
    X_test = _measurements(np.random.default_rng(4), 1000)
    Y_test = _nonlinear(X_test)
    linear = fit_linear(*data)
    assert _rms(forest.predict(X_test), Y_test) < 0.6 * _rms(linear.predict(X_test), Y_test)


def test_linear_function_is_near_exact() -> None:
    rng = np.random.default_rng(5)
    X = _measurements(rng, 2000)
    A, b = rng.normal(size=(3, X.shape[1])) * 0.05, rng.normal(size=3)
    Y = X @ A.T + b
    X_test = _measurements(rng, 500)
    Y_test = X_test @ A.T + b
    scale = Y_test.std()
    assert _rms(fit_linear(X, Y).predict(X_test), Y_test) < 1e-8 * scale
    assert _rms(fit_forest(X, Y, SMALL).predict(X_test), Y_test) < 1e-2 * scale


def test_same_seed_and_any_n_jobs_give_identical_forest(forest: LinearLeafForest, data: tuple) -> None:
    for params in (SMALL, dataclasses.replace(SMALL, n_jobs=2)):
        other = fit_forest(*data, params)
        for field in dataclasses.fields(LinearLeafForest):
            np.testing.assert_array_equal(getattr(other, field.name), getattr(forest, field.name))
    reseeded = fit_forest(*data, dataclasses.replace(SMALL, seed=4))
    assert not np.array_equal(reseeded.threshold, forest.threshold)


def test_min_leaf_and_max_depth_respected(forest: LinearLeafForest, data: tuple[np.ndarray, np.ndarray]) -> None:
    depths = _leaf_depths(forest)
    assert len(depths) == len(forest.coef) and max(depths) <= SMALL.max_depth
    leaves = forest.leaf_indices(data[0])
    counts = np.bincount(leaves.ravel(), minlength=len(forest.coef))
    assert counts.min() >= SMALL.min_leaf  # every tree sees the full set


def test_unsplittable_node_is_leaf(data: tuple[np.ndarray, np.ndarray]) -> None:
    X, Y = data
    tiny = fit_forest(X[:59], Y[:59], dataclasses.replace(SMALL, n_trees=2))
    assert len(tiny.coef) == 2 and (tiny.leaf >= 0).all()


def test_save_load_roundtrip(forest: LinearLeafForest, data: tuple, tmp_path: Path) -> None:
    forest.save(tmp_path / "forest.npz")
    loaded = LinearLeafForest.load(tmp_path / "forest.npz")
    for field in dataclasses.fields(LinearLeafForest):
        np.testing.assert_array_equal(getattr(loaded, field.name), getattr(forest, field.name))
    linear = fit_linear(*data)
    linear.save(tmp_path / "linear.npz")
    np.testing.assert_array_equal(LinearMap.load(tmp_path / "linear.npz").predict(data[0]), linear.predict(data[0]))


def test_runtime_imports_no_training_stack() -> None:
    code = (
        "import sys, service.body.forest_runtime; "
        "bad = [m for m in sys.modules if m.split('.')[0] == 'sklearn' or m.startswith('service.training')]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True)
