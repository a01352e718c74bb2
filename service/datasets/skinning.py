"""Linear blend skinning for datasets: one sparse product per block of frames.

`service.assembly.animate.skin_vertices` blends each joint's 3x4 transform per vertex (a sparse
[V, J] product, then a per-vertex einsum with the rest position). Here the rest positions are
folded into the sparse matrix once per body, A[v, (j, b)] = w_vj * [v; 1]_b (4 entries a nonzero
influence, at most 16 a row), so a block of frames is the single product A @ M with
M [(j, b), (f, a)] the joints' transforms: measured 0.06 ms a frame against 1.0 ms for the
two-step form (one core, 13,380 vertices, 53 joints), which is what lets a worker annotate
thousands of frames a second.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from service.geometry import quat
from service.geometry.half import to_half

_CHUNK = 16  # frames per product: its [V, 48] result and the frame-major copy stay in cache


def rest_matrix(rest_vertices: np.ndarray, skin_joints: np.ndarray, skin_weights: np.ndarray,
                joint_count: int) -> sp.csr_matrix:
    """A [V, 4 J] float32 (see the module docstring) of one body's rest vertices [V, 3]. Its
    sparsity is the skin's, the same for every body (`_layout`), so only the values are new.
    Influences of weight 0 (a third of MakeHuman's, padding) are not stored: the product skips
    them, and its sums are unchanged, since adding an exact zero changes no float."""
    layout = _layout(np.ascontiguousarray(skin_joints), np.asarray(skin_weights) != 0, joint_count)
    homogeneous = np.concatenate([rest_vertices, np.ones((len(rest_vertices), 1))], axis=1)  # [V, 4]
    values = (np.asarray(skin_weights).ravel()[layout.weight] * homogeneous.ravel()[layout.point]).astype(np.float32)
    data = values if layout.starts is None else np.add.reduceat(values, layout.starts)
    return sp.csr_matrix((data, layout.indices, layout.indptr), shape=(len(rest_vertices), joint_count * 4))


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
        layout = _Layout(v * influences + k, v * 4 + b, starts, columns[first].astype(np.int32), indptr.astype(np.int32))
        _LAYOUTS.clear()
        _LAYOUTS[key] = layout
    return layout


_LAYOUTS: dict[tuple, _Layout] = {}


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
