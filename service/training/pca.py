"""PCA shape space over registered bodies: mean, orthonormal components, per-component SD."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.body.shape import decode_bodies


@dataclass(frozen=True)
class ShapeSpace:
    """Bodies are `mean + (weights * sd) @ components`: weights are in units of SD (so a Mahalanobis
    prior is a plain norm and "3 sigma" is a box of half-width 3)."""

    mean: np.ndarray  # [V*3] float32 metres
    components: np.ndarray  # [C, V*3] float32, orthonormal rows
    sd: np.ndarray  # [C] float32 metres
    explained_variance_ratio: np.ndarray  # [C]

    @property
    def vertex_count(self) -> int:
        return self.mean.size // 3

    def decode(self, weights: np.ndarray, k: int | None = None) -> np.ndarray:
        """[..., V, 3] float64 bodies from weights [..., K] (the first K components)."""
        k = weights.shape[-1] if k is None else k
        basis = self.components[:k].astype(np.float64) * self.sd[:k, None]
        return decode_bodies(self.mean.astype(np.float64), basis, weights)

    def encode(self, vertices: np.ndarray, k: int | None = None) -> np.ndarray:
        """Weights [..., K] (SD units) of bodies [..., V, 3]."""
        flat = vertices.reshape(*vertices.shape[:-2], -1) - self.mean.astype(np.float64)
        comps = self.components if k is None else self.components[:k]
        return (flat @ comps.T.astype(np.float64)) / self.sd[: comps.shape[0]]

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean, "components": self.components, "sd": self.sd,
                "explained_variance_ratio": self.explained_variance_ratio}

    @classmethod
    def from_arrays(cls, a) -> "ShapeSpace":
        return cls(np.asarray(a["mean"]), np.asarray(a["components"]), np.asarray(a["sd"]),
                   np.asarray(a["explained_variance_ratio"]))


def fit_pca(bodies: np.ndarray) -> ShapeSpace:
    """SVD of the centred bodies [N, V, 3] in float64; every non-degenerate component is kept."""
    n = bodies.shape[0]
    flat = bodies.reshape(n, -1).astype(np.float64)
    mean = flat.mean(axis=0)
    # The Gram-matrix route (N x N eigenproblem) is several times faster than an SVD of N x 3V here.
    centred = flat - mean
    gram = centred @ centred.T
    evals, evecs = np.linalg.eigh(gram)
    order = np.argsort(evals)[::-1]
    evals, evecs = evals[order], evecs[:, order]
    keep = evals > evals[0] * 1e-12
    evals, evecs = evals[keep], evecs[:, keep]
    components = (evecs.T @ centred) / np.sqrt(evals)[:, None]
    sd = np.sqrt(evals / max(n - 1, 1))
    return ShapeSpace(
        mean=mean.astype(np.float32),
        components=components.astype(np.float32),
        sd=sd.astype(np.float32),
        explained_variance_ratio=evals / evals.sum(),
    )
