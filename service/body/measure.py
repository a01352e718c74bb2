"""Automatic body measurements, defined once on a reference mesh (MakeHuman's base mesh) and evaluated on any body.

Every measurement reads fixed "points" that are linear combinations of vertices (ring points on mesh
edges, landmark vertices, joint-cube centres). Because registered bodies keep vertex order, the same
points keep their anatomical meaning on every body, and each measurement is a smooth-almost-everywhere
function of the vertices with an analytic Jacobian.

Kinds:
- girth: perimeter of the convex hull (a tape bridges concavities) of ring points projected on the
  ring's plane (horizontal for the torso, as in the reference; perpendicular to the limb for limbs).
- vertical: difference of vertical coordinates (stature, inside leg).
- path: summed 3-D distances between landmarks (arm length, shoulder width).
- mass: enclosed volume of the closed body surface (divergence theorem) times a stated density.

All functions are pure numpy, batched over leading dimensions: vertices are [..., V, 3] in metres.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

BODY_DENSITY_KG_M3 = 1010.0  # whole-body density of adults, lungs at rest (Siri-style two-compartment range)
HULL_DIRECTIONS = 256  # support directions for the hull: vertices skipped have exterior angles < 1.4 deg
# directions whose support points are found together: a served body's 8 girths hold 120 KB of dot
# products at a time instead of 480 KB (the same time alone; less for the decode of a GLB after)
HULL_CHUNK = 32
M_TO_CM = 100.0


@dataclass(frozen=True)
class Measurement:
    """One measurement: which points it reads and how it combines them."""

    name: str
    kind: str  # girth | vertical | path | mass
    unit: str  # cm | kg
    description: str
    iso_term: str
    idx: np.ndarray = field(repr=False)  # [P, K] vertex indices of each point
    w: np.ndarray = field(repr=False)  # [P, K] weights of each point (rows sum to 1)
    axes: np.ndarray | None = field(default=None, repr=False)  # girth: [2, 3] plane axes
    triangles: np.ndarray | None = field(default=None, repr=False)  # mass: [T, 3] closed surface

    def points(self, vertices: np.ndarray) -> np.ndarray:
        """[..., P, 3] points of this measurement."""
        return np.einsum("...pkc,pk->...pc", vertices[..., self.idx, :], self.w)


# ---------------------------------------------------------------------------------------------
# Values and gradients per kind. Each gradient function returns d value / d points, [..., P, 3].


_ANGLES = np.linspace(0.0, np.pi, HULL_DIRECTIONS // 2, endpoint=False)
# The first half of the A directions; the second is exactly its negation (d[a + A/2] = -d[a], where
# cos and sin of the angle + pi would differ in the last bit), so the support in direction a + A/2
# is the argmin of the dot products of direction a: half the products and half the memory.
_HALF_DIRECTIONS = np.stack([np.cos(_ANGLES), np.sin(_ANGLES)], axis=1)  # [A/2, 2]


_NEXT = np.roll(np.arange(HULL_DIRECTIONS), -1)  # direction a -> a + 1 (cyclic)


def _hull_edges(p2: np.ndarray):
    """The hull of points [..., P, 2] in angular order as edges (a -> b) between the support points
    of consecutive directions, all in [A, B] layout (direction, ring of the flattened batch):
    flat indices of a and b into the B*P points, the edge vectors (x and y) and their lengths.
    All rings go through one [A/2, 2] @ [2, B*P] product (a batched matmul over rings with an inner
    dimension of 2 took 1.2x as long) and the end points are gathered per coordinate with flat
    indices (fancy indexing of [..., 2] rows and of a rolled axis took 4x as long; measured on
    the 8 girths of a served body)."""
    return _hull_edges_flat(np.moveaxis(p2, -1, 0).reshape(2, -1), p2.shape[-2])


def _hull_edges_flat(flat: np.ndarray, points: int):
    """`_hull_edges` of rings of `points` points given as coordinate rows [2, B*P]."""
    half, rings = HULL_DIRECTIONS // 2, flat.shape[1] // points
    a = np.empty((HULL_DIRECTIONS, rings), dtype=np.intp)
    for lo in range(0, half, HULL_CHUNK):  # dots [chunk, B, P] (contiguous P), a quarter at a time
        dots = (_HALF_DIRECTIONS[lo : lo + HULL_CHUNK] @ flat).reshape(-1, rings, points)
        dots.argmax(axis=-1, out=a[lo : lo + HULL_CHUNK])
        dots.argmin(axis=-1, out=a[half + lo : half + lo + HULL_CHUNK])
    a += np.arange(rings) * points
    b = a.take(_NEXT, axis=0)
    x, y = flat
    dx, dy = x.take(b) - x.take(a), y.take(b) - y.take(a)
    return a, b, dx, dy, np.sqrt(dx * dx + dy * dy)


def _hull_length(p2: np.ndarray) -> np.ndarray:
    """Perimeter [...] of the convex hull of points [..., P, 2] (the value alone)."""
    return _hull_edges(p2)[4].sum(axis=0).reshape(p2.shape[:-2])


def hull_lengths(flat: np.ndarray, points: int) -> np.ndarray:
    """`_hull_length` of rings of `points` points given as coordinate rows [2, B*P]: [B]. The
    layout the served body's girths are decoded in (no transposing copy per body)."""
    return _hull_edges_flat(flat, points)[4].sum(axis=0)


def hull_perimeter(p2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Perimeter [...] of the convex hull of points [..., P, 2] and its gradient [..., P, 2]
    (each hull edge pulls its two ends along its direction). Shared by the vertex-space and the
    weight-space (refinement) forms of every girth."""
    a, b, dx, dy, length = _hull_edges(p2)
    batch, points = p2.shape[:-2], p2.shape[-2]
    local = [(i.T % points).reshape(*batch, HULL_DIRECTIONS) for i in (a, b)]  # [..., A] point indices
    d = np.stack([dx.T, dy.T], axis=-1).reshape(*batch, HULL_DIRECTIONS, 2)
    length = length.T.reshape(*batch, HULL_DIRECTIONS)
    u = np.where(length[..., None] > 1e-12, d / np.maximum(length, 1e-12)[..., None], 0.0)
    return length.sum(axis=-1), _scatter_rows(local[1], u, p2.shape) - _scatter_rows(local[0], u, p2.shape)


def polyline_length(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Length [...] of the polyline through points [..., P, 3] and its gradient [..., P, 3]."""
    d = np.diff(p, axis=-2)
    length = np.linalg.norm(d, axis=-1)
    u = d / np.maximum(length, 1e-12)[..., None]
    g = np.zeros(p.shape)
    g[..., 1:, :] += u
    g[..., :-1, :] -= u
    return length.sum(axis=-1), g


def girth_value(m: Measurement, vertices: np.ndarray) -> np.ndarray:
    p2 = m.points(vertices) @ m.axes.T
    return _hull_length(p2) * M_TO_CM


def girth_grad(m: Measurement, vertices: np.ndarray) -> np.ndarray:
    _, g2 = hull_perimeter(m.points(vertices) @ m.axes.T)
    return (g2 @ m.axes * M_TO_CM)[..., None, :] * m.w[..., None]


def _scatter_rows(index: np.ndarray, values: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Batched out[..., index[..., a], :] += values[..., a, :] with one bincount per column."""
    rows = shape[-2]
    batch = int(np.prod(shape[:-2], dtype=np.int64))
    flat_i = (index.reshape(batch, -1) + rows * np.arange(batch)[:, None]).ravel()
    flat_v = values.reshape(-1, values.shape[-1])
    cols = [np.bincount(flat_i, flat_v[:, c], minlength=batch * rows) for c in range(values.shape[-1])]
    return np.stack(cols, axis=-1).reshape(shape[:-1] + (values.shape[-1],))


def _is_extreme(row: np.ndarray) -> bool:
    """Vertical rows with negative weights mean "extreme over these vertices", not a weighted landmark."""
    return bool(row[0] < 0)


def vertical_value(m: Measurement, vertices: np.ndarray) -> np.ndarray:
    """Row 0 is the top, row 1 the bottom: a landmark, or the max (top) / min (bottom) of a vertex set."""
    ends = []
    for row, pick in ((0, np.max), (1, np.min)):
        ys = vertices[..., m.idx[row], 1]
        ends.append(pick(ys, axis=-1) if _is_extreme(m.w[row]) else ys @ m.w[row])
    return (ends[0] - ends[1]) * M_TO_CM


def vertical_grad(m: Measurement, vertices: np.ndarray) -> np.ndarray:
    g = np.zeros(vertices.shape[:-2] + m.idx.shape + (3,))
    for row, (arg, sign) in enumerate(((np.argmax, 1.0), (np.argmin, -1.0))):
        if _is_extreme(m.w[row]):
            k = arg(vertices[..., m.idx[row], 1], axis=-1)
            np.put_along_axis(g[..., row, :, 1], k[..., None], sign, axis=-1)
        else:
            g[..., row, :, 1] = sign * m.w[row]
    return g * M_TO_CM


def path_value(m: Measurement, vertices: np.ndarray) -> np.ndarray:
    return polyline_length(m.points(vertices))[0] * M_TO_CM


def path_grad(m: Measurement, vertices: np.ndarray) -> np.ndarray:
    _, g = polyline_length(m.points(vertices))
    return (g * M_TO_CM)[..., None, :] * m.w[..., None]


def mass_value(m: Measurement, vertices: np.ndarray) -> np.ndarray:
    # Scalar triple products written out per coordinate: 4x faster than np.cross on batches.
    x, y, z = vertices[..., 0], vertices[..., 1], vertices[..., 2]
    i, j, k = m.triangles.T
    triple = (x[..., i] * (y[..., j] * z[..., k] - z[..., j] * y[..., k])
              + y[..., i] * (z[..., j] * x[..., k] - x[..., j] * z[..., k])
              + z[..., i] * (x[..., j] * y[..., k] - y[..., j] * x[..., k]))
    return triple.sum(axis=-1) / 6.0 * BODY_DENSITY_KG_M3


def mass_grad(m: Measurement, vertices: np.ndarray) -> np.ndarray:
    """d mass / d corner, [..., T, 3 corners, 3]: each corner's gradient is the cross product of the
    other two corners over 6 (divergence theorem)."""
    a, b, c = (vertices[..., m.triangles[:, i], :] for i in range(3))
    g = np.stack([np.cross(b, c), np.cross(c, a), np.cross(a, b)], axis=-2) / 6.0
    return g * BODY_DENSITY_KG_M3


_VALUE = {"girth": girth_value, "vertical": vertical_value, "path": path_value, "mass": mass_value}
# Gradients per entry of the measurement's index array: [..., *idx.shape, 3].
_GRAD = {"girth": girth_grad, "vertical": vertical_grad, "path": path_grad, "mass": mass_grad}


@dataclass(frozen=True)
class MeasurementSet:
    """The ordered measurements of a model."""

    measurements: tuple[Measurement, ...]
    vertex_count: int

    @property
    def names(self) -> list[str]:
        return [m.name for m in self.measurements]

    def __getitem__(self, name: str) -> Measurement:
        return self._by_name[name]

    @cached_property
    def _by_name(self) -> dict[str, Measurement]:
        """Name lookup: refinement asks a dozen times per served body."""
        return {m.name: m for m in self.measurements}

    def check_topology(self, vertices: np.ndarray) -> None:
        if vertices.shape[-2] != self.vertex_count or vertices.shape[-1] != 3:
            raise ValueError(
                f"mesh has {vertices.shape[-2]} vertices; this model measures meshes of the template "
                f"topology with {self.vertex_count} vertices in the template's order"
            )

    def evaluate(self, vertices: np.ndarray, names: list[str] | None = None) -> np.ndarray:
        """[..., M] values (cm, kg) of the named measurements (all by default)."""
        self.check_topology(vertices)
        ms = self.measurements if names is None else [self[n] for n in names]
        return np.stack([_VALUE[m.kind](m, vertices) for m in ms], axis=-1)

    def evaluate_dict(self, vertices: np.ndarray) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.evaluate(vertices))}

    def jacobian(self, vertices: np.ndarray, names: list[str] | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per measurement, (vertex indices [n], d value / d those vertices [..., n, 3]).

        The vertex-space gradient for any body of the topology; refinement does not use it (it
        works in PCA space with `service.body.reduced`, about 10x faster), it is the reference
        that the reduced gradients are checked against."""
        self.check_topology(vertices)
        out = []
        for m in self.measurements if names is None else [self[n] for n in names]:
            entries = m.triangles if m.kind == "mass" else m.idx
            used, inverse = np.unique(entries.ravel(), return_inverse=True)
            per_entry = _GRAD[m.kind](m, vertices).reshape(*vertices.shape[:-2], -1, 3)
            index = np.broadcast_to(inverse, per_entry.shape[:-1])
            out.append((used, _scatter_rows(index, per_entry, vertices.shape[:-2] + (len(used), 3))))
        return out

    def dense_jacobian(self, vertices: np.ndarray) -> np.ndarray:
        """[M, V, 3] for one body: the plain form, for tests and small problems."""
        out = np.zeros((len(self.measurements),) + vertices.shape)
        for k, (idx, g) in enumerate(self.jacobian(vertices)):
            out[k, idx] = g
        return out

    def table(self) -> list[dict[str, str]]:
        return [
            {"name": m.name, "unit": m.unit, "kind": m.kind, "definition": m.description, "iso_8559_1": m.iso_term}
            for m in self.measurements
        ]

    # -- persistence: plain arrays + JSON, so the server needs no training code -------------------
    def to_arrays(self) -> dict[str, Any]:
        arrays: dict[str, Any] = {}
        meta = []
        for i, m in enumerate(self.measurements):
            arrays[f"m{i}_idx"] = m.idx
            arrays[f"m{i}_w"] = m.w
            if m.axes is not None:
                arrays[f"m{i}_axes"] = m.axes
            if m.triangles is not None:
                arrays[f"m{i}_tri"] = m.triangles
            meta.append({k: getattr(m, k) for k in ("name", "kind", "unit", "description", "iso_term")})
        arrays["meta"] = np.array(json.dumps({"measurements": meta, "vertex_count": self.vertex_count}))
        return arrays

    @classmethod
    def from_arrays(cls, arrays: Any) -> "MeasurementSet":
        meta = json.loads(str(arrays["meta"]))
        ms = []
        for i, info in enumerate(meta["measurements"]):
            ms.append(Measurement(
                **info,
                idx=np.asarray(arrays[f"m{i}_idx"]),
                w=np.asarray(arrays[f"m{i}_w"]),
                axes=np.asarray(arrays[f"m{i}_axes"]) if f"m{i}_axes" in arrays else None,
                triangles=np.asarray(arrays[f"m{i}_tri"]) if f"m{i}_tri" in arrays else None,
            ))
        return cls(tuple(ms), int(meta["vertex_count"]))

    def save(self, path) -> None:
        np.savez(path, **self.to_arrays())

    @classmethod
    def load(cls, path) -> "MeasurementSet":
        with np.load(path, allow_pickle=False) as z:
            return cls.from_arrays({k: z[k] for k in z.files})
