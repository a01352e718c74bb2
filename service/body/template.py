"""The hm08 template topology: body triangles, UV-seam split for glTF, joint cubes, body segments."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from service.body.assets import BODY_VERTEX_COUNT, Assets, load_assets


@dataclass(frozen=True)
class Template:
    """Topology shared by every body of a model (registered meshes keep vertex order)."""

    base_vertices: np.ndarray  # [19158, 3] metres, MakeHuman base mesh (origin near the groin)
    triangles: np.ndarray  # [T, 3] int32 over the 13,380 body vertices, outward (counter-clockwise)
    quads: np.ndarray  # [Q, 4] int32 body quads as in the OBJ
    split_vertex: np.ndarray  # [S] int32: original vertex of each (vertex, UV) pair
    split_uv: np.ndarray  # [S, 2] float32 glTF UVs (v flipped: origin top-left)
    split_triangles: np.ndarray  # [T, 3] int32 triangles over the split vertices
    joint_groups: dict[str, np.ndarray]  # joint cube name -> its 8 vertex indices
    segments: np.ndarray  # [13380] dominant game_engine bone of each body vertex
    segment_names: tuple[str, ...]
    nipples: np.ndarray  # [2] nipple-tip vertices (the bust points), left and right

    @property
    def body_vertex_count(self) -> int:
        return BODY_VERTEX_COUNT

    def segment_mask(self, *bones: str) -> np.ndarray:
        """Body vertices whose dominant skinning bone is one of `bones`."""
        ids = [self.segment_names.index(b) for b in bones]
        return np.isin(self.segments, ids)


def _split_uv_seams(quads: np.ndarray, quad_uvs: np.ndarray, uvs: np.ndarray):
    """One glTF vertex per distinct (vertex, UV) pair, since glTF has a single index per corner."""
    tri_corner = np.array([[0, 1, 2], [0, 2, 3]])
    tv = quads[:, tri_corner].reshape(-1, 3)
    tu = quad_uvs[:, tri_corner].reshape(-1, 3)
    pairs = np.stack([tv.ravel(), tu.ravel()], axis=1)
    unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
    split_uv = uvs[unique[:, 1]].astype(np.float32)
    split_uv[:, 1] = 1.0 - split_uv[:, 1]
    return tv.astype(np.int32), unique[:, 0].astype(np.int32), split_uv, inverse.reshape(-1, 3).astype(np.int32)


def _segments(assets: Assets) -> tuple[np.ndarray, tuple[str, ...]]:
    """Dominant bone of every body vertex in the game_engine rig (used to pick measurement rings)."""
    bones = tuple(str(b) for b in assets["weights_game_engine_bones"])
    w = np.zeros((BODY_VERTEX_COUNT, len(bones)))
    v, b, wt = (assets[f"weights_game_engine_{k}"] for k in ("vertex", "bone", "weight"))
    keep = v < BODY_VERTEX_COUNT
    np.add.at(w, (v[keep], b[keep]), wt[keep])
    return np.argmax(w, axis=1).astype(np.int16), bones


def build_template(assets: Assets) -> Template:
    quads = assets["body_quads"]
    triangles, split_vertex, split_uv, split_triangles = _split_uv_seams(quads, assets["body_quad_uvs"], assets["uvs"])
    names, offsets, members = (assets[k] for k in ("joint_group_names", "joint_group_offsets", "joint_group_vertices"))
    groups = {str(n): members[offsets[i] : offsets[i + 1]] for i, n in enumerate(names)}
    segments, segment_names = _segments(assets)
    return Template(
        base_vertices=assets.base_vertices(),
        triangles=triangles,
        quads=quads,
        split_vertex=split_vertex,
        split_uv=split_uv,
        split_triangles=split_triangles,
        joint_groups=groups,
        segments=segments,
        segment_names=segment_names,
        nipples=assets["landmark_nipples"],
    )


@lru_cache(maxsize=1)
def load_template() -> Template:
    return build_template(load_assets())
