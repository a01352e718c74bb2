"""A registered body as a skinned glTF: mesh split at UV seams, smooth normals, fitted rig.

`body_mesh` builds the `SkinnedMesh` (vectorised numpy, a few milliseconds) and `body_glb`
encodes it: static bodies by patching the rig's prepared GLB template (`service.gltf.patch`),
animated ones with `service.gltf.write_glb`. Only the 13,380 body vertices are emitted (helpers and
joint cubes are dropped); the joint cubes still place the skeleton, via `Rig.heads`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from service.body.assets import BODY_VERTEX_COUNT, TOTAL_VERTEX_COUNT
from service.body.template import load_template
from service.gltf.patch import SkinnedGlbTemplate
from service.gltf.writer import SKIN_TONE, Animation, SkinnedMesh, write_glb
from service.rig.rig import Rig, load_rig
from service.rig.shoulders import corrected_weights

__all__ = ["body_mesh", "body_glb", "vertex_normals", "normals_of_columns", "incidence_matrix", "face_table", "FaceTable"]


def incidence_matrix(faces: np.ndarray, vertex_count: int) -> sp.csr_matrix:
    """Sparse [V, F] vertex-face incidence (which faces each vertex's normal sums)."""
    faces = np.asarray(faces)
    columns = np.repeat(np.arange(len(faces)), faces.shape[1])
    return sp.csr_matrix((np.ones(faces.size, dtype=np.float32), (faces.ravel(), columns)),
                         shape=(vertex_count, len(faces)))


@dataclass(frozen=True)
class FaceTable:
    """The faces around each vertex, for summing face normals with gathers instead of a sparse
    product: the first `width` of each vertex as a [width, V] table of face indices (a vertex with
    fewer points at face F, a zero area appended to the F faces), the rest as layers of (vertex,
    face) pairs, each naming a vertex at most once (so a layer is one fancy-indexed add; np.add.at
    took 1.2x as long for the body's 168 pairs). Almost every body vertex has 4 quads (170 have 3,
    168 have 5): the table's gathers read no sparse data array and take 3 % less of a served GLB
    than the product (measured)."""

    first: np.ndarray  # [width, V] intp
    rest: tuple[tuple[np.ndarray, np.ndarray], ...]  # per layer: vertices [E] (distinct), faces [E]
    face_count: int


def face_table(incidence: sp.csr_matrix) -> FaceTable:
    """The `FaceTable` of a [V, F] incidence, as wide as its most common vertex valence."""
    incidence = incidence.tocsr()
    incidence.sort_indices()
    vertices, faces = incidence.shape
    times = np.rint(incidence.data).astype(np.intp)  # a face naming a vertex twice counts twice
    rows = np.repeat(np.repeat(np.arange(vertices), np.diff(incidence.indptr)), times)
    columns = np.repeat(incidence.indices, times).astype(np.intp)
    counts = np.bincount(rows, minlength=vertices)
    width = int(np.argmax(np.bincount(counts)))
    slot = np.arange(len(rows)) - np.repeat(np.cumsum(counts) - counts, counts)  # position in its row
    first = np.full((width, vertices), faces, dtype=np.intp)
    kept = slot < width
    first[slot[kept], rows[kept]] = columns[kept]
    layers = tuple((rows[slot == s], columns[slot == s]) for s in range(width, int(slot.max(initial=0)) + 1))
    return FaceTable(first, layers, faces)


@lru_cache(maxsize=1)
def _body_incidence() -> sp.csr_matrix:
    return incidence_matrix(load_template().quads, BODY_VERTEX_COUNT)


@lru_cache(maxsize=1)
def _body_face_table() -> FaceTable:
    return face_table(_body_incidence())


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, table: FaceTable | None = None) -> np.ndarray:
    """Unit area-weighted vertex normals [V, 3] of a triangle [F, 3] or quad [F, 4] mesh: the sum of
    the vector areas of the faces around each vertex (a quad's is half the cross product of its
    diagonals; the body's 13,378 quads take half the work of its 26,756 triangles). A vertex whose
    faces cancel out gets +Y rather than NaN. `table` (`face_table` of `incidence_matrix`) skips
    rebuilding it."""
    faces = np.asarray(faces)
    # float32 gathers: normals are written as float32 anyway, and this halves the memory traffic.
    columns = np.ascontiguousarray(np.asarray(vertices, dtype=np.float32).T)  # [3, V]: per-axis gathers
    if faces.size and (faces.min() < 0 or faces.max() >= columns.shape[1]):
        raise ValueError(f"faces index vertices outside 0..{columns.shape[1] - 1}")
    if table is None:
        table = face_table(incidence_matrix(faces, columns.shape[1]))
    return normals_of_columns(columns, np.ascontiguousarray(faces.T, dtype=np.intp), table).T


def normals_of_columns(columns: np.ndarray, faces_t: np.ndarray, table: FaceTable) -> np.ndarray:
    """`vertex_normals` on vertex columns [3, V] float32, faces transposed [3 or 4, F] (intp: no
    conversion per call; in range, not checked here) and their `FaceTable`: unit normals [3, V].
    The hot path's form (the server keeps `faces_t` and takes the columns as they are decoded)."""
    # One corner at a time (mode="wrap" skips the bounds check: the indices are the mesh's own, in
    # range; 20 % less time than the default): a [3, corners, F] gather and a [3, width, V] one
    # would keep 1 MB more in cache per body, and a served GLB's decode needs its basis to stay
    # there (the decode takes 3x as long once 8 MB have passed through the cache since).
    (u1, u0), (v1, v0) = ((2, 0), (3, 1)) if faces_t.shape[0] == 4 else ((1, 0), (2, 0))
    u = columns.take(faces_t[u1], axis=1, mode="wrap")
    u -= columns.take(faces_t[u0], axis=1, mode="wrap")
    v = columns.take(faces_t[v1], axis=1, mode="wrap")
    v -= columns.take(faces_t[v0], axis=1, mode="wrap")
    faces = table.face_count
    areas = np.empty((3, faces + 1), dtype=u.dtype)  # [3, F + 1]: the cross products, then a zero face
    areas[:, faces] = 0.0
    for axis in range(3):
        a, b = (axis + 1) % 3, (axis + 2) % 3
        np.multiply(u[a], v[b], out=areas[axis, :faces])
        areas[axis, :faces] -= u[b] * v[a]
    normals = areas.take(table.first[0], axis=1, mode="wrap")
    if len(table.first) > 1:
        face = np.empty_like(normals)
        for k in range(1, len(table.first)):
            normals += areas.take(table.first[k], axis=1, mode="wrap", out=face)
    for rows, extra in table.rest:
        normals[:, rows] += areas[:, extra]
    length = np.sqrt(np.einsum("av,av->v", normals, normals))
    degenerate = length <= 1e-12
    normals /= np.maximum(length, 1e-30, out=length)
    if degenerate.any():
        normals[:, degenerate] = np.array([[0.0], [1.0], [0.0]], dtype=normals.dtype)
    return normals


@lru_cache(maxsize=None)
def _split_skin(rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    """The rig's influences (shoulder-corrected, `service.rig.shoulders`) gathered to the glTF
    (split) vertices, computed once per rig."""
    template = load_template()
    skin_joints, skin_weights = corrected_weights(rig)
    joints = np.ascontiguousarray(skin_joints[template.split_vertex])
    weights = np.ascontiguousarray(skin_weights[template.split_vertex])
    joints.setflags(write=False)
    weights.setflags(write=False)
    return joints, weights


def _rig(rig: str | Rig) -> Rig:
    return rig if isinstance(rig, Rig) else load_rig(rig)


def body_mesh(vertices: np.ndarray, rig: str | Rig = "game_engine", name: str = "body") -> SkinnedMesh:
    """The skinned body mesh of `vertices` [19158, 3] (metres, Y up, facing +Z, feet at y = 0).

    14,517 glTF vertices (the body split at UV seams), normals smoothed across seams, the rig's
    joints placed from this body's joint cubes, and its 4-influence skin weights.
    """
    vertices = np.asarray(vertices)
    if vertices.shape != (TOTAL_VERTEX_COUNT, 3):
        raise ValueError(f"vertices must be [{TOTAL_VERTEX_COUNT}, 3], got {vertices.shape}")
    if not np.all(np.isfinite(vertices)):
        raise ValueError("vertices contain non-finite values")
    template = load_template()
    rig = _rig(rig)
    body = vertices[:BODY_VERTEX_COUNT]
    normals = vertex_normals(body, template.quads, _body_face_table())
    split = template.split_vertex
    joints, weights = _split_skin(rig)
    return SkinnedMesh(
        positions=body.take(split, axis=0).astype(np.float32, copy=False),  # take: 6x faster than [split]
        normals=normals.take(split, axis=0),
        uvs=template.split_uv,
        indices=template.split_triangles,
        joint_names=list(rig.bones),
        parents=np.asarray(rig.parents),
        joint_positions=rig.heads(vertices),
        skin_joints=joints,
        skin_weights=weights,
        base_color=SKIN_TONE,
        name=name,
    )


def body_glb(
    vertices: np.ndarray,
    rig: str | Rig = "game_engine",
    extras: dict | None = None,
    animation: Animation | None = None,
) -> bytes | bytearray:
    """GLB bytes of the skinned body (optionally with one animation clip and scene `extras`).

    Deterministic: the same body, rig, extras and animation give byte-identical output.
    """
    mesh = body_mesh(vertices, rig)
    if animation is not None:
        return write_glb(mesh, animation=animation, extras=extras)
    return _template(_rig(rig)).render(mesh.positions, mesh.normals, mesh.joint_positions, extras)


@lru_cache(maxsize=None)
def _template(rig: Rig) -> SkinnedGlbTemplate:
    """The rig's static GLB structure, built once from the base mesh with `write_glb`."""
    base = load_template().base_vertices.copy()
    return SkinnedGlbTemplate(write_glb(body_mesh(base, rig)), np.asarray(rig.parents))
