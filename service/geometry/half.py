"""float32 -> IEEE float16, bit for bit numpy's `astype(np.float16)` (round to nearest even,
overflow to inf, subnormals kept) at a twentieth of its time.

numpy converts one value at a time; onnxruntime's Cast kernel (already a dependency, for the forest)
uses the CPU's vector conversion (F16C / AVX-512) where there is one. Measured on 642k values (16
frames of a body, one core): numpy 3.6 ms, the integer-pass conversion this replaces 2.0 ms, this
0.09 ms; the same bits on 10^7 random float32 bit patterns and on every 7th float32 of magnitude
2^-25 to 2^17. The one-node model is written here as protobuf bytes: the `onnx` package that would
build it is a training-only dependency.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

_FLOAT, _FLOAT16, _INT_ATTRIBUTE = 1, 10, 2  # onnx TensorProto.DataType and AttributeProto.AttributeType


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _field(number: int, value: int | bytes) -> bytes:
    """One protobuf field: a varint, or length-delimited bytes (string or embedded message)."""
    if isinstance(value, int):
        return _varint(number << 3) + _varint(value)
    return _varint(number << 3 | 2) + _varint(len(value)) + value


def cast_model() -> bytes:
    """ModelProto of y = Cast(x, to=FLOAT16), x float32 of any shape (IR 8, opset 13)."""
    def tensor(name: bytes, elem_type: int) -> bytes:  # ValueInfoProto with a TypeProto.Tensor, no shape
        return _field(1, name) + _field(2, _field(1, _field(1, elem_type)))

    to = _field(1, b"to") + _field(3, _FLOAT16) + _field(20, _INT_ATTRIBUTE)
    node = _field(1, b"x") + _field(2, b"y") + _field(4, b"Cast") + _field(5, to)
    graph = _field(1, node) + _field(2, b"to_half") + _field(11, tensor(b"x", _FLOAT)) + _field(12, tensor(b"y", _FLOAT16))
    return _field(1, 8) + _field(7, graph) + _field(8, _field(1, b"") + _field(2, 13))


@lru_cache(maxsize=1)
def _session():
    import onnxruntime as ort  # loaded only where halves are made

    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1  # a dataset worker is one core
    return ort.InferenceSession(cast_model(), options, providers=["CPUExecutionProvider"])


def to_half(x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """float16 of float32 `x`, written into `out` (C-contiguous float16 of x's shape) when given."""
    x = np.asarray(x, dtype=np.float32, order="C")
    if out is None:
        return _session().run(None, {"x": x})[0]
    if out.shape != x.shape or out.dtype != np.float16 or not out.flags.c_contiguous:
        raise ValueError(f"out must be C-contiguous float16 {x.shape}, not {out.dtype} {out.shape}")
    binding = _session().io_binding()
    binding.bind_cpu_input("x", x)
    binding.bind_output("y", "cpu", 0, np.float16, out.shape, out.ctypes.data)
    _session().run_with_iobinding(binding)
    return out


__all__ = ["to_half", "cast_model"]
