"""Static body GLBs straight from PCA weights: the serving hot path of `POST /bodies`.

`body_glb` takes decoded vertices [19158, 3]; a server making a fresh body per request pays for
decoding helpers and joint cubes it never emits, then gathers the body to glTF's split (UV seam)
order twice (positions and normals), then places the joints from the decoded cubes. Everything
here is linear in the weights up to the normals, so `ShapeGlb` precomputes, once per (model, rig):

* the basis restricted to the split vertices, in split order and float32 (positions come out of
  one product already in glTF order; 25 % fewer columns than the full decode);
* the body quads re-indexed to split vertices and the vertex-face incidence gathered to split rows,
  so the smoothed normals come out in split order too (each split copy sums the faces around its
  original vertex: normals stay smooth across seams, as in `body_mesh`);
* the joint heads as an affine map of the weights ([K, J, 3]).

Measured on this 2-core machine (one thread, default model): 0.8 ms per GLB from weights against
1.4 ms for `decode_f32` + `body_glb`. Tests check both paths give the same GLB within float32
rounding.
"""

from __future__ import annotations

import numpy as np

from service.assembly.body_glb import _body_incidence, _template, vertex_normals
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
        self._mean = np.ascontiguousarray(mean3[split].reshape(-1), dtype=np.float32)
        self._basis = np.ascontiguousarray(basis3[:, split].reshape(k, -1), dtype=np.float32)
        self._heads0 = self.rig.heads(mean3)  # [J, 3]: heads are linear in the vertices
        self._heads = self.rig.heads(basis3).reshape(k, -1)  # [K, J*3] (floor rows are 0)
        first = np.zeros(TOTAL_VERTEX_COUNT, dtype=np.int64)
        first[split[::-1]] = np.arange(len(split))[::-1]  # the first split copy of each vertex
        self._quads = first[template.quads].astype(np.int32)
        self._incidence = _body_incidence()[split]  # [S, F]: split rows, original faces
        self._glb = _template(self.rig)

    def arrays(self, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions [S, 3] float32, unit normals [S, 3] float32, joint heads [J, 3]) of weights [K]."""
        w = np.asarray(weights, dtype=np.float64)
        positions = (self._mean + w.astype(np.float32) @ self._basis).reshape(-1, 3)
        normals = vertex_normals(positions, self._quads, self._incidence)
        heads = (self._heads0.reshape(-1) + w @ self._heads).reshape(-1, 3)
        return positions, normals, heads

    def glb(self, weights: np.ndarray, extras: dict | None = None) -> bytes:
        """The static rigged GLB of weights [K], byte for byte the structure `body_glb` writes."""
        positions, normals, heads = self.arrays(weights)
        return self._glb.render(positions, normals, heads, extras)
