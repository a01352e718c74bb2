"""Linear blend skinning of a few rest points on a posed rig, as one matrix product per clip.

A point's skinned position is `sum_b w_b (R_b (p - rest_b) + pos_b)`: with the rows of each bone
`b` laid out as `[R_b | pos_b]` (3 x 4) and the point as the stacked `w_b [p - rest_b, 1]` (4B),
every point of every frame is `matrices [F*3, 4B] @ blend [4B, N]`. The blend depends only on the
body (`blend_of`), the matrices only on the pose (`skin_matrices`), so callers that skin the same
points on several frame sets, or several point sets on the same frames, build each once.
"""

from __future__ import annotations

import numpy as np

__all__ = ["used_bones", "blend_of", "skin_matrices", "skin_points"]


def used_bones(weights: np.ndarray) -> np.ndarray:
    """The joints [B] that carry weight for some point of dense `weights` [N, J]."""
    return np.flatnonzero(weights.any(axis=0))


def blend_of(points: np.ndarray, weights: np.ndarray, rest: np.ndarray, used: np.ndarray) -> np.ndarray:
    """Blend matrix [4B, N] of rest `points` [N, 3] with dense `weights` [N, J] over bones `used`."""
    w = weights[:, used]
    local = np.concatenate([points[:, None] - rest[used][None], np.ones((len(points), len(used), 1))], axis=2)
    return np.ascontiguousarray((w[..., None] * local).transpose(1, 2, 0).reshape(4 * len(used), len(points)))


def skin_matrices(world: np.ndarray, positions: np.ndarray, used: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    """Rows [F*3, 4B] (`[R_b | pos_b]` of the bones `used`, per frame and axis) for `blend_of`, the
    rotation entries written straight into place (the layout costs more than the arithmetic)."""
    frames = len(world)
    q = np.take(world, used, axis=1)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.empty((frames, 3, len(used), 4), dtype=dtype)
    m[:, 0, :, 0] = 1 - 2 * (y * y + z * z)
    m[:, 0, :, 1] = 2 * (x * y - z * w)
    m[:, 0, :, 2] = 2 * (x * z + y * w)
    m[:, 1, :, 0] = 2 * (x * y + z * w)
    m[:, 1, :, 1] = 1 - 2 * (x * x + z * z)
    m[:, 1, :, 2] = 2 * (y * z - x * w)
    m[:, 2, :, 0] = 2 * (x * z - y * w)
    m[:, 2, :, 1] = 2 * (y * z + x * w)
    m[:, 2, :, 2] = 1 - 2 * (x * x + y * y)
    m[..., 3] = np.take(positions, used, axis=1).transpose(0, 2, 1)
    return m.reshape(frames * 3, 4 * len(used))


def skin_points(points: np.ndarray, weights: np.ndarray, rest: np.ndarray, world: np.ndarray,
                positions: np.ndarray) -> np.ndarray:
    """Linear-blend-skinned positions [F, N, 3] of rest `points` [N, 3] with dense `weights` [N, J]."""
    used = used_bones(weights)
    out = skin_matrices(world, positions, used) @ blend_of(points, weights, rest, used)
    return out.reshape(len(world), 3, len(points)).transpose(0, 2, 1)
