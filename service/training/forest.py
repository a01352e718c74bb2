"""Randomised regression forest with linear leaf models (after Wuhrer et al.).

Maps semantic body measurements ``X [N, D]`` to PCA weights ``Y [N, K]``.

Method, per tree:

* Training set: every tree sees the *full* training set (no bootstrap, as in
  extremely randomised trees). Randomness comes from the split trials; each
  leaf's linear fit then uses all of its distinct samples, which matters when
  fitting ``D + 1`` parameters on as few as ``min_leaf`` samples.
* Split trials: ``split_trials`` candidates per node, each one randomly chosen
  input dimension plus a threshold drawn uniformly within that dimension's
  values in the node, restricted to the range where both children keep at
  least ``min_leaf`` samples (so no trial is wasted on an infeasible cut).
  The rule is ``x <= threshold`` goes left.
* Objective: the candidate with the largest reduction of summed output
  variance, ``n * sum_k Var_k(parent) - sum_{c in L,R} n_c * sum_k Var_k(c)``
  (i.e. the reduction of the sum of squared errors around the node means).
* A node is a leaf at ``max_depth`` (root has depth 0) or when no trial gives
  two children with ``>= min_leaf`` samples each.
* Leaves: ``y = A x + b`` by ridge-regularised least squares on the
  internally standardised inputs; the ridge penalises ``A`` only and is applied
  to the *mean* squared residual, so it is free of units and leaf size.

Prediction is the mean over trees. Splits are evaluated on the float32
standardised inputs with float32 thresholds, exactly as the ONNX graph does,
so Python and ONNX take the same branch for every input.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import NamedTuple

import numpy as np


@dataclass(frozen=True)
class ForestParams:
    """Hyper-parameters; defaults follow the reference method."""

    n_trees: int = 50
    max_depth: int = 15
    split_trials: int = 13
    min_leaf: int = 30
    ridge: float = 1e-3
    seed: int = 0
    n_jobs: int = 2

    def __post_init__(self) -> None:
        if min(self.n_trees, self.split_trials, self.min_leaf, self.n_jobs) < 1:
            raise ValueError("n_trees, split_trials, min_leaf and n_jobs must be >= 1")
        if self.max_depth < 0 or self.ridge < 0:
            raise ValueError("max_depth and ridge must be >= 0")


@dataclass
class LinearLeafForest:
    """All trees in flat arrays, ready for export.

    Nodes of tree ``t`` occupy ``node_offset[t]:node_offset[t + 1]``; ``left``
    and ``right`` are node ids local to the tree (-1 at leaves), ``leaf`` is the
    global row of ``coef`` (-1 at internal nodes). ``coef[l]`` is ``[K, D + 1]``
    acting on ``[x_std, 1]`` with ``x_std = (x - x_mean) / x_scale``.
    """

    x_mean: np.ndarray  # [D] float64
    x_scale: np.ndarray  # [D] float64
    node_offset: np.ndarray  # [T + 1] int64
    feature: np.ndarray  # [M] int32
    threshold: np.ndarray  # [M] float32
    left: np.ndarray  # [M] int32
    right: np.ndarray  # [M] int32
    leaf: np.ndarray  # [M] int32
    coef: np.ndarray  # [L, K, D + 1] float64

    @property
    def n_trees(self) -> int:
        return len(self.node_offset) - 1

    @property
    def n_features(self) -> int:
        return len(self.x_mean)

    @property
    def n_outputs(self) -> int:
        return self.coef.shape[1]

    def standardisation32(self) -> tuple[np.ndarray, np.ndarray]:
        """float32 ``(mean, 1 / scale)``; the graph and ``predict`` share them."""
        return _standardisation32(self.x_mean, self.x_scale)

    def standardise(self, X: np.ndarray) -> np.ndarray:
        """float32 ``(x - mean) * (1 / scale)``, bit-identical to the ONNX graph."""
        return _standardise32(X, self.x_mean, self.x_scale)

    def leaf_indices(self, X: np.ndarray) -> np.ndarray:
        """Global leaf id ``[N, T]`` reached by each row in each tree."""
        xs = self.standardise(np.atleast_2d(X))
        roots = self.node_offset[:-1][None, :]
        node = np.repeat(roots, len(xs), axis=0)
        rows = np.arange(len(xs))[:, None]
        internal = self.leaf[node] < 0
        while internal.any():  # one step per level, all rows and trees at once
            go_left = xs[rows, self.feature[node]] <= self.threshold[node]
            child = roots + np.where(go_left, self.left[node], self.right[node])
            node = np.where(internal, child, node)
            internal = self.leaf[node] < 0
        return self.leaf[node]

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Mean over trees of the leaf linear models, float64 ``[N, K]``."""
        X = np.atleast_2d(X)
        leaves = self.leaf_indices(X)
        xa = _augment(self.standardise(X).astype(np.float64))
        y = np.zeros((len(X), self.n_outputs))
        for t in range(self.n_trees):
            y += np.einsum("nkd,nd->nk", self.coef[leaves[:, t]], xa)
        return y / self.n_trees

    def save(self, path: str | Path) -> None:
        np.savez(path, **asdict(self))

    @classmethod
    def load(cls, path: str | Path) -> LinearLeafForest:
        with np.load(path, allow_pickle=False) as data:
            return cls(**{f.name: data[f.name] for f in fields(cls)})


@dataclass
class LinearMap:
    """Global linear baseline ``y = (x - x_mean) A^T + b``.

    Centring on ``x_mean`` keeps float32 evaluation (ONNX) accurate for raw
    cm/kg inputs.
    """

    A: np.ndarray  # [K, D]
    b: np.ndarray  # [K]
    x_mean: np.ndarray  # [D]

    def predict(self, X: np.ndarray) -> np.ndarray:
        return (np.atleast_2d(X) - self.x_mean) @ self.A.T + self.b

    def save(self, path: str | Path) -> None:
        np.savez(path, **asdict(self))

    @classmethod
    def load(cls, path: str | Path) -> LinearMap:
        with np.load(path, allow_pickle=False) as data:
            return cls(**{f.name: data[f.name] for f in fields(cls)})


def fit_linear(X: np.ndarray, Y: np.ndarray, ridge: float = 0.0) -> LinearMap:
    """Least squares ``Y = A x + b``; ``ridge`` acts on standardised inputs."""
    X, Y = _check_xy(X, Y)
    mean, scale = _moments(X)
    coef = _grouped_ridge((X - mean) / scale, Y, np.array([len(X)]), ridge)[0]
    return LinearMap(A=coef[:, :-1] / scale, b=coef[:, -1], x_mean=mean)


def fit_forest(X: np.ndarray, Y: np.ndarray, params: ForestParams = ForestParams()) -> LinearLeafForest:
    """Train the forest; deterministic in ``params.seed`` whatever ``n_jobs``."""
    X, Y = _check_xy(X, Y)
    x_mean, x_scale = _moments(X)
    xs = _standardise32(X, x_mean, x_scale)
    seeds = np.random.SeedSequence(params.seed).spawn(params.n_trees)
    n_jobs = min(params.n_jobs, params.n_trees)
    if n_jobs == 1:
        trees = [_build_tree(xs, Y, params, s) for s in seeds]
    else:
        with ProcessPoolExecutor(n_jobs, initializer=_init_worker, initargs=(xs, Y, params)) as pool:
            trees = list(pool.map(_build_tree_in_worker, seeds))
    return _assemble(x_mean, x_scale, trees)


class _Tree(NamedTuple):
    feature: np.ndarray
    threshold: np.ndarray
    left: np.ndarray
    right: np.ndarray
    leaf: np.ndarray  # local leaf ids
    coef: np.ndarray


class _Split(NamedTuple):
    feature: int
    threshold: np.float32
    go_left: np.ndarray  # [n] bool


def _check_xy(X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    if X.ndim != 2 or Y.ndim != 2 or len(X) != len(Y) or len(X) == 0:
        raise ValueError(f"need X [N, D] and Y [N, K] with N > 0, got {X.shape} and {Y.shape}")
    return X, Y


def _moments(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column mean and std; constant columns get scale 1 to stay finite."""
    scale = X.std(axis=0)
    return X.mean(axis=0), np.where(scale > 0, scale, 1.0)


def _standardisation32(x_mean: np.ndarray, x_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return x_mean.astype(np.float32), (1.0 / x_scale).astype(np.float32)


def _standardise32(X: np.ndarray, x_mean: np.ndarray, x_scale: np.ndarray) -> np.ndarray:
    """Sub then Mul in float32: the exact op sequence of the ONNX graph."""
    mean32, inv32 = _standardisation32(x_mean, x_scale)
    return (np.asarray(X, dtype=np.float32) - mean32) * inv32


def _augment(x: np.ndarray) -> np.ndarray:
    """``[x, 1]`` so a coefficient row holds slope and intercept together."""
    return np.concatenate([x, np.ones((len(x), 1), dtype=x.dtype)], axis=1)


# (feature, threshold, left, right, leaf) of a node not yet popped.
_UNSET_NODE = (0, 0.0, -1, -1, -1)

_WORKER_DATA: tuple[np.ndarray, np.ndarray, ForestParams] | None = None


def _init_worker(xs: np.ndarray, Y: np.ndarray, params: ForestParams) -> None:
    """Ship the training data to each worker once instead of once per tree."""
    global _WORKER_DATA
    _WORKER_DATA = (xs, Y, params)


def _build_tree_in_worker(seed: np.random.SeedSequence) -> _Tree:
    if _WORKER_DATA is None:
        raise RuntimeError("the forest worker was started without its training data")
    return _build_tree(*_WORKER_DATA, seed)


def _build_tree(xs: np.ndarray, Y: np.ndarray, params: ForestParams, seed: np.random.SeedSequence) -> _Tree:
    """Grow one tree on float32 standardised inputs, then fit all its leaves."""
    rng = np.random.default_rng(seed)
    nodes: list[tuple[int, float, int, int, int]] = [_UNSET_NODE]
    leaf_of_sample = np.empty(len(xs), dtype=np.int64)
    n_leaves = 0
    stack = [(np.arange(len(xs)), 0, 0)]  # (sample ids, depth, node id)
    while stack:
        idx, depth, node = stack.pop()
        split = _best_split(xs[idx], Y[idx], params, rng) if depth < params.max_depth else None
        if split is None:
            nodes[node] = (0, 0.0, -1, -1, n_leaves)
            leaf_of_sample[idx] = n_leaves
            n_leaves += 1
            continue
        left, right = len(nodes), len(nodes) + 1
        nodes += [_UNSET_NODE, _UNSET_NODE]  # filled in when popped
        nodes[node] = (split.feature, float(split.threshold), left, right, -1)
        stack.append((idx[~split.go_left], depth + 1, right))
        stack.append((idx[split.go_left], depth + 1, left))
    feature, threshold, left_ids, right_ids, leaf = map(np.array, zip(*nodes))
    coef = _fit_leaves(xs.astype(np.float64), Y, leaf_of_sample, n_leaves, params.ridge)
    return _Tree(feature, threshold.astype(np.float32), left_ids, right_ids, leaf, coef)


def _best_split(xn: np.ndarray, yn: np.ndarray, params: ForestParams, rng: np.random.Generator) -> _Split | None:
    """Best of ``split_trials`` random axis-aligned cuts, or None for a leaf."""
    n, m = len(xn), params.min_leaf
    if n < 2 * m:
        return None
    # Thresholds in [lo, hi) leave >= m samples on each side (up to ties).
    part = np.partition(xn, [m - 1, n - m], axis=0)
    lo, hi = part[m - 1].astype(np.float64), part[n - m].astype(np.float64)
    dims = rng.integers(xn.shape[1], size=params.split_trials)
    thr = (lo[dims] + rng.random(params.split_trials) * (hi[dims] - lo[dims])).astype(np.float32)
    go_left = xn[:, dims] <= thr  # [n, trials]
    n_left = go_left.sum(axis=0)
    valid = (n_left >= m) & (n - n_left >= m)
    if not valid.any():
        return None
    # SSE(L) + SSE(R) = sum(y^2) - |S_L|^2 / n_L - |S_R|^2 / n_R: maximise the rest.
    s_left = go_left.T.astype(np.float64) @ yn
    s_right = yn.sum(axis=0) - s_left
    n_l, n_r = np.maximum(n_left, 1), np.maximum(n - n_left, 1)
    score = (s_left**2).sum(axis=1) / n_l + (s_right**2).sum(axis=1) / n_r
    best = int(np.argmax(np.where(valid, score, -np.inf)))
    return _Split(int(dims[best]), thr[best], go_left[:, best])


def _fit_leaves(xs: np.ndarray, Y: np.ndarray, leaf_of_sample: np.ndarray, n_leaves: int, ridge: float) -> np.ndarray:
    order = np.argsort(leaf_of_sample, kind="stable")
    counts = np.bincount(leaf_of_sample, minlength=n_leaves)
    return _grouped_ridge(xs[order], Y[order], counts, ridge)


def _grouped_ridge(x: np.ndarray, y: np.ndarray, counts: np.ndarray, ridge: float) -> np.ndarray:
    """Ridge fits of consecutive row groups in one batched solve.

    Rows are sorted by group with ``counts[g]`` rows each. Each group solves
    ``min mean|y - A x - b|^2 + ridge |A|^2``, centred so ``b`` is unpenalised.
    Returns ``coef [G, K, D + 1]`` acting on ``[x, 1]``.
    """
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    n = counts.astype(np.float64)
    mx = np.add.reduceat(x, starts, axis=0) / n[:, None]
    my = np.add.reduceat(y, starts, axis=0) / n[:, None]
    xc = x - np.repeat(mx, counts, axis=0)
    yc = y - np.repeat(my, counts, axis=0)
    cxx = np.add.reduceat(xc[:, :, None] * xc[:, None, :], starts, axis=0) / n[:, None, None]
    cxy = np.add.reduceat(xc[:, :, None] * yc[:, None, :], starts, axis=0) / n[:, None, None]
    penalised = cxx + ridge * np.eye(x.shape[1])
    A = np.swapaxes(np.linalg.pinv(penalised, hermitian=True) @ cxy, 1, 2)  # [G, K, D]
    b = my - np.einsum("gkd,gd->gk", A, mx)
    return np.concatenate([A, b[:, :, None]], axis=2)


def _assemble(x_mean: np.ndarray, x_scale: np.ndarray, trees: list[_Tree]) -> LinearLeafForest:
    """Concatenate trees, turning local leaf ids into global rows of ``coef``."""
    sizes = [len(t.feature) for t in trees]
    leaf_offsets = np.cumsum([0] + [len(t.coef) for t in trees])
    leaf = [np.where(t.leaf >= 0, t.leaf + off, -1) for t, off in zip(trees, leaf_offsets)]
    return LinearLeafForest(
        x_mean=x_mean,
        x_scale=x_scale,
        node_offset=np.cumsum([0] + sizes).astype(np.int64),
        feature=np.concatenate([t.feature for t in trees]).astype(np.int32),
        threshold=np.concatenate([t.threshold for t in trees]).astype(np.float32),
        left=np.concatenate([t.left for t in trees]).astype(np.int32),
        right=np.concatenate([t.right for t in trees]).astype(np.int32),
        leaf=np.concatenate(leaf).astype(np.int32),
        coef=np.concatenate([t.coef for t in trees]),
    )
