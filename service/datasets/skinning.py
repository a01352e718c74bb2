"""Linear blend skinning for datasets: one sparse product per block of frames.

`service.assembly.animate.skin_vertices` blends each joint's 3x4 transform per vertex (a sparse
[V, J] product, then a per-vertex einsum with the rest position). Here the rest positions are
folded into the sparse matrix once per body, A[v, (j, b)] = w_vj * [v; 1]_b (16 non-zeros a row),
so a block of frames is the single product A @ M with M [(j, b), (f, a)] the joints' transforms:
measured 0.06 ms a frame against 1.0 ms for the two-step form (one core, 13,380 vertices, 53
joints), which is what lets a worker annotate thousands of frames a second.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from service.geometry import quat
from service.geometry.half import to_half

_CHUNK = 16  # frames per product: its [V, 48] result and the frame-major copy stay in cache


def rest_matrix(rest_vertices: np.ndarray, skin_joints: np.ndarray, skin_weights: np.ndarray,
                joint_count: int) -> sp.csr_matrix:
    """A [V, 4 J] float32 (see the module docstring) of one body's rest vertices [V, 3]."""
    count_v, influences = skin_joints.shape
    homogeneous = np.concatenate([rest_vertices, np.ones((count_v, 1))], axis=1)  # [V, 4]
    values = skin_weights[:, :, None] * homogeneous[:, None, :]  # [V, K, 4]
    columns = skin_joints[:, :, None] * 4 + np.arange(4)  # [V, K, 4]
    rows = np.repeat(np.arange(count_v), influences * 4)
    a = sp.csr_matrix((values.ravel().astype(np.float32), (rows, columns.ravel())), shape=(count_v, joint_count * 4))
    a.sum_duplicates()
    return a


def skin(a: sp.csr_matrix, rest_heads: np.ndarray, world_rotations: np.ndarray, positions: np.ndarray,
         dtype: str = "float32") -> np.ndarray:
    """Skinned vertices [F, V, 3] of `F` frames given each joint's world rotation [F, J, 4] (xyzw,
    from the bind pose) and head position [F, J, 3]. Per block of `_CHUNK` frames: one product,
    its vertex-major result moved frame-major as 12-byte (x, y, z) items (a plain transpose copies
    single floats at 3x the time), then cast in cache
    (float16: `service.geometry.half`, numpy's cast is 40x slower)."""
    r = quat.to_matrix(world_rotations).astype(np.float32)  # [F, J, 3, 3]
    t = (positions - np.einsum("fjab,jb->fja", r, rest_heads)).astype(np.float32)
    m = np.concatenate([r, t[..., None]], axis=-1)  # [F, J, 3, 4]
    frames, joints = m.shape[:2]
    columns = np.ascontiguousarray(m.transpose(1, 3, 0, 2)).reshape(joints * 4, frames, 3)  # [(j, b), f, a]
    out = np.empty((frames, a.shape[0], 3), dtype=dtype)
    block = np.empty((min(_CHUNK, frames), a.shape[0], 3), dtype=np.float32)
    for lo in range(0, frames, _CHUNK):
        hi = min(lo + _CHUNK, frames)
        product = a @ columns[:, lo:hi].reshape(joints * 4, -1)  # [V, (f, a)] float32
        frame_major = block[: hi - lo]
        frame_major.view("V12")[..., 0] = product.view("V12").T
        if out.dtype == np.float16:
            to_half(frame_major, out[lo:hi])
        else:
            out[lo:hi] = frame_major
    return out


__all__ = ["rest_matrix", "skin"]
