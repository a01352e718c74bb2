"""The interior as a graph: medial sphere centres as nodes, edges where a segment stays inside.

Pinocchio's construction on a grid: a cell lies on the (approximate) medial surface where the
distance field has a ridge, i.e. it is a local maximum along at least one of the 13 grid
directions; spheres are packed greedily from the largest, a ridge cell becoming a sphere only
if no chosen sphere already contains it (scaled by `PACKING`); two spheres are joined when they
overlap and the segment between their centres stays inside the mesh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from service.rig.autorig.volume import Volume

__all__ = ["InteriorGraph", "interior_graph", "NoInterior"]

RIDGE_BEND = 0.5  # second difference (in cells) a ridge needs
PACKING = 1.0  # a ridge cell is covered when closer to a chosen centre than PACKING x its radius
MIN_RADIUS_CELLS = 1.0  # ridge cells thinner than this are noise of the grid
_DIRECTIONS = np.array([d for d in np.ndindex(3, 3, 3) if d > (1, 1, 1)]) - 1  # 13 half-space directions


class NoInterior(ValueError):
    """The mesh encloses no volume the grid can resolve (open sheet, or far too thin)."""


@dataclass(frozen=True)
class InteriorGraph:
    """Sphere centres `nodes` [N, 3] with radii [N]; `edges` [E, 2] (i < j), `lengths` [E]."""

    nodes: np.ndarray
    radii: np.ndarray
    edges: np.ndarray
    lengths: np.ndarray

    def adjacency(self) -> sp.csr_matrix:
        """Symmetric [N, N] sparse matrix of edge lengths (for scipy.sparse.csgraph)."""
        n = len(self.nodes)
        i, j = self.edges.T
        m = sp.coo_matrix((np.concatenate([self.lengths] * 2), (np.concatenate([i, j]), np.concatenate([j, i]))),
                          shape=(n, n))
        return m.tocsr()


def ridge_cells(volume: Volume) -> np.ndarray:
    """[M, 3] grid indices of interior cells where the distance is a local maximum along some direction."""
    d = volume.distance
    pad = np.pad(d, 1, constant_values=-np.inf)
    core = pad[1:-1, 1:-1, 1:-1]
    ridge = np.zeros(d.shape, dtype=bool)
    n = np.array(d.shape)
    for step in _DIRECTIONS:
        fwd = pad[tuple(slice(1 + s, 1 + s + k) for s, k in zip(step, n))]
        back = pad[tuple(slice(1 - s, 1 - s + k) for s, k in zip(step, n))]
        # A ridge, not a plateau or a slope: a clear peak (second difference) along this direction.
        bend = 2.0 * core - fwd - back
        ridge |= (core >= fwd) & (core >= back) & (bend > RIDGE_BEND * volume.spacing * np.linalg.norm(step))
    ridge &= d >= MIN_RADIUS_CELLS * volume.spacing
    return np.argwhere(ridge)


def _ball(radius: int) -> np.ndarray:
    r = np.arange(-radius, radius + 1)
    offsets = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
    return offsets[np.sum(offsets**2, axis=1) <= radius * radius]


def pack_spheres(volume: Volume, cells: np.ndarray) -> np.ndarray:
    """Indices into `cells` of the spheres chosen largest first (see the module docstring)."""
    radius = volume.distance[tuple(cells.T)]
    order = np.argsort(-radius, kind="stable")
    covered = np.zeros(volume.distance.shape, dtype=bool)
    upper = np.array(covered.shape) - 1
    balls: dict[int, np.ndarray] = {}
    chosen = []
    for c in order:
        i, j, k = cells[c]
        if covered[i, j, k]:
            continue
        chosen.append(c)
        r = int(round(PACKING * radius[c] / volume.spacing))
        ball = balls.setdefault(r, _ball(r))
        idx = np.clip(cells[c] + ball, 0, upper)
        covered[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return np.asarray(chosen, dtype=np.int64)


def interior_graph(volume: Volume) -> InteriorGraph:
    """The interior graph of a signed distance grid; its largest connected component only."""
    cells = ridge_cells(volume)
    if len(cells) < 8:
        raise NoInterior("the mesh encloses no volume (is it a closed surface, and in the stated units?)")
    chosen = cells[pack_spheres(volume, cells)]
    nodes = volume.points(chosen)
    radii = volume.distance[tuple(chosen.T)].astype(np.float64)
    tree = cKDTree(nodes)
    pairs = tree.query_pairs(2.0 * radii.max(), output_type="ndarray")
    gap = np.linalg.norm(nodes[pairs[:, 0]] - nodes[pairs[:, 1]], axis=1)
    near = gap < (radii[pairs[:, 0]] + radii[pairs[:, 1]])
    pairs, gap = pairs[near], gap[near]
    inside = volume.segments_inside(nodes[pairs[:, 0]], nodes[pairs[:, 1]], margin=0.0)
    pairs, gap = pairs[inside], gap[inside]
    graph = InteriorGraph(nodes, radii, pairs, gap)
    count, label = connected_components(graph.adjacency(), directed=False)
    keep = label == np.argmax(np.bincount(label))
    remap = np.cumsum(keep) - 1
    both = keep[pairs[:, 0]] & keep[pairs[:, 1]]
    return InteriorGraph(nodes[keep], radii[keep], remap[pairs[both]], gap[both])
