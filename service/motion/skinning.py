"""Linear blend skinning as matrix products: of a few rest points per clip (`skin_points`), and of
whole meshes per block of frames (`rest_matrix`, `transform_columns`).

A point's skinned position is `sum_b w_b (R_b (p - rest_b) + pos_b)`: with the rows of each bone
`b` laid out as `[R_b | pos_b]` (3 x 4) and the point as the stacked `w_b [p - rest_b, 1]` (4B),
every point of every frame is `matrices [F*3, 4B] @ blend [4B, N]`. The blend depends only on the
body (`blend_of`), the matrices only on the pose (`skin_matrices`), so callers that skin the same
points on several frame sets, or several point sets on the same frames, build each once.

A whole mesh's skin is sparse (a vertex has at most 4 influences): `rest_matrix` folds the rest
vertices into a sparse [V, 4J] matrix once per body, and a block of frames is the one product of
it with the joints' transforms as columns (`transform_columns`): 0.06-0.07 ms a frame against 1.0
ms for blending each vertex's transform first (one core, 13,380 vertices, 53 joints).
"""

from __future__ import annotations

import hashlib
import threading
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from service.geometry import quat

__all__ = ["used_bones", "blend_of", "skin_matrices", "skin_points", "rest_matrix", "transform_columns"]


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


def rest_matrix(rest_vertices: np.ndarray, skin_joints: np.ndarray, skin_weights: np.ndarray,
                joint_count: int, dtype: type = np.float32) -> sp.csr_matrix:
    """A [V, 4 J] of one body's rest vertices [V, 3] and skin (joints and weights [V, K]):
    A[v, (j, b)] = w_vj * [v; 1]_b, so that the skinned vertices of a block of frames are the one
    product A @ M, M [(j, b), (f, a)] the joints' 3x4 transforms `[R | p - R h]`. Its
    sparsity is the skin's, the same for every body (`_layout`), so only the values are new.
    Influences of weight 0 (a third of MakeHuman's, padding) are not stored: the product skips
    them, and its sums are unchanged, since adding an exact zero changes no float."""
    layout = _layout(np.ascontiguousarray(skin_joints), np.asarray(skin_weights) != 0, joint_count)
    homogeneous = np.concatenate([rest_vertices, np.ones((len(rest_vertices), 1))], axis=1)  # [V, 4]
    values = (np.asarray(skin_weights).ravel()[layout.weight] * homogeneous.ravel()[layout.point]).astype(dtype)
    data = values if layout.starts is None else np.add.reduceat(values, layout.starts)
    return sp.csr_matrix((data, layout.indices, layout.indptr), shape=(len(rest_vertices), joint_count * 4))


def transform_columns(world_rotations: np.ndarray, positions: np.ndarray, rest_heads: np.ndarray,
                      dtype: type) -> np.ndarray:
    """The joints' transforms `[R | p - R h]` of frames [F] as `rest_matrix`'s right-hand side,
    [(j, b), F, a] (reshaped to [4J, F*3] for the product), from world rotations [F, J, 4] (xyzw,
    from the bind pose), head positions [F, J, 3] and rest heads [J, 3]."""
    r = quat.to_matrix(world_rotations).astype(dtype)  # [F, J, 3, 3]
    t = (positions - np.einsum("fjab,jb->fja", r, rest_heads)).astype(dtype)
    m = np.concatenate([r, t[..., None]], axis=-1)  # [F, J, 3, 4]
    frames, joints = m.shape[:2]
    return np.ascontiguousarray(m.transpose(1, 3, 0, 2)).reshape(joints * 4, frames, 3)


@dataclass(frozen=True)
class _Layout:
    weight: np.ndarray  # [E] index into the skin weights [V*K] of each entry, in CSR order
    point: np.ndarray  # [E] index into the homogeneous rest points [V*4]
    starts: np.ndarray | None  # [nnz] first entry of each stored element (None: no joint repeats in a row)
    indices: np.ndarray  # [nnz] columns
    indptr: np.ndarray  # [V + 1]


def _layout(skin_joints: np.ndarray, used: np.ndarray, joint_count: int) -> _Layout:
    """The CSR structure of `rest_matrix` for a skin's joints [V, K] and nonzero weights [V, K],
    kept by content (a dataset has one skin); entries of a joint repeated in a row share one element."""
    key = (hashlib.blake2b(skin_joints.tobytes() + np.packbits(used).tobytes(), digest_size=16).digest(),
           skin_joints.shape, joint_count)
    with _LAYOUTS_LOCK:
        layout = _LAYOUTS.get(key)
    if layout is None:
        count_v, influences = skin_joints.shape
        v, k = np.nonzero(used)
        v, k, b = np.repeat(v, 4), np.repeat(k, 4), np.tile(np.arange(4), len(v))
        columns = skin_joints[v, k].astype(np.int64) * 4 + b
        order = np.lexsort((columns, v))
        v, k, b, columns = v[order], k[order], b[order], columns[order]
        first = np.r_[True, (v[1:] != v[:-1]) | (columns[1:] != columns[:-1])]
        starts = None if first.all() else np.flatnonzero(first)
        indptr = np.searchsorted(v[first], np.arange(count_v + 1))
        layout = _Layout(v * influences + k, v * 4 + b, starts, columns[first].astype(np.int32),
                         indptr.astype(np.int32))
        with _LAYOUTS_LOCK:
            if len(_LAYOUTS) >= 4:  # a process serving several rigs keeps each one's
                _LAYOUTS.pop(next(iter(_LAYOUTS)))
            _LAYOUTS[key] = layout
    return layout


_LAYOUTS: dict[tuple, _Layout] = {}
_LAYOUTS_LOCK = threading.Lock()  # an API process skins in several threads
