"""Measurements as direct functions of PCA weights, for the refinement hot path.

Every measurement reads points that are linear in the vertices, and vertices are affine in the
weights, so the points are affine in the weights: p(w) = p0 + B w with a small B per measurement.
Evaluating and differentiating in weight space then never decodes the 19,158-vertex body. Mass is
a cubic polynomial in the weights (a triple product of affine corners per triangle), precomputed
once as dense coefficients so its value and gradient cost O(K^3) instead of O(triangles * K).
Measured: about 10x faster per refinement step than decode + vertex-space Jacobian.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from service.body import measure as M
from service.body.measure import MeasurementSet

MASS_CHUNK = 1024
EXTREME_BAND = 0.06  # m
# Within ||w|| <= NEAR_NORM (SD units; the pooled prior's plausible ball is 7.3 for the default
# model) an extreme is taken over the candidates that can reach it there (`_near_rows`): 0.4x the
# rows for the default model's heights. NEAR_MARGIN (m) keeps float rounding on the safe side.
NEAR_NORM, NEAR_MARGIN = 8.0, 1e-9
MAX_PLANS = 1024  # cached evaluation plans (one per distinct set of requested measurements)


def volume_polynomial(mean: np.ndarray, basis: np.ndarray, triangles: np.ndarray) -> list[np.ndarray]:
    """[c0, c1 [K], c2 [K, K], c3 [K, K, K]] with volume(w) = c0 + c1 w + w c2 w + c3[w, w, w]."""
    k = basis.shape[0]
    c = [np.zeros(()), np.zeros(k), np.zeros((k, k)), np.zeros((k, k, k))]
    for lo in range(0, len(triangles), MASS_CHUNK):
        tri = triangles[lo : lo + MASS_CHUNK]
        a0, b0, c0 = (mean[tri[:, i]] for i in range(3))  # [T, 3]
        a1, b1, c1 = (basis[:, tri[:, i]] for i in range(3))  # [K, T, 3]
        c[0] += np.einsum("ti,ti->", a0, np.cross(b0, c0))
        c[1] += (np.einsum("kti,ti->k", a1, np.cross(b0, c0)) + np.einsum("ti,kti->k", a0, np.cross(b1, c0[None]))
                 + np.einsum("ti,kti->k", a0, np.cross(b0[None], c1)))
        bc = np.cross(b1[:, None], c1[None])  # [K, K, T, 3]
        c[2] += (np.einsum("pti,qti->pq", a1, np.cross(b1, c0[None]))
                 + np.einsum("pti,qti->pq", a1, np.cross(b0[None], c1)) + np.einsum("ti,pqti->pq", a0, bc))
        c[3] += np.einsum("pti,qrti->pqr", a1, bc)
    scale = M.BODY_DENSITY_KG_M3 / 6.0
    return [x * scale for x in c]


def _symmetric(c3: np.ndarray) -> np.ndarray:
    """The fully symmetric tensor with the same cubic form as c3 (the mean of its 6 transposes)."""
    perms = [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]
    return sum(c3.transpose(p) for p in perms) / 6.0


class Rows(NamedTuple):
    """The vertical and path measurements' affine heights and points, stacked (`_stack_rows`)."""

    r0: np.ndarray  # [R]
    bt: np.ndarray  # [K, R]: heights = w @ bt + r0
    row_map: np.ndarray  # [R, K]: the Jacobian rows of the candidates refinement picks
    ranges: dict  # name -> [(lo, hi, extreme or None)] per end (a path: one range of its points)
    ends: list  # distinct [(lo, hi, extreme, top)]
    verticals: list  # [(column, top end, bottom end)]
    path: tuple | None  # (segment starts [S, 3], stops [S, 3] into R, segments to columns [S, C], columns)


def _near_rows(rows: Rows) -> Rows:
    """`rows` without the extreme candidates that cannot be the extreme while ||w|| <= NEAR_NORM:
    candidate i of a block whose extreme at w = 0 is j stays below it (or above, for a bottom) when
    its height gap exceeds ||b_i - b_j|| NEAR_NORM, since the gap changes by (b_i - b_j) . w. Same
    extremes (and argmax/argmin rows) as `rows` for every such w."""
    keep = np.ones(len(rows.r0), dtype=bool)
    for lo, hi, extreme, _ in rows.ends:
        if extreme:
            keep[lo:hi] = False
    for lo, hi, extreme, top in rows.ends:
        if extreme:
            y, b = rows.r0[lo:hi], rows.row_map[lo:hi]
            j = int(y.argmax() if top else y.argmin())
            gap = y[j] - y if top else y - y[j]
            keep[lo:hi] |= gap <= np.linalg.norm(b - b[j], axis=1) * NEAR_NORM + NEAR_MARGIN
    before = np.concatenate([[0], np.cumsum(keep)])  # old row -> its index among the kept ones
    ranges = {name: [(int(before[lo]), int(before[hi]), extreme) for lo, hi, extreme in parts]
              for name, parts in rows.ranges.items()}
    ends = [(int(before[lo]), int(before[hi]), extreme, top) for lo, hi, extreme, top in rows.ends]
    path = None if rows.path is None else (before[rows.path[0]], before[rows.path[1]], *rows.path[2:])
    return Rows(rows.r0[keep], np.ascontiguousarray(rows.bt[:, keep]), np.ascontiguousarray(rows.row_map[keep]),
                ranges, ends, rows.verticals, path)


class OneBody(NamedTuple):
    """`evaluate_one` of one body: values [M], Jacobian [M, K] (None without its `grad`), and what
    `values_one` of the same weights can reuse: the row stack's heights [R] (None when no vertical
    measurement was asked) and the mass (None when not asked)."""

    values: np.ndarray
    jac: np.ndarray | None
    heights: np.ndarray | None
    mass: float | None


class ReducedMeasurements:
    """Values [M] and Jacobians [M, K] of a MeasurementSet at PCA weights w."""

    def __init__(self, ms: MeasurementSet, mean: np.ndarray, basis: np.ndarray, mass_poly: list[np.ndarray] | None):
        self.ms = ms
        self.k = basis.shape[0]
        mean = mean.reshape(-1, 3)
        self._affine = {}
        for m in ms.measurements:
            if m.kind == "mass":
                self._mass = mass_poly if mass_poly is not None else volume_polynomial(mean, basis, m.triangles)
                k = self.k
                self._cubic2 = _symmetric(self._mass[3]).reshape(k * k, k)  # S as [K*K, K]: S w is one product
                self._c2_sym = self._mass[2] + self._mass[2].T
                # one body's mass terms in one product: S w [K*K], c2^T w and (c2 + c2^T) w [K each]
                self._mass_one_map = np.ascontiguousarray(np.vstack([self._cubic2, self._mass[2].T, self._c2_sym]))
            elif m.kind == "vertical":
                self._affine[m.name] = [self._vertical_row(mean, basis, m.idx[r], m.w[r], top=r == 0) for r in range(2)]
            else:
                p0 = np.einsum("pkc,pk->pc", mean[m.idx], m.w)
                b = np.einsum("spkc,pk->pcs", basis[:, m.idx], m.w)  # [P, 3, K]
                self._affine[m.name] = (p0, b, b.reshape(-1, self.k))
        self._mass_columns = [j for j, m in enumerate(ms.measurements) if m.kind == "mass"]
        self._girths = self._stack_girths()
        self._plans: dict = {}
        self._rows = self._stack_rows()
        self._near = None if self._rows is None else _near_rows(self._rows)

    def _stack_girths(self):
        """All girths' ring points projected on their planes, padded to one array, so every girth
        value of a body is one batched hull (a repeated point changes no hull): 4x faster than
        one girth at a time, and `values` runs once per served body."""
        girths = [m for m in self.ms.measurements if m.kind == "girth"]
        if not girths:
            return None
        size = max(len(m.idx) for m in girths)
        p0 = np.zeros((len(girths), size, 2))
        b = np.zeros((len(girths), size, 2, self.k))
        for g, m in enumerate(girths):
            gp0, gb, _ = self._affine[m.name]
            pad = np.r_[np.arange(len(gp0)), np.full(size - len(gp0), len(gp0) - 1)]
            p0[g] = (gp0 @ m.axes.T)[pad]
            b[g] = np.einsum("pck,ac->pak", gb, m.axes)[pad]
        columns = [self.ms.names.index(m.name) for m in girths]
        # coordinate rows (x of every ring point, then y): the layout `M.hull_lengths` takes
        bt = np.ascontiguousarray(b.transpose(2, 0, 1, 3).reshape(-1, self.k).T)  # [K, 2 * G * P]
        return columns, p0.transpose(2, 0, 1).reshape(-1), bt, size

    def _stack_rows(self):
        """Every vertical and path measurement's affine heights and points as one map, so their
        values for a served body are one product, a reduction per distinct candidate block and
        one product summing the path segments (they cost 4x as much one measurement at a time).
        Returns their `Rows`, or None."""
        names = [m.name for m in self.ms.measurements if m.kind in ("vertical", "path")]
        if not names:
            return None
        r0, rows, plan = self._stack(names)
        column = {name: j for j, name in enumerate(self.ms.names)}
        ends, verticals, starts, stops, paths = [], [], [], [], []
        for name, kind, ranges in plan:
            if kind == "vertical":
                keys = [(*ranges[0], True), (*ranges[1], False)]  # the top's max, the bottom's min
                ends += [key for key in keys if key not in ends]
                verticals.append((column[name], ends.index(keys[0]), ends.index(keys[1])))
                continue
            (lo, hi, _), = ranges
            points = np.arange(lo, hi).reshape(-1, 3)
            starts.append(points[:-1])
            stops.append(points[1:])
            paths.append((column[name], len(points) - 1))
        segments = np.zeros((sum(count for _, count in paths), len(paths)))
        first = np.cumsum([0] + [count for _, count in paths])
        for p, (lo, hi) in enumerate(zip(first[:-1], first[1:])):
            segments[lo:hi, p] = 1.0
        path = (np.concatenate(starts), np.concatenate(stops), segments, [c for c, _ in paths]) if paths else None
        return Rows(r0, np.ascontiguousarray(rows.T), rows, {name: ranges for name, _, ranges in plan}, ends, verticals,
                    path)

    def _stack(self, names: list[str]):
        """`_stack_rows` of some vertical and path measurements. A block of candidate heights that
        several measurements share (the soles of height and leg length) is stacked once."""
        r0, rows, plan, blocks, start = [], [], [], [], 0
        for name in names:
            kind = self.ms[name].kind
            parts = self._affine[name] if kind == "vertical" else [(self._affine[name][0].reshape(-1),
                                                                   self._affine[name][1].reshape(-1, self.k), None)]
            ranges = []
            for y0, by, extreme in parts:
                same = [lo for lo, (b0, bb) in blocks if b0.shape == y0.shape and np.array_equal(b0, y0)
                        and np.array_equal(bb, by)]
                if same:
                    ranges.append((same[0], same[0] + len(y0), extreme))
                    continue
                blocks.append((start, (y0, by)))
                r0.append(y0)
                rows.append(by)
                ranges.append((start, start + len(y0), extreme))
                start += len(y0)
            plan.append((name, kind, ranges))
        return np.concatenate(r0), np.ascontiguousarray(np.vstack(rows)), plan

    def _row_values(self, w: np.ndarray, out: np.ndarray) -> None:
        """The vertical and path measurements (see `_stack_rows`) at weights [n, K] into their
        columns of out [n, M_all]."""
        r0, rows, _, _, ends, verticals, path = self._stack_for(np.einsum("nk,nk->n", w, w).max(initial=0.0))
        y = w @ rows + r0  # [n, R]
        heights = [(y[:, lo:hi].max(axis=1) if top else y[:, lo:hi].min(axis=1)) if extreme else y[:, lo]
                   for lo, hi, extreme, top in ends]
        for j, top, bottom in verticals:
            out[:, j] = (heights[top] - heights[bottom]) * M.M_TO_CM
        if path is not None:
            starts, stops, segments, columns = path
            d = y[:, stops] - y[:, starts]  # [n, S, 3]
            out[:, columns] = np.sqrt(np.einsum("nsi,nsi->ns", d, d)) @ segments * M.M_TO_CM

    @staticmethod
    def _vertical_row(mean: np.ndarray, basis: np.ndarray, idx: np.ndarray, w: np.ndarray, top: bool):
        """(y0 [n], dy/dw [n, K], weights or None): a landmark collapses to one affine height; an
        extreme (the top row's max, the bottom row's min) keeps only candidates within EXTREME_BAND
        of the mean body's extreme (a vertex lower than that cannot become the top of the head
        within the plausible shape range; tests check the reduced and full forms agree on random
        bodies)."""
        if not M._is_extreme(w):
            y0 = mean[idx, 1] @ w
            return np.array([y0]), (w @ basis[:, idx, 1].T)[None], None
        y = mean[idx, 1]
        keep = idx[y.max() - y < EXTREME_BAND] if top else idx[y - y.min() < EXTREME_BAND]
        return mean[keep, 1], np.ascontiguousarray(basis[:, keep, 1].T), True

    # Every evaluation is batched over bodies: weights W [n, K]. One body is n = 1 (same cost), a
    # batch of the `POST /bodies:batch` route is one pass per step instead of n.

    def _mass_batch(self, w: np.ndarray, grad: bool):
        """Mass [n] (and gradient [n, K]) from the symmetrised cubic term: one contraction S w instead
        of three einsums over c3 (the cubic part of the gradient is 3 S[w, w])."""
        c0, c1, c2, _ = self._mass
        k = self.k
        sww = ((w @ self._cubic2.T).reshape(-1, k, k) @ w[..., None])[..., 0]  # [n, K]: S[w, w]
        value = c0 + w @ c1 + ((w @ c2 + sww) * w).sum(axis=1)
        return (value, c1 + w @ self._c2_sym + 3.0 * sww) if grad else (value, None)

    def _points_batch(self, name: str, w: np.ndarray) -> np.ndarray:
        p0, _, flat_b = self._affine[name]
        return p0 + (w @ flat_b.T).reshape(len(w), *p0.shape)  # [n, P, 3]

    def value_and_grad_batch(self, name: str, w: np.ndarray, grad: bool = True):
        """Values [n] and (unless `grad` is False: None) Jacobian rows [n, K] of one girth, path or
        mass measurement (the vertical ones go through `evaluate_batch`'s stacked heights)."""
        m = self.ms[name]
        if m.kind == "mass":
            return self._mass_batch(w, grad)
        p = self._points_batch(name, w)
        flat_b = self._affine[name][2]
        if m.kind == "girth":
            p2 = p @ m.axes.T
            if not grad:  # the value alone: the gradient is the costly part of a girth
                return M._hull_length(p2) * M.M_TO_CM, None
            perimeter, g2 = M.hull_perimeter(p2)
            return perimeter * M.M_TO_CM, ((g2 @ m.axes).reshape(len(w), -1) @ flat_b) * M.M_TO_CM
        length, gp = M.polyline_length(p)
        return length * M.M_TO_CM, (gp.reshape(len(w), -1) @ flat_b) * M.M_TO_CM

    def evaluate_batch(self, w: np.ndarray, names: list[str], grad: bool = True):
        """Values [n, M] and Jacobians [n, M, K] (None without `grad`) of `names` at weights [n, K].
        The vertical measurements' candidate heights are one product with the map the achieved
        values use (`_stack_rows`: one copy in cache for both), planned once per set of names:
        refinement evaluates the same set 2-3 times per body, and one product plus index
        arithmetic costs a third of a call per measurement (measured)."""
        stack = None if self._rows is None else self._stack_for(np.einsum("nk,nk->n", w, w).max(initial=0.0))
        vertical, others = self._plan_of(names, stack)
        n = len(w)
        values = np.empty((n, len(names)))
        jac = np.empty((n, len(names), self.k)) if grad else None
        if vertical:
            r0, bt, b = stack.r0, stack.bt, stack.row_map
            y = w @ bt + r0  # [n, R]
            at = np.arange(n)
            for j, ((t0, t1, top), (b0, b1, bottom)) in vertical:
                ti = t0 + y[:, t0:t1].argmax(axis=1) if top else t0
                bi = b0 + y[:, b0:b1].argmin(axis=1) if bottom else b0
                values[:, j] = (y[at, ti] - y[at, bi]) * M.M_TO_CM
                if grad:
                    jac[:, j] = (b[ti] - b[bi]) * M.M_TO_CM
        for j, name in others:
            value, g = self.value_and_grad_batch(name, w, grad)
            values[:, j] = value
            if grad:
                jac[:, j] = g
        return values, jac

    def evaluate_one(self, w: np.ndarray, names: list[str], grad: bool = True) -> OneBody:
        """`evaluate_batch` of one body's weights [K], the served path. 1-D products (`dot`),
        scalar argmax and the mass's own one-body form: at this size a numpy call's overhead is
        its cost, and the batched 2-D reductions, fancy indexing and matmul wrappers took 2.2-2.5x
        as long for height and weight (measured; a girth's gradient costs the same either way)."""
        stack = None if self._rows is None else self._stack_for(w.dot(w))
        vertical, others = self._plan_of(names, stack)
        values = np.empty(len(names))
        jac = np.empty((len(names), self.k)) if grad else None
        y, mass = None, None
        if vertical:
            b = stack.row_map
            y = w.dot(stack.bt)
            y += stack.r0
            for j, ((t0, t1, top), (b0, b1, bottom)) in vertical:
                ti = t0 + int(y[t0:t1].argmax()) if top else t0
                bi = b0 + int(y[b0:b1].argmin()) if bottom else b0
                values[j] = (y[ti] - y[bi]) * M.M_TO_CM
                if grad:
                    np.subtract(b[ti], b[bi], out=jac[j])
                    jac[j] *= M.M_TO_CM
        for j, name in others:
            if self.ms[name].kind == "mass":
                mass, g = self._mass_one(w, grad)
                values[j] = mass
            else:
                value, g = self.value_and_grad_batch(name, w[None], grad)
                values[j], g = value[0], None if g is None else g[0]
            if grad:
                jac[j] = g
        return OneBody(values, jac, y, mass)

    def _mass_one(self, w: np.ndarray, grad: bool):
        """`_mass_batch` of one body's weights [K]: (mass, gradient [K] or None)."""
        c0, c1 = self._mass[:2]
        k2 = self.k * self.k
        terms = self._mass_one_map.dot(w)
        sww = terms[:k2].reshape(self.k, self.k).dot(w)  # S[w, w]
        value = c0 + w.dot(c1) + w.dot(terms[k2 : k2 + self.k] + sww)
        return (value, c1 + terms[k2 + self.k :] + 3.0 * sww) if grad else (value, None)

    def _stack_for(self, norm2: float) -> Rows:
        """The rows to evaluate weights of squared norm at most `norm2` with."""
        return self._near if norm2 <= NEAR_NORM * NEAR_NORM else self._rows

    def _plan_of(self, names: list[str], stack: Rows | None):
        """The cached `_plan` of a set of names in one of the row stacks."""
        key = (tuple(names), stack is self._near)
        plan = self._plans.get(key)
        if plan is None:
            if len(self._plans) >= MAX_PLANS:  # bounded however many distinct sets clients send
                self._plans.clear()
            plan = self._plans[key] = self._plan(key[0], stack)
        return plan

    def _plan(self, names: tuple[str, ...], stack: Rows | None):
        """([(column, row ranges in the stack's map)] of the vertical names, [(column, name)] of
        the others)."""
        vertical = [(j, stack.ranges[name]) for j, name in enumerate(names) if self.ms[name].kind == "vertical"]
        others = [(j, name) for j, name in enumerate(names) if self.ms[name].kind != "vertical"]
        return vertical, others

    def evaluate(self, w: np.ndarray, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """Values [M] and Jacobian [M, K] of one body's weights [K]."""
        values, jac = self.evaluate_batch(w[None], names)
        return values[0], jac[0]

    def values_batch(self, w: np.ndarray) -> np.ndarray:
        """Every measurement [n, M_all] (in `ms.names` order) of weights [n, K]."""
        n = len(w)
        out = np.empty((n, len(self.ms.measurements)))
        if self._girths is not None:
            columns, p0, bt, size = self._girths
            flat = np.moveaxis((w @ bt + p0).reshape(n, 2, -1), 1, 0).reshape(2, -1)  # [2, n*G*P]
            out[:, columns] = M.hull_lengths(flat, size).reshape(n, -1) * M.M_TO_CM
        if self._rows is not None:
            self._row_values(w, out)
        for j in self._mass_columns:
            out[:, j] = self._mass_batch(w, grad=False)[0]
        return out

    def values_one(self, w: np.ndarray, known: OneBody | None = None) -> np.ndarray:
        """`values_batch` of one body's weights [K], the served body's achieved values [M_all]:
        1-D products and scalar reductions, as `evaluate_one`; `known` (`evaluate_one` of the
        same weights, refinement's last) lends its heights and mass instead of recomputing them."""
        out = np.empty(len(self.ms.measurements))
        if self._girths is not None:
            columns, p0, bt, size = self._girths
            flat = w.dot(bt)
            flat += p0
            out[columns] = M.hull_lengths(flat.reshape(2, -1), size) * M.M_TO_CM
        if self._rows is not None:
            r0, bt, _, _, ends, verticals, path = self._stack_for(w.dot(w))
            y = None if known is None else known.heights
            if y is None:
                y = w.dot(bt)
                y += r0
            heights = [(y[lo:hi].max() if top else y[lo:hi].min()) if extreme else y[lo]
                       for lo, hi, extreme, top in ends]
            for j, top, bottom in verticals:
                out[j] = (heights[top] - heights[bottom]) * M.M_TO_CM
            if path is not None:
                starts, stops, segments, columns = path
                d = y[stops] - y[starts]  # [S, 3]
                out[columns] = np.sqrt(np.einsum("si,si->s", d, d)).dot(segments) * M.M_TO_CM
        for j in self._mass_columns:
            out[j] = known.mass if known is not None and known.mass is not None else self._mass_one(w, grad=False)[0]
        return out

    def values(self, w: np.ndarray) -> dict[str, float]:
        """Every measurement of one body's weights [K], by name."""
        return dict(zip(self.ms.names, self.values_one(w).tolist()))
