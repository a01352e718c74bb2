"""Static body GLBs straight from PCA weights: the serving hot path of `POST /bodies`.

`body_glb` takes decoded vertices [19158, 3]; a server making a fresh body per request pays for
decoding helpers and joint cubes it never emits, then gathers the body to glTF's split (UV seam)
order twice (positions and normals), then places the joints from the decoded cubes. Everything
here is linear in the weights up to the normals, so `ShapeGlb` precomputes, once per (model, rig):

* the basis restricted to the split vertices, in split order and float32 (positions come out of
  one product already in glTF order; 25 % fewer columns than the full decode);
* the body quads re-indexed to split vertices and the faces around each vertex (`face_table`)
  gathered to split rows, so the smoothed normals come out in split order too (each split copy sums the faces around its
  original vertex: normals stay smooth across seams, as in `body_mesh`);
* the joint heads as an affine map of the weights ([K, J, 3]).

Measured on this 2-core machine (one thread, default model, best of repeats): 1.0 ms per GLB from
weights against 1.2-1.4 ms for `decode_f32` + `body_glb`. Tests check both paths give the same GLB
within float32 rounding.
"""

from __future__ import annotations

import numpy as np

from service.assembly.body_glb import _body_incidence, _template, face_table, normals_of_columns
from service.body.assets import TOTAL_VERTEX_COUNT
from service.body.template import load_template
from service.rig.rig import Rig, load_rig

__all__ = ["ShapeGlb"]


class ShapeGlb:
    """GLBs of one shape space (mean [V*3], basis [K, V*3], metres) rigged with one rig."""

    def __init__(self, mean: np.ndarray, basis: np.ndarray, rig: str | Rig = "game_engine"):
        self.rig = rig if isinstance(rig, Rig) else load_rig(rig)
        template = load_template()
        split = template.split_vertex
        k = basis.shape[0]
        mean3, basis3 = mean.reshape(TOTAL_VERTEX_COUNT, 3), basis.reshape(k, TOTAL_VERTEX_COUNT, 3)
        # Decoded as columns [3, S] (x, y, z rows): the normals gather per axis from contiguous rows.
        self._mean = np.ascontiguousarray(mean3[split].T.reshape(-1), dtype=np.float32)
        self._basis = np.ascontiguousarray(basis3[:, split].transpose(0, 2, 1).reshape(k, -1), dtype=np.float32)
        self._heads0 = self.rig.heads(mean3)  # [J, 3]: heads are linear in the vertices
        self._heads = self.rig.heads(basis3).reshape(k, -1)  # [K, J*3] (floor rows are 0)
        first = np.zeros(TOTAL_VERTEX_COUNT, dtype=np.int64)
        first[split[::-1]] = np.arange(len(split))[::-1]  # the first split copy of each vertex
        self._faces_t = np.ascontiguousarray(first[template.quads].T, dtype=np.intp)  # [4, F] split indices
        self._faces_around = face_table(_body_incidence()[split])  # split rows, original faces
        self._glb = _template(self.rig)

    def columns(self, weights: np.ndarray) -> np.ndarray:
        """Vertex positions [3, S] float32 (x, y, z rows, split order) of weights [K]."""
        columns = np.asarray(weights).astype(np.float32) @ self._basis
        columns += self._mean  # in place: one pass over the body less
        return columns.reshape(3, -1)

    def normals(self, columns: np.ndarray) -> np.ndarray:
        """Unit smoothed normals [3, S] float32 of positions [3, S]."""
        return normals_of_columns(columns, self._faces_t, self._faces_around)

    def heads(self, weights: np.ndarray) -> np.ndarray:
        """Joint heads [J, 3] (metres) of weights [K]."""
        return (self._heads0.reshape(-1) + np.asarray(weights, dtype=np.float64) @ self._heads).reshape(-1, 3)

    def arrays(self, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions [S, 3], unit normals [S, 3], joint heads [J, 3]) of weights [K]."""
        columns = self.columns(weights)
        return columns.T, self.normals(columns).T, self.heads(weights)

    def render(self, columns: np.ndarray, normals: np.ndarray, heads: np.ndarray, extras: dict | None) -> bytearray:
        """The GLB of positions and normals [3, S] and joint heads [J, 3]."""
        return self._glb.render(columns.T, normals.T, heads, extras)

    def glb(self, weights: np.ndarray, extras: dict | None = None) -> bytearray:
        """The static rigged GLB of weights [K], byte for byte the structure `body_glb` writes."""
        columns = self.columns(weights)
        return self.render(columns, self.normals(columns), self.heads(weights), extras)
