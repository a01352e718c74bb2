"""Bone-heat skinning (Baran and Popovic 2007): weights as the equilibrium of heat on the surface.

For every bone i, solve (-Δ + H) w_i = H p_i, with Δ the surface Laplacian, H_jj = c / d_j² (c: `HEAT_SCALE`)
(d_j: the distance from vertex j to its nearest *visible* bone, the segment from the vertex to
the bone's closest point staying inside the mesh) and p_ij = 1 where bone i is that bone (ties
share). With the weak (integrated) Laplacian L and lumped areas M this is (L + M H) W = M H P:
one sparse factorisation for all bones. The cotangent Laplacian is built here for manifold
meshes; `robust-laplacian` (intrinsic Delaunay on a tufted cover) takes non-manifold ones.
Each vertex keeps its 4 largest weights, renormalised.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from service.rig.autorig.volume import Volume

__all__ = ["bone_heat", "cotangent_laplacian", "is_manifold", "INFLUENCES"]

INFLUENCES = 4
_CANDIDATE_BONES = 4  # nearest bones tested for visibility per vertex
_TIE = 1.0001
# H = HEAT_SCALE / d^2: Pinocchio's c = 1 diffuses each bone's weight farther than an artist does;
# 3 (chosen on seed-0 bodies, the transfers' fitting set) gives sharper joints: weight L1 against
# MakeHuman's rig 0.55 -> 0.49 and the clip's vertex p95 5.9 -> 5.4 cm on 4 of them.
HEAT_SCALE = 3.0


def is_manifold(faces: np.ndarray) -> bool:
    """Every undirected edge used by exactly two triangles, consistently oriented."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    if len(np.unique(directed, axis=0)) != len(directed):
        return False
    undirected = np.sort(directed, axis=1)
    _, counts = np.unique(undirected, axis=0, return_counts=True)
    return bool(np.all(counts == 2))


def cotangent_laplacian(vertices: np.ndarray, faces: np.ndarray) -> tuple[sp.csr_matrix, sp.dia_matrix]:
    """Weak cotangent Laplacian L [V, V] (positive semi-definite) and lumped area M [V, V]."""
    n = len(vertices)
    rows, cols, vals = [], [], []
    area = np.zeros(n)
    tri = vertices[faces]
    double_area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    for k in range(3):
        i, j, o = faces[:, (k + 1) % 3], faces[:, (k + 2) % 3], faces[:, k]
        u, v = vertices[i] - vertices[o], vertices[j] - vertices[o]
        cot = np.einsum("ij,ij->i", u, v) / np.maximum(double_area, 1e-20)
        rows += [i, j]
        cols += [j, i]
        vals += [-0.5 * cot, -0.5 * cot]
        np.add.at(area, o, double_area / 6.0)
    off = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    lap = off - sp.diags(np.asarray(off.sum(axis=1)).ravel())
    return lap.tocsr(), sp.diags(np.maximum(area, 1e-20))


def _closest_on_segments(points: np.ndarray, heads: np.ndarray, tails: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances [V, B] from points [V, 3] to segments [B, 3]->[B, 3], and the closest points [V, B, 3]."""
    seg = tails - heads
    t = np.einsum("vbc,bc->vb", points[:, None, :] - heads[None], seg) / np.maximum(np.sum(seg**2, axis=1), 1e-20)
    closest = heads[None] + np.clip(t, 0.0, 1.0)[..., None] * seg[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=2), closest


def _nearest_visible(vertices: np.ndarray, heads: np.ndarray, tails: np.ndarray, volume: Volume):
    """Per vertex: the distance to its nearest visible bone [V] (inf: none) and the bone mask [V, B]."""
    dist, closest = _closest_on_segments(vertices, heads, tails)
    count = min(_CANDIDATE_BONES, len(heads))
    order = np.argsort(dist, axis=1)[:, :count]
    rows = np.arange(len(vertices))[:, None].repeat(count, axis=1)
    target = closest[rows, order].reshape(-1, 3)
    start = np.repeat(vertices, count, axis=0)
    step = target - start
    # Start one cell in: the vertex itself lies on the surface, where the distance is ~0.
    inset = start + step * np.minimum(1.0, volume.spacing / np.maximum(np.linalg.norm(step, axis=1), 1e-12))[:, None]
    seen = volume.segments_inside(inset, target, margin=-0.5 * volume.spacing).reshape(-1, count)
    d = np.where(seen, dist[rows, order], np.inf)
    best = d.min(axis=1)
    mask = np.zeros(dist.shape, dtype=bool)
    tie = np.isfinite(d) & (d <= best[:, None] * _TIE)
    mask[rows[tie], order[tie]] = True
    return best, mask, dist


def bone_heat(vertices: np.ndarray, faces: np.ndarray, heads: np.ndarray, tails: np.ndarray,
              volume: Volume) -> tuple[np.ndarray, np.ndarray]:
    """Skin of vertices [V, 3], triangles [F, 3] to bones heads [B, 3] -> tails [B, 3]:
    (bone indices [V, 4], weights [V, 4]) with rows summing to 1, largest first."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if is_manifold(faces):
        lap, mass = cotangent_laplacian(vertices, faces)
    else:
        import robust_laplacian  # imported only when needed: most meshes take the cotangent path

        lap, mass = robust_laplacian.mesh_laplacian(vertices, faces)
    best, mask, dist = _nearest_visible(vertices, heads, tails, volume)
    unseen = ~np.isfinite(best)
    # A vertex that sees no bone (inside a fold, or the grid misses a thin part) takes its nearest one.
    nearest = np.argmin(dist, axis=1)
    mask[unseen, nearest[unseen]] = True
    best = np.where(unseen, dist[np.arange(len(dist)), nearest], best)
    heat = HEAT_SCALE / np.maximum(best, 1e-3) ** 2
    share = mask / mask.sum(axis=1, keepdims=True)
    mh = mass.diagonal() * heat
    system = (lap + sp.diags(mh)).tocsc()
    weights = splu(system).solve(mh[:, None] * share)
    return top_influences(np.clip(weights, 0.0, None))


def top_influences(dense: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 4 largest entries of each row of dense weights [V, B], renormalised (ties: lower index)."""
    count = min(INFLUENCES, dense.shape[1])
    order = np.argsort(-dense, axis=1, kind="stable")[:, :count]
    w = np.take_along_axis(dense, order, axis=1)
    total = w.sum(axis=1, keepdims=True)
    w = np.where(total > 0, w / np.maximum(total, 1e-30), np.eye(1, count).repeat(len(w), axis=0))
    joints = np.zeros((len(dense), INFLUENCES), dtype=np.int64)
    weights = np.zeros((len(dense), INFLUENCES))
    joints[:, :count], weights[:, :count] = order, w
    return joints, weights
