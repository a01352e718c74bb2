"""Serving-side inference of the exported regressors.

Imports numpy and onnxruntime only: the server must not pull in the training
stack (scikit-learn, ``service.training``). Sessions are single-threaded by
default: the server scales out by processes, so intra-op thread pools would
only oversubscribe the cores and add hand-off latency to single-row calls.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort


class OnnxRegressor:
    """ONNX regressor mapping ``x [N, D]`` to ``y [N, K]`` (forest or linear)."""

    def __init__(self, path_or_bytes: str | Path | bytes, threads: int = 1) -> None:
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        model = path_or_bytes if isinstance(path_or_bytes, bytes) else str(path_or_bytes)
        self._session = ort.InferenceSession(model, sess_options=options, providers=["CPUExecutionProvider"])
        (inp,), (out,) = self._session.get_inputs(), self._session.get_outputs()
        self._input, self._output = inp.name, out.name
        self.n_features: int = inp.shape[1]
        self.n_outputs: int = out.shape[1]

    def predict(self, X: np.ndarray) -> np.ndarray:
        """float64 ``[N, K]`` for ``X`` of shape ``[N, D]`` or ``[D]``."""
        x = np.ascontiguousarray(np.atleast_2d(X), dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ValueError(f"expected [N, {self.n_features}] inputs, got {np.shape(X)}")
        (y,) = self._session.run([self._output], {self._input: x})
        return y.astype(np.float64)
