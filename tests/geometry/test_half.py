"""float32 -> float16 through onnxruntime's Cast: numpy's bits, and the model onnx would write."""

from __future__ import annotations

import numpy as np
import pytest

from service.geometry.half import cast_model, to_half


def test_the_float16_cast_is_numpys_bit_for_bit():
    rng = np.random.default_rng(5)
    values = np.concatenate([rng.standard_normal(20_000) * scale for scale in (1e-7, 1e-5, 1e-3, 1.0, 1e3, 1e5)])
    halves = rng.integers(0, 0x7BFF, 20_000).astype(np.uint16).view(np.float16).astype(np.float64)
    ties = (halves + np.nextafter(halves.astype(np.float16), np.float16(np.inf)).astype(np.float64)) / 2
    values = np.concatenate([values, ties, -ties, [0.0, -0.0, 65504.0, 65519.0, 65520.0, 2.0 ** -24, 2.0 ** -25,
                                                   np.inf, -np.inf]])
    x = np.concatenate([values.astype(np.float32), rng.integers(0, 2 ** 32, 100_000, dtype=np.uint32).view(np.float32)])
    x = x[~np.isnan(x)]
    with np.errstate(over="ignore"):
        expected = x.astype(np.float16)
    assert np.array_equal(to_half(x).view(np.uint16), expected.view(np.uint16))
    into = np.zeros((3, len(x)), np.float16)
    to_half(x, into[1])
    assert np.array_equal(into[1].view(np.uint16), expected.view(np.uint16)) and not into[[0, 2]].any()
    with pytest.raises(ValueError, match="C-contiguous float16"):
        to_half(x[:5], into[0, ::2][:5])


def test_the_float16_cast_model_is_what_onnx_writes():
    """The hand-written protobuf is the model `onnx.helper` builds (the `onnx` package is only in
    the training extras, so the service writes it itself)."""
    from onnx import TensorProto, helper  # the training extras' package, installed for the tests

    graph = helper.make_graph([helper.make_node("Cast", ["x"], ["y"], to=TensorProto.FLOAT16)], "to_half",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, None)],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT16, None)])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8)
    assert cast_model() == model.SerializeToString()
