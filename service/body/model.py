"""A trained body model as the server uses it: manifest, PCA (memory-mapped), measurements, ONNX maps.

Imports neither scikit-learn nor the trainer: everything here is numpy and onnxruntime.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from service.errors import InputRejected
from service.body.forest_runtime import OnnxRegressor
from service.body.measure import MeasurementSet
from service.body.prior import POOLED, SEXES, JointGaussian, Prior, load_gaussians, pooled_prior
from service.body.reduced import ReducedMeasurements
from service.body.refine import Plausible, Solution, refine_batch
from service.body.shape import decode_bodies

SOLVERS = ("refine", "forest", "linear")
# A model trained on scans of its own topology also holds its triangles and its rigs (joints as
# surface-vertex combinations, `service.rig.surface_rig`); the manifest's `topology` describes them.
FACES_FILE = "faces.npy"
SURFACE_RIGS_FILE = "surface_rigs.npz"
CONDITIONED = "sex_age"  # suffix of the regressors that take sex (1 male, 0 female) and age as extra columns


MAX_GAINS = 1024  # cached conditional-start gains (one per distinct set of given measurements)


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
    gaussians: dict[str, JointGaussian]  # pooled and per sex, over (weights, age); empty without labels
    _gains: dict = field(default_factory=dict, repr=False)  # conditional_start's gain per measurement set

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
        return cls(path, manifest, ms, mean, basis, stats, ReducedMeasurements(ms, mean, basis, poly),
                   load_gaussians(path / "prior.npz"))

    @property
    def version(self) -> str:
        return self.manifest["model_version"]

    @property
    def k(self) -> int:
        return self.basis.shape[0]

    @property
    def names(self) -> list[str]:
        return self.measurements.names

    @cached_property
    def ranges(self) -> dict[str, tuple[float, float]]:  # cached: `validate` reads it per request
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

    @property
    def conditions(self) -> dict:
        """The request conditions this model takes: `{"sex": [...], "age": [min, max]}`, or {}."""
        return self.manifest["conditions"]

    @cached_property
    def _regressors(self) -> dict[str, OnnxRegressor]:
        kinds = [(kind, suffix) for kind in ("forest", "linear") for suffix in ("", f"_{CONDITIONED}")
                 if suffix == "" or self.conditions]
        return {f"{kind}:{name}{suffix}": OnnxRegressor(self.path / f"{kind}_{name}{suffix}.onnx")
                for kind, suffix in kinds for name in self.input_sets}

    def regress(self, kind: str, targets: dict[str, float], sex: str | None = None,
                age: float | None = None) -> np.ndarray | None:
        """Weights from the forest or linear map of the largest input set whose measurements are
        all given (with sex, the map that also takes sex and age: a missing age is the sex's mean);
        None when no input set is fully given."""
        out = self.regress_batch(kind, [targets], sex, [age])
        return None if out is None else out[0]

    def regress_batch(self, kind: str, targets: list[dict[str, float]], sex: str | None,
                      ages: list[float | None]) -> np.ndarray | None:
        """`regress` for requests that give the same measurements: one ONNX call, weights [n, K]."""
        for name, inputs in sorted(self.input_sets.items(), key=lambda kv: -len(kv[1])):
            if all(i in targets[0] for i in inputs):
                rows = np.array([[t[i] for i in inputs] for t in targets])
                if sex is None:
                    return self._regressors[f"{kind}:{name}"].predict(rows)
                mean_age = self.gaussians[sex].mean_age
                extra = [[float(sex == "male"), mean_age if a is None else a] for a in ages]
                return self._regressors[f"{kind}:{name}_{CONDITIONED}"].predict(np.hstack([rows, extra]))
        return None

    def conditional_start(self, targets: dict[str, float], sex: str | None = None,
                          age: float | None = None) -> np.ndarray:
        """E[w | the specified measurements (and age)] under the training samples' joint Gaussian:
        the sex's labelled samples when `sex` is given (age is their last measurement column)."""
        return self.conditional_starts([targets], sex, [age])[0]

    def conditional_starts(self, targets: list[dict[str, float]], sex: str | None,
                           ages: list[float | None]) -> np.ndarray:
        """`conditional_start` of requests that give the same measurements (all with an age, or
        none): starts [n, K]."""
        with_age = bool(sex) and ages[0] is not None
        mean_w, mean_m, gain = self._conditional_gain(tuple(targets[0]), sex, with_age)
        x = np.array([list(t.values()) + ([a] if with_age else []) for t, a in zip(targets, ages)])
        return mean_w + (x - mean_m) @ gain.T

    def _conditional_gain(self, names: tuple[str, ...], sex: str | None, with_age: bool):
        """(mean_w [K], mean_m [M], gain [K, M]) of a set of given measurements: a property of the
        set, not of the values, so it is solved once per set (requests repeat their sets)."""
        key = (names, sex, with_age)
        cached = self._gains.get(key)
        if cached is None:
            prefix = f"{sex}_" if sex else ""
            idx = [self.names.index(n) for n in names] + ([len(self.names)] if sex and with_age else [])
            cov_mm = self.stats[f"{prefix}cov_mm"][np.ix_(idx, idx)]
            gain = np.linalg.solve(cov_mm + 1e-9 * np.eye(len(idx)), self.stats[f"{prefix}cov_wm"][:, idx].T).T
            if len(self._gains) >= MAX_GAINS:  # bounded however many distinct sets clients send
                self._gains.clear()
            cached = self._gains[key] = (self.stats[f"{prefix}mean_w"], self.stats[f"{prefix}mean_m"][idx], gain)
        return cached

    def prior(self, sex: str | None = None, age: float | None = None) -> Prior:
        """The plausibility prior of a request: the sex's Gaussian (else the pooled one)
        conditioned on `age`; N(0, I) when neither is given."""
        if sex is None and age is None:
            return pooled_prior(self.k)
        return self.gaussians[sex or "pooled"].prior(sex or "pooled", age)

    def plausible(self, sex: str | None = None, age: float | None = None) -> Plausible:
        return Plausible(self.prior(sex, age), float(self.manifest["plausible_radius"]),
                         float(self.manifest["far_radius"]))

    def validate(self, targets: dict[str, float], sex: str | None = None, age: float | None = None) -> None:
        errors = self._condition_errors(sex, age)
        ranges = self.ranges
        for name, value in targets.items():
            if name not in ranges:
                errors.append({"field": f"measurements.{name}", "reason": "unknown measurement",
                               "allowed": self.names})
                continue
            lo, hi = ranges[name]
            if not lo <= value <= hi:  # a NaN compares False: refused, as an infinity is
                unit = self.measurements[name].unit
                errors.append({"field": f"measurements.{name}", "reason": f"{value} {unit} is outside the valid range",
                               "min": lo, "max": hi, "unit": unit})
        if errors:
            raise RequestError(errors)

    def _condition_errors(self, sex: str | None, age: float | None) -> list[dict]:
        errors = []
        if (sex is not None or age is not None) and not self.conditions:
            field = "sex" if sex is not None else "age"
            return [{"field": field, "reason": "this model was trained without sex and age labels"}]
        if sex is not None and sex not in SEXES:
            errors.append({"field": "sex", "reason": f"unknown sex {sex!r}", "allowed": list(SEXES)})
        if age is not None:
            lo, hi = self.conditions["age"]
            if not np.isfinite(age) or not lo <= age <= hi:
                errors.append({"field": "age", "reason": f"{age} years is outside the valid range",
                               "min": lo, "max": hi, "unit": "years"})
        return errors

    def solve(self, targets: dict[str, float], solver: str = "refine", validate: bool = True,
              sex: str | None = None, age: float | None = None) -> Solution:
        """Weights and the measured result for a request (validated against the ranges first,
        unless the caller evaluates held-out bodies that may lie in the outer percentiles)."""
        (out,) = self.solve_batch([(targets, sex, age)], solver, validate)
        if isinstance(out, RequestError):
            raise out
        return out

    def solve_batch(self, requests: list[tuple[dict[str, float], str | None, float | None]],
                    solver: str = "refine", validate: bool = True) -> list[Solution | RequestError]:
        """`solve` for many (targets, sex, age) requests, in order; a refused request is its
        RequestError in the list. Requests that give the same measurements, sex and age-or-not are
        solved together: one regression call and one batched refinement per group."""
        out: list[Solution | RequestError | None] = [None] * len(requests)
        groups: dict[tuple, list[int]] = {}
        for i, (targets, sex, age) in enumerate(requests):
            try:
                if validate:
                    self.validate(targets, sex, age)
            except RequestError as exc:
                out[i] = exc
                continue
            groups.setdefault((tuple(targets), sex, age is not None), []).append(i)
        for (names, sex, _), members in groups.items():
            for i, result in zip(members, self._solve_group([requests[i] for i in members], names, sex, solver)):
                out[i] = result
        return out

    def _solve_group(self, group: list, names: tuple[str, ...], sex: str | None,
                     solver: str) -> list[Solution] | list[RequestError]:
        targets, ages = [t for t, _, _ in group], [a for _, _, a in group]
        plausible = self.plausible(sex, ages[0])  # the conditional covariance is the same for every age
        means = self._prior_means(sex, ages)
        if solver == "refine":
            starts = self.regress_batch("forest", targets, sex, ages) if names else None
            if starts is None:
                starts = self.conditional_starts(targets, sex, ages) if names else means
            return refine_batch(self.reduced, targets, starts, plausible, means, max_iter=12 if names else 0)
        weights = self.regress_batch(solver, targets, sex, ages) if names else None
        if weights is None:
            needed = " or ".join(str(v) for v in self.input_sets.values())
            error = RequestError([{"field": "measurements", "reason": f"solver '{solver}' needs all of {needed}"}])
            return [error] * len(group)
        return refine_batch(self.reduced, targets, weights, plausible, means, max_iter=0)

    def _prior_means(self, sex: str | None, ages: list[float | None]) -> np.ndarray:
        """The prior mean of each request [n, K] (age shifts it; its covariance does not change)."""
        if sex is None and ages[0] is None:
            return np.zeros((len(ages), self.k))
        return self.gaussians[sex or POOLED].conditional_means(ages)

    def mean_values(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.stats["mean_body_m"])}
