"""scikit-learn's random forest as the report's baseline for our linear-leaf forest.

The reference method puts a linear model in every leaf; a constant-leaf forest with the same trees,
depth and leaf size on the same samples shows what that buys (scikit-learn is the trainer's only
use of the library, so it is a `[train]` extra, never a server dependency).
"""

from __future__ import annotations

import numpy as np
from sklearn.ensemble import RandomForestRegressor

from service.training.forest import ForestParams


def constant_leaf_weights(x_train: np.ndarray, w_train: np.ndarray, x_test: np.ndarray,
                          params: ForestParams) -> np.ndarray:
    """PCA weights [n_test, K] predicted by `RandomForestRegressor` from measurements [n, M]."""
    forest = RandomForestRegressor(n_estimators=params.n_trees, max_depth=params.max_depth,
                                   min_samples_leaf=params.min_leaf, random_state=params.seed,
                                   n_jobs=params.n_jobs)
    return forest.fit(x_train, w_train).predict(x_test)


__all__ = ["constant_leaf_weights"]
