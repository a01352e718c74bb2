"""Rigs carried by a shared topology: every joint a fixed combination of surface vertices.

A model trained on scans of one topology (not MakeHuman's) is auto-rigged once, on its mean scan.
So that every body of the model carries its own skeleton, each head and tail is then stored as a
weighted set of surface vertices (as MakeHuman's rigs store them as joint-cube centroids, and as
Movie Reshape anchors its skeleton to the mesh): on the mean it gives the auto-rigged joint exactly,
on any other body it is one gather and one einsum, linear in the vertices. The skin weights are per
vertex, so the shared topology carries them unchanged.

`surface_combination` writes a joint inside the mesh as the mean of a few chords through it across
its bone (rays perpendicular to the bone to the first surface each way), each the point at its
fraction between the two ends: positive weights, and the joint keeps its relative place in the
limb's cross-section as a body grows or thins (the MakeHuman rig's joint-cube centroids do the
same). Points that no chord reaches keep a constant offset from their closest surface point.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from service.rig.autorig.pipeline import AutoRig

__all__ = ["SurfaceRig", "surface_combination", "closest_points", "save_surface_rigs", "load_surface_rigs"]

CHORDS = 4
_CANDIDATES = 16  # triangles (nearest centroids) searched for a closest surface point
_RAY_CHUNK = 64  # rays tested against every triangle at once (64 x 10k triangles: ~15 MB a temporary)
_ARRAYS = ("parents", "head_idx", "head_w", "tail_idx", "tail_w", "head_offset", "tail_offset", "head_floor",
           "tail_floor", "skin_joints", "skin_weights")


def _first_hits(vertices: np.ndarray, faces: np.ndarray, origins: np.ndarray, directions: np.ndarray):
    """First intersections of rays [R, 3] with the triangles (Moller-Trumbore, in chunks of rays):
    (face [R] or -1, distance [R], barycentric (u, v) [R, 2])."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    e1, e2 = b - a, c - a
    face = np.full(len(origins), -1)
    best = np.full(len(origins), np.inf)
    uv = np.zeros((len(origins), 2))
    for lo in range(0, len(origins), _RAY_CHUNK):
        o, d = origins[lo : lo + _RAY_CHUNK, None], directions[lo : lo + _RAY_CHUNK, None]
        p = np.cross(d, e2)
        det = np.einsum("rfc,fc->rf", p, e1)
        inv = 1.0 / np.where(np.abs(det) > 1e-14, det, np.inf)
        s = o - a
        u = np.einsum("rfc,rfc->rf", s, p) * inv
        q = np.cross(s, e1)
        v = np.einsum("rfc,rfc->rf", d, q) * inv
        t = np.einsum("fc,rfc->rf", e2, q) * inv
        t = np.where((u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9), t, np.inf)
        k = np.argmin(t, axis=1)
        rows = np.arange(len(k))
        hit = np.isfinite(t[rows, k])
        sl = slice(lo, lo + len(k))
        face[sl] = np.where(hit, k, -1)
        best[sl] = t[rows, k]
        uv[sl] = np.stack([u[rows, k], v[rows, k]], axis=1)
    return face, best, uv


def closest_points(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The closest surface point of each point [P, 3]: its triangle's vertices [P, 3] and
    barycentric weights [P, 3] (among the `_CANDIDATES` triangles with the nearest centroids)."""
    from trimesh.triangles import closest_point, points_to_barycentric

    tri = vertices[faces]
    _, cand = cKDTree(tri.mean(axis=1)).query(points, k=min(_CANDIDATES, len(faces)))
    flat = cand.reshape(-1)
    near = closest_point(tri[flat], np.repeat(points, cand.shape[1], axis=0))
    gap = np.linalg.norm(near - np.repeat(points, cand.shape[1], axis=0), axis=1).reshape(cand.shape)
    best = cand[np.arange(len(points)), np.argmin(gap, axis=1)]
    on = near.reshape(*cand.shape, 3)[np.arange(len(points)), np.argmin(gap, axis=1)]
    bary = np.clip(points_to_barycentric(tri[best], on), 0.0, None)
    return faces[best], bary / bary.sum(axis=1, keepdims=True)


def surface_combination(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray,
                        axes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex indices [P, K], weights [P, K] (rows sum to 1, padding weight 0) and offsets [P, 3]
    with sum_k w[p, k] * vertices[idx[p, k]] + offset[p] == points[p].

    Each point inside the mesh is the mean of `CHORDS` chords through it across its limb (rays in
    opposite directions perpendicular to `axes` [P, 3], to the first surface they hit), each the
    point at its fraction between the two surface points: positive weights on 6 vertices a chord,
    and the joint keeps its relative place in the limb's cross-section on every body. A point with
    no chord (outside the surface: fingers the remeshed hand does not resolve) is its closest
    surface point plus a constant `offset` [P, 3] (zero for the others)."""
    vertices, points = np.asarray(vertices, dtype=np.float64), np.asarray(points, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    axis = axes / np.maximum(np.linalg.norm(axes, axis=1, keepdims=True), 1e-12)
    helper = np.where(np.abs(axis[:, 1:2]) < 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(axis, u)
    angles = np.pi * np.arange(CHORDS) / CHORDS
    dirs = np.cos(angles)[None, :, None] * u[:, None] + np.sin(angles)[None, :, None] * v[:, None]  # [P, C, 3]
    dirs = np.concatenate([dirs, -dirs], axis=1).reshape(-1, 3)  # [P * 2C, 3]
    face, dist, uv = _first_hits(vertices, faces, np.repeat(points, 2 * CHORDS, axis=0), dirs)
    face, dist = face.reshape(len(points), 2, CHORDS), dist.reshape(len(points), 2, CHORDS)
    bary = np.stack([1.0 - uv.sum(axis=1), uv[:, 0], uv[:, 1]], axis=1).reshape(len(points), 2, CHORDS, 3)
    chord = (face >= 0).all(axis=1)  # [P, C]: both ends hit
    inside = chord.any(axis=1)
    frac = np.where(chord, dist[:, 0] / np.where(chord, dist[:, 0] + dist[:, 1], 1.0), 0.0)  # + end to - end
    end_w = np.stack([1.0 - frac, frac], axis=1)[..., None] * bary  # [P, 2, C, 3]
    end_w = end_w * (chord / np.maximum(chord.sum(axis=1, keepdims=True), 1))[:, None, :, None]
    idx = faces[np.maximum(face, 0)].reshape(len(points), -1)  # [P, 2 * C * 3]
    w = end_w.reshape(len(points), -1)
    w = np.where(np.isfinite(w), w, 0.0)
    offset = np.zeros_like(points)
    if not inside.all():
        near_idx, near_w = closest_points(vertices, faces, points[~inside])
        idx[~inside], w[~inside] = near_idx[:, :1], 0.0
        idx[~inside, :3], w[~inside, :3] = near_idx, near_w
        offset[~inside] = points[~inside] - np.einsum("pkc,pk->pc", vertices[near_idx], near_w)
    return idx.astype(np.int32), w, offset


@dataclass(frozen=True, eq=False)
class SurfaceRig:
    """One of our rigs on a shared topology: heads/tails as vertex combinations [B, K], floor-pinned
    ends (y = 0), and the bone-heat skin [V, 4] of the mean scan."""

    name: str
    bones: tuple[str, ...]
    parents: np.ndarray
    head_idx: np.ndarray
    head_w: np.ndarray
    tail_idx: np.ndarray
    tail_w: np.ndarray
    head_offset: np.ndarray  # [B, 3] metres (non-zero only where no chord reaches the joint)
    tail_offset: np.ndarray
    head_floor: np.ndarray
    tail_floor: np.ndarray
    skin_joints: np.ndarray
    skin_weights: np.ndarray

    @classmethod
    def from_autorig(cls, vertices: np.ndarray, faces: np.ndarray, rigged: AutoRig, head_floor: np.ndarray,
                     tail_floor: np.ndarray) -> "SurfaceRig":
        """The auto-rig of the mean scan (`vertices` [V, 3], `faces` [F, 3]), its joints as surface
        combinations."""
        axes = rigged.tails - rigged.heads
        head_idx, head_w, head_offset = surface_combination(vertices, faces, rigged.heads, axes)
        tail_idx, tail_w, tail_offset = surface_combination(vertices, faces, rigged.tails, axes)
        return cls(rigged.name, tuple(rigged.bones), np.asarray(rigged.parents, np.int32), head_idx, head_w,
                   tail_idx, tail_w, head_offset, tail_offset, np.asarray(head_floor, bool), np.asarray(tail_floor, bool),
                   np.asarray(rigged.skin_joints, np.int32), np.asarray(rigged.skin_weights))

    def heads(self, vertices: np.ndarray) -> np.ndarray:
        """Joint heads [..., B, 3] of bodies [..., V, 3]."""
        return _place(vertices, self.head_idx, self.head_w, self.head_offset, self.head_floor)

    def tails(self, vertices: np.ndarray) -> np.ndarray:
        return _place(vertices, self.tail_idx, self.tail_w, self.tail_offset, self.tail_floor)

    def autorig(self, vertices: np.ndarray) -> AutoRig:
        """This rig placed on one body [V, 3], as the auto-rigger's result (GLB writer, retargeter)."""
        return AutoRig(name=self.name, bones=self.bones, parents=self.parents, heads=self.heads(vertices),
                       tails=self.tails(vertices), skin_joints=self.skin_joints, skin_weights=self.skin_weights,
                       simple=np.zeros((0, 3)), penalty=0.0, timings={})


def _place(vertices: np.ndarray, idx: np.ndarray, w: np.ndarray, offset: np.ndarray, floor: np.ndarray) -> np.ndarray:
    points = np.einsum("...jkc,jk->...jc", np.asarray(vertices, dtype=np.float64)[..., idx, :], w) + offset
    points[..., floor, 1] = 0.0
    return points


def save_surface_rigs(rigs: dict[str, SurfaceRig]) -> dict[str, np.ndarray]:
    """Arrays (for one `.npz`) of several rigs, keyed `<rig>__<field>`."""
    out = {}
    for name, rig in rigs.items():
        out[f"{name}__bones"] = np.asarray(rig.bones)
        out.update({f"{name}__{k}": np.asarray(getattr(rig, k)) for k in _ARRAYS})
    return out


def load_surface_rigs(data: bytes | str | io.IOBase) -> dict[str, SurfaceRig]:
    """The rigs of a `save_surface_rigs` file (a path or bytes)."""
    with np.load(io.BytesIO(data) if isinstance(data, bytes) else data, allow_pickle=False) as z:
        names = sorted({k.split("__")[0] for k in z.files})
        return {n: SurfaceRig(n, tuple(str(b) for b in z[f"{n}__bones"]), **{k: z[f"{n}__{k}"] for k in _ARRAYS})
                for n in names}
