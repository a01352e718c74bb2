"""The mesh's interior as a sampled signed distance on a regular grid.

Inside/outside is decided without assuming a closed, manifold surface: three votes, the parity of
surface crossings along grid lines in x, y and z (scan conversion of every triangle: about a second
for 40k triangles, where a generalised winding number summed over all triangles at a million grid
points would take minutes on one core). A hole or a duplicated sheet flips the parity of the lines
through it in one direction only, so the majority of the three still holds almost everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import distance_transform_edt

__all__ = ["Volume", "signed_volume"]


@dataclass(frozen=True)
class Volume:
    """Distance to the surface on a grid, positive inside (outside: -spacing): `distance[i, j, k]` at
    `origin + spacing * (i, j, k)`; `shape` (nx, ny, nz)."""

    origin: np.ndarray  # [3]
    spacing: float
    distance: np.ndarray  # [nx, ny, nz] float32, > 0 inside

    def points(self, index: np.ndarray) -> np.ndarray:
        """Grid indices [N, 3] to positions [N, 3]."""
        return self.origin + self.spacing * np.asarray(index, dtype=np.float64)

    def sample(self, points: np.ndarray) -> np.ndarray:
        """Trilinear distance [N] at positions [N, 3]; outside the grid counts as outside (-1)."""
        g = (np.asarray(points, dtype=np.float64) - self.origin) / self.spacing
        shape = np.array(self.distance.shape)
        lo = np.floor(g).astype(np.int64)
        valid = np.all((lo >= 0) & (lo < shape - 1), axis=1)
        lo = np.clip(lo, 0, shape - 2)
        f = g - lo
        out = np.zeros(len(g))
        for corner in range(8):
            bits = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
            weight = np.prod(np.where(bits, f, 1.0 - f), axis=1)
            idx = lo + bits
            out += weight * self.distance[idx[:, 0], idx[:, 1], idx[:, 2]]
        return np.where(valid, out, -1.0)

    def segments_inside(self, a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """[N] bool: segment a[n] -> b[n] stays more than `margin` inside, checked every half cell
        at the nearest cell (each segment sampled by its own length, so long ones cost alone)."""
        a, b = np.atleast_2d(a), np.atleast_2d(b)
        if len(a) == 0:
            return np.zeros(0, dtype=bool)
        counts = np.ceil(np.linalg.norm(b - a, axis=1) / (0.5 * self.spacing)).astype(np.int64) + 2
        owner = np.repeat(np.arange(len(a)), counts)
        starts = np.cumsum(counts) - counts
        t = (np.arange(len(owner)) - starts[owner]) / (counts[owner] - 1)
        pts = a[owner] + t[:, None] * (b - a)[owner]
        cell = np.rint((pts - self.origin) / self.spacing).astype(np.int64)
        shape = np.array(self.distance.shape)
        valid = np.all((cell >= 0) & (cell < shape), axis=1)
        cell = np.clip(cell, 0, shape - 1)
        ok = valid & (self.distance[cell[:, 0], cell[:, 1], cell[:, 2]] > margin)
        return np.logical_and.reduceat(ok, starts)


def _crossing_parity(vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, spacing: float,
                     shape: np.ndarray, axis: int) -> np.ndarray:
    """Inside mask [nx, ny, nz] from the parity of surface crossings along grid lines of `axis`:
    every triangle is scan-converted onto the lines it covers (barycentric test at each line)."""
    u, v = [a for a in range(3) if a != axis]
    tri = (vertices[faces] - origin) / spacing  # grid units
    lo = np.ceil(tri[:, :, [u, v]].min(axis=1)).astype(np.int64)
    hi = np.floor(tri[:, :, [u, v]].max(axis=1)).astype(np.int64)
    extent = hi - lo
    counts = np.zeros((shape[u], shape[v], shape[axis] + 1), dtype=np.int32)
    p0, p1, p2 = tri[:, 0], tri[:, 1], tri[:, 2]
    e1, e2 = p1 - p0, p2 - p0
    det = e1[:, u] * e2[:, v] - e1[:, v] * e2[:, u]
    live = np.flatnonzero((np.abs(det) > 1e-12) & np.all(extent >= 0, axis=1))
    for du in range(int(extent[live, 0].max(initial=-1)) + 1):
        for dv in range(int(extent[live, 1].max(initial=-1)) + 1):
            t = live[(extent[live, 0] >= du) & (extent[live, 1] >= dv)]
            cu, cv = lo[t, 0] + du, lo[t, 1] + dv
            ru, rv = cu - p0[t, u], cv - p0[t, v]
            a = (ru * e2[t, v] - rv * e2[t, u]) / det[t]
            b = (e1[t, u] * rv - e1[t, v] * ru) / det[t]
            hit = (a >= 0) & (b >= 0) & (a + b <= 1)
            depth = p0[t, axis] + a * e1[t, axis] + b * e2[t, axis]
            cell = np.clip(np.ceil(depth[hit]).astype(np.int64), 0, shape[axis])
            np.add.at(counts, (cu[hit], cv[hit], cell), 1)
    parity = (np.cumsum(counts, axis=2)[:, :, : shape[axis]] % 2).astype(bool)
    order = [0, 0, 0]
    order[u], order[v], order[axis] = 0, 1, 2
    return np.transpose(parity, order)


def signed_volume(vertices: np.ndarray, faces: np.ndarray, spacing: float) -> Volume:
    """Signed distance (positive inside) of the mesh vertices [V, 3], triangles [F, 3] on a grid of
    `spacing` metres padded by two cells. Inside: the majority of three crossing-parity votes (along
    x, y and z), so a hole or a stray sheet misleads at most one of them; distance: Euclidean distance
    transform of the inside mask, less half a cell (the surface lies between cell centres); outside
    cells hold -spacing."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    # A tiny irrational shift keeps grid lines off mesh vertices and edges (double crossings).
    origin = vertices.min(axis=0) - 2 * spacing + spacing * np.array([1e-3 * np.pi, 1e-3 * np.e, 1e-3 * np.sqrt(2)])
    shape = np.ceil((vertices.max(axis=0) + 2 * spacing - origin) / spacing).astype(np.int64) + 1
    votes = sum(_crossing_parity(vertices, faces, origin, spacing, shape, axis).astype(np.int8) for axis in range(3))
    inside = votes >= 2
    depth = distance_transform_edt(inside) * spacing - 0.5 * spacing
    # Outside, only the sign is ever used: one cell's depth saves the second distance transform.
    signed = np.where(inside, depth, -spacing).astype(np.float32)
    return Volume(origin=origin, spacing=float(spacing), distance=signed)
