"""Linear blend skinning for datasets: one sparse product per block of frames, in float32.

The formulation is `service.motion.skinning`'s (the rest vertices folded into a sparse [V, 4J]
matrix once per body, `rest_matrix`; a block of frames is its product with the joints'
transforms, `transform_columns`): 0.06 ms a frame against 1.0 ms for blending each vertex's
transform first (one core, 13,380 vertices, 53 joints), which is what lets a worker annotate
thousands of frames a second. Here it is specialised for the shards: float32 products in blocks
that stay in cache, moved frame-major and cast to float16 there.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from service.geometry.half import to_half
from service.motion.skinning import transform_columns

_CHUNK = 16  # frames per product: its [V, 48] result and the frame-major copy stay in cache


def skin(a: sp.csr_matrix, rest_heads: np.ndarray, world_rotations: np.ndarray, positions: np.ndarray,
         dtype: str = "float32") -> np.ndarray:
    """Skinned vertices [F, V, 3] of `F` frames given each joint's world rotation [F, J, 4] (xyzw,
    from the bind pose) and head position [F, J, 3]. Per block of `_CHUNK` frames: one product,
    its vertex-major result moved frame-major as 12-byte (x, y, z) items (a plain transpose copies
    single floats at 3x the time), then cast in cache
    (float16: `service.geometry.half`, numpy's cast is 40x slower)."""
    columns = transform_columns(world_rotations, positions, rest_heads, np.float32)  # [(j, b), f, a]
    joints, frames = columns.shape[0] // 4, columns.shape[1]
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


__all__ = ["skin"]
