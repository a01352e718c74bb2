"""A trained body model as the server uses it: manifest, PCA (memory-mapped), measurements, ONNX maps.

Imports neither scikit-learn nor the trainer: everything here is numpy and onnxruntime.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from service.errors import InputRejected
from service.body.forest_runtime import OnnxRegressor
from service.body.measure import MeasurementSet
from service.body.reduced import ReducedMeasurements
from service.body.refine import Solution, refine
from service.body.shape import decode_bodies

SOLVERS = ("refine", "forest", "linear")


class RequestError(InputRejected):
    """A body request the model cannot serve; `errors` lists (field, reason) pairs."""

    def __init__(self, errors: list[dict]):
        super().__init__("; ".join(f"{e['field']}: {e['reason']}" for e in errors))
        self.errors = errors


@dataclass
class BodyModel:
    path: Path
    manifest: dict
    measurements: MeasurementSet
    mean: np.ndarray  # [V*3]
    basis: np.ndarray  # [K, V, 3] components scaled by SD
    stats: dict[str, np.ndarray]
    reduced: ReducedMeasurements

    @classmethod
    def load(cls, path: str | Path) -> "BodyModel":
        path = Path(path)
        manifest = json.loads((path / "manifest.json").read_text())
        k = manifest["components"]
        mean = np.load(path / "pca_mean.npy", mmap_mode="r").astype(np.float64)
        comps = np.load(path / "pca_components.npy", mmap_mode="r")[:k].astype(np.float64)
        sd = np.load(path / "pca_sd.npy")[:k].astype(np.float64)
        basis = (comps * sd[:, None]).reshape(k, -1, 3)
        with np.load(path / "stats.npz") as z:
            stats = {n: z[n] for n in z.files}
        ms = MeasurementSet.load(path / "measurements.npz")
        with np.load(path / "mass_poly.npz") as z:
            poly = [z[f"c{i}"] for i in range(4)]
        return cls(path, manifest, ms, mean, basis, stats, ReducedMeasurements(ms, mean, basis, poly))

    @property
    def version(self) -> str:
        return self.manifest["model_version"]

    @property
    def k(self) -> int:
        return self.basis.shape[0]

    @property
    def names(self) -> list[str]:
        return self.measurements.names

    @property
    def ranges(self) -> dict[str, tuple[float, float]]:
        return {n: tuple(r) for n, r in self.manifest["ranges"].items()}

    @property
    def input_sets(self) -> dict[str, list[str]]:
        return self.manifest["input_sets"]

    def decode(self, weights: np.ndarray) -> np.ndarray:
        """[..., V, 3] bodies (metres) from weights [..., K] in SD units."""
        return decode_bodies(self.mean, self.basis.reshape(self.k, -1), weights)

    def decode_f32(self, weights: np.ndarray) -> np.ndarray:
        """[V, 3] float32 body for export (glTF stores float32): half the memory traffic of decode."""
        mean32, basis32 = self._f32
        return (mean32 + weights.astype(np.float32) @ basis32).reshape(-1, 3)

    @cached_property
    def _f32(self) -> tuple[np.ndarray, np.ndarray]:
        return self.mean.astype(np.float32), self.basis.reshape(self.k, -1).astype(np.float32)

    @cached_property
    def _regressors(self) -> dict[str, OnnxRegressor]:
        return {f"{kind}:{name}": OnnxRegressor(self.path / f"{kind}_{name}.onnx")
                for kind in ("forest", "linear") for name in self.input_sets}

    def regress(self, kind: str, targets: dict[str, float]) -> np.ndarray | None:
        """Weights from the forest or linear map of the largest input set whose measurements are
        all given; None when no input set is fully given."""
        for name, inputs in sorted(self.input_sets.items(), key=lambda kv: -len(kv[1])):
            if all(i in targets for i in inputs):
                x = np.array([[targets[i] for i in inputs]])
                return self._regressors[f"{kind}:{name}"].predict(x)[0]
        return None

    def conditional_start(self, targets: dict[str, float]) -> np.ndarray:
        """E[w | the specified measurements] under the training samples' joint Gaussian."""
        idx = [self.names.index(n) for n in targets]
        t = np.array(list(targets.values()))
        cov_mm = self.stats["cov_mm"][np.ix_(idx, idx)]
        cov_wm = self.stats["cov_wm"][:, idx]
        delta = t - self.stats["mean_m"][idx]
        return self.stats["mean_w"] + cov_wm @ np.linalg.solve(cov_mm + 1e-9 * np.eye(len(idx)), delta)

    def validate(self, targets: dict[str, float]) -> None:
        errors = []
        for name, value in targets.items():
            if name not in self.ranges:
                errors.append({"field": f"measurements.{name}", "reason": "unknown measurement",
                               "allowed": self.names})
                continue
            lo, hi = self.ranges[name]
            unit = self.measurements[name].unit
            if not np.isfinite(value) or not lo <= value <= hi:
                errors.append({"field": f"measurements.{name}", "reason": f"{value} {unit} is outside the valid range",
                               "min": lo, "max": hi, "unit": unit})
        if errors:
            raise RequestError(errors)

    def solve(self, targets: dict[str, float], solver: str = "refine", validate: bool = True) -> Solution:
        """Weights and the measured result for a request (validated against the ranges first,
        unless the caller evaluates held-out bodies that may lie in the outer percentiles)."""
        if validate:
            self.validate(targets)
        radius = float(self.manifest["plausible_radius"])
        if solver == "refine":
            start = self.regress("forest", targets) if targets else None
            if start is None:
                start = self.conditional_start(targets) if targets else np.zeros(self.k)
            return refine(self.reduced, targets, start, radius, max_iter=12 if targets else 0)
        weights = self.regress(solver, targets)
        if weights is None:
            needed = " or ".join(str(v) for v in self.input_sets.values())
            raise RequestError([{"field": "measurements", "reason": f"solver '{solver}' needs all of {needed}"}])
        return refine(self.reduced, targets, weights, radius, max_iter=0)

    def mean_values(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.stats["mean_body_m"])}
