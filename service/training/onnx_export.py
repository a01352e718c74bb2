"""Export of the trained regressors to self-contained ONNX graphs.

The server then needs nothing but onnxruntime. Both graphs take ``x`` float32
``[N, D]`` (dynamic ``N``) and return ``y`` float32 ``[N, K]``.

Forest graph::

    x -> Sub(mean) -> Mul(1/scale) -> x_std                       [N, D]
    x_std -> TreeEnsembleRegressor -> leaf ids as floats          [N, T]
          -> Cast(int64) -> Gather(coef / T)                      [N, T, K, D+1]
    x_std -> Pad(1) -> [x_std, 1]                                 [N, D+1]
    Einsum("ntkd,nd->nk") -> y  (sum over trees of coef/T = mean)  [N, K]

Each tree is one regression target whose leaf weight is the global leaf id,
so the ensemble output is exactly that id (ids < 2^24 are exact in float32).
Nodes use BRANCH_LEQ on float32 thresholds: the same ``x_std <= t`` test, on
the same float32 ``x_std``, as ``LinearLeafForest.leaf_indices``.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from service.training.forest import LinearLeafForest, LinearMap

# TreeEnsembleRegressor is deprecated from ai.onnx.ml 5 on; 3 is its latest
# definition and is supported by every current onnxruntime.
_OPSETS = [helper.make_opsetid("", 17), helper.make_opsetid("ai.onnx.ml", 3)]
_MAX_EXACT_FLOAT32_INT = 2**24


def forest_to_onnx(forest: LinearLeafForest) -> bytes:
    """Serialise ``forest`` to one ONNX graph computing ``forest.predict``."""
    n_leaves, k, _ = forest.coef.shape
    if n_leaves >= _MAX_EXACT_FLOAT32_INT:
        raise ValueError(f"{n_leaves} leaves cannot be carried as exact float32 ids")
    mean32, inv32 = forest.standardisation32()
    coef_mean = (forest.coef / forest.n_trees).astype(np.float32)
    nodes = [
        helper.make_node("Sub", ["x", "x_mean"], ["x_centred"]),
        helper.make_node("Mul", ["x_centred", "x_inv_scale"], ["x_std"]),
        _tree_ensemble(forest, "x_std", "leaf_float"),
        helper.make_node("Cast", ["leaf_float"], ["leaf_id"], to=TensorProto.INT64),
        helper.make_node("Gather", ["coef", "leaf_id"], ["leaf_coef"], axis=0),
        helper.make_node("Pad", ["x_std", "pad_one", "one"], ["x_aug"], mode="constant"),
        helper.make_node("Einsum", ["leaf_coef", "x_aug"], ["y"], equation="ntkd,nd->nk"),
    ]
    constants = {
        "x_mean": mean32,
        "x_inv_scale": inv32,
        "coef": coef_mean,
        "pad_one": np.array([0, 0, 0, 1], dtype=np.int64),
        "one": np.array(1.0, dtype=np.float32),
    }
    return _model(nodes, constants, forest.n_features, k, "linear_leaf_forest")


def linear_to_onnx(linear: LinearMap) -> bytes:
    """Serialise the global linear baseline: ``(x - x_mean) @ A^T + b``."""
    k, d = linear.A.shape
    nodes = [
        helper.make_node("Sub", ["x", "x_mean"], ["x_centred"]),
        helper.make_node("MatMul", ["x_centred", "A_t"], ["xa"]),
        helper.make_node("Add", ["xa", "b"], ["y"]),
    ]
    constants = {
        "x_mean": linear.x_mean.astype(np.float32),
        "A_t": np.ascontiguousarray(linear.A.T, dtype=np.float32),
        "b": linear.b.astype(np.float32),
    }
    return _model(nodes, constants, d, k, "linear_map")


def _tree_ensemble(forest: LinearLeafForest, x: str, out: str) -> onnx.NodeProto:
    """TreeEnsembleRegressor with one target per tree, leaf weight = leaf id."""
    tree_ids = np.repeat(np.arange(forest.n_trees), np.diff(forest.node_offset))
    node_ids = np.arange(len(tree_ids)) - forest.node_offset[tree_ids]
    is_leaf = forest.leaf >= 0
    return helper.make_node(
        "TreeEnsembleRegressor",
        [x],
        [out],
        domain="ai.onnx.ml",
        n_targets=forest.n_trees,
        aggregate_function="SUM",
        post_transform="NONE",
        nodes_treeids=tree_ids.tolist(),
        nodes_nodeids=node_ids.tolist(),
        nodes_featureids=forest.feature.tolist(),
        nodes_values=forest.threshold.astype(np.float32).tolist(),
        nodes_modes=np.where(is_leaf, "LEAF", "BRANCH_LEQ").tolist(),
        nodes_truenodeids=np.where(is_leaf, 0, forest.left).tolist(),
        nodes_falsenodeids=np.where(is_leaf, 0, forest.right).tolist(),
        target_treeids=tree_ids[is_leaf].tolist(),
        target_nodeids=node_ids[is_leaf].tolist(),
        target_ids=tree_ids[is_leaf].tolist(),
        target_weights=forest.leaf[is_leaf].astype(np.float32).tolist(),
    )


def _model(nodes: list[onnx.NodeProto], constants: dict[str, np.ndarray], d: int, k: int, name: str) -> bytes:
    graph = helper.make_graph(
        nodes,
        name,
        inputs=[helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", d])],
        outputs=[helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", k])],
        initializer=[numpy_helper.from_array(v, name=n) for n, v in constants.items()],
    )
    model = helper.make_model_gen_version(graph, opset_imports=_OPSETS, producer_name="semantic-bodies")
    onnx.checker.check_model(model)
    return model.SerializeToString()
