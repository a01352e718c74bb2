"""The PCA shape space's decoder, shared by the trainer and the served model."""

from __future__ import annotations

import numpy as np


def decode_bodies(mean: np.ndarray, basis: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Bodies [..., V, 3] from weights [..., K]: `mean` [V*3] plus `weights @ basis` ([K, V*3],
    components already scaled by their SD, so weights are in SD units)."""
    flat = mean + weights @ basis
    return flat.reshape(*weights.shape[:-1], -1, 3)


__all__ = ["decode_bodies"]
