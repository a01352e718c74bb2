"""Vectorised unit-quaternion maths on numpy arrays.

Quaternions are float arrays of shape ``[..., 4]`` in glTF order ``(x, y, z, w)``
(the same as ``scipy.spatial.transform.Rotation.as_quat``).  Every function
broadcasts over the leading dimensions, so a whole clip ``[frames, joints, 4]``
is processed in one call instead of a Python loop.  Rotations act on column
vectors: ``rotate(multiply(a, b), v) == rotate(a, rotate(b, v))``.
"""

from __future__ import annotations

import numpy as np

_AXES = {"X": 0, "Y": 1, "Z": 2}
_NEAR_ONE = 1.0 - 1e-9


def identity(shape: tuple[int, ...] = ()) -> np.ndarray:
    """Identity rotations of the given leading shape."""
    q = np.zeros((*shape, 4))
    q[..., 3] = 1.0
    return q


def multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b``: apply ``b`` first, then ``a``.

    Components are written into one preallocated array: about twice as fast as stacking four
    temporaries, and this is the inner loop of forward kinematics and retargeting."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    return _hamilton(a[..., 0], a[..., 1], a[..., 2], a[..., 3], b, np.broadcast_shapes(a.shape, b.shape))


def conjugate_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``conjugate(a) * b`` without building the conjugate (a's rotation undone after b)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    return _hamilton(-a[..., 0], -a[..., 1], -a[..., 2], a[..., 3], b, np.broadcast_shapes(a.shape, b.shape))


def _hamilton(ax, ay, az, aw, b: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(shape)
    out[..., 0] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 1] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 2] = aw * bz + ax * by - ay * bx + az * bw
    out[..., 3] = aw * bw - ax * bx - ay * by - az * bz
    return out


def conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate; the inverse rotation for unit quaternions."""
    out = np.array(q, dtype=float, copy=True)
    out[..., :3] *= -1.0
    return out


def inverse(q: np.ndarray) -> np.ndarray:
    """Multiplicative inverse, valid for non-unit quaternions too."""
    q = np.asarray(q, dtype=float)
    return conjugate(q) / np.sum(q * q, axis=-1, keepdims=True)


def normalize(q: np.ndarray) -> np.ndarray:
    """Scale to unit length; zero quaternions become the identity rather than NaN."""
    q = np.asarray(q, dtype=float)
    norm = np.sqrt(np.einsum("...i,...i->...", q, q))[..., None]
    if np.all(norm > 1e-12):  # the usual case: one division, no masks
        return q / norm
    return np.where(norm > 1e-12, q / np.where(norm > 1e-12, norm, 1.0), identity())


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v [..., 3]`` by unit quaternions ``q [..., 4]``.

    Uses ``v + 2w(u x v) + 2u x (u x v)`` written out per component (no matrices, no np.cross
    temporaries: the hot path of forward kinematics)."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    vx, vy, vz = v[..., 0], v[..., 1], v[..., 2]
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    out = np.empty(np.broadcast_shapes(q.shape[:-1] + (3,), v.shape))
    out[..., 0] = vx + w * tx + (y * tz - z * ty)
    out[..., 1] = vy + w * ty + (z * tx - x * tz)
    out[..., 2] = vz + w * tz + (x * ty - y * tx)
    return out


def cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Cross products of vectors ``[..., 3]``: np.cross's values without its argument handling,
    which costs more than the arithmetic on the few hundred vectors of a leg IK pass."""
    u = np.asarray(u, dtype=float)
    v = np.asarray(v, dtype=float)
    out = np.empty(np.broadcast_shapes(u.shape, v.shape))
    out[..., 0] = u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1]
    out[..., 1] = u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2]
    out[..., 2] = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    return out


def unit(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Vectors ``[..., 3]`` scaled to unit length; shorter than ``eps`` they have no direction and
    become zero (a zero bone then fails every alignment test instead of pointing anywhere)."""
    v = np.asarray(v, dtype=float)
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(norm > eps, v / np.where(norm > eps, norm, 1.0), 0.0)


def from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation of ``angle`` radians about ``axis [..., 3]`` (normalised here)."""
    axis = np.asarray(axis, dtype=float)
    half = 0.5 * np.asarray(angle, dtype=float)[..., None]
    xyz = axis / np.linalg.norm(axis, axis=-1, keepdims=True) * np.sin(half)
    return np.concatenate([xyz, np.broadcast_to(np.cos(half), (*xyz.shape[:-1], 1))], axis=-1)


def to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` of unit quaternions (entries written into one array: the
    skinning hot path converts every frame's bones)."""
    q = np.asarray(q, dtype=float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def from_matrix(m: np.ndarray) -> np.ndarray:
    """Unit quaternions (w >= 0) of rotation matrices ``[..., 3, 3]``.

    Shepperd's method: of the four algebraically equivalent formulas, use the one
    whose leading term is largest, so no division by a near-zero component happens.
    """
    m = np.asarray(m, dtype=float)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    candidates = np.stack(
        [
            np.stack([1 + m00 - m11 - m22, m01 + m10, m02 + m20, m21 - m12], -1),
            np.stack([m01 + m10, 1 - m00 + m11 - m22, m12 + m21, m02 - m20], -1),
            np.stack([m02 + m20, m12 + m21, 1 - m00 - m11 + m22, m10 - m01], -1),
            np.stack([m21 - m12, m02 - m20, m10 - m01, 1 + m00 + m11 + m22], -1),
        ],
        axis=-2,
    )
    best = np.argmax(np.stack([m00, m11, m22, m00 + m11 + m22], -1), axis=-1)
    q = np.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def _axis_indices(order: str) -> list[int]:
    try:
        return [_AXES[c] for c in order.upper()]
    except KeyError:
        raise ValueError(f"rotation order {order!r} may only contain X, Y and Z") from None


def from_euler(angles: np.ndarray, order: str) -> np.ndarray:
    """Quaternions from Euler angles in radians, intrinsic, as BVH applies them.

    ``angles[..., i]`` rotates about axis ``order[i]`` and the result is
    ``R = R_order[0] @ R_order[1] @ ...`` (so the last listed axis acts first on a
    vector).  ``order`` may list one to three axes, e.g. ``"ZYX"`` or ``"Z"``.
    """
    angles = np.asarray(angles, dtype=float)
    axes = _axis_indices(order)
    if angles.shape[-1] != len(axes):
        raise ValueError(f"{len(axes)} angles expected for order {order!r}, got {angles.shape[-1]}")
    # Angle index first and contiguous: every later operation then streams memory.
    half = np.multiply(np.moveaxis(angles, -1, 0), 0.5, order="C")
    sin, cos = np.sin(half), np.cos(half)
    x, y, z, w, done = _first_two(axes, sin, cos)
    # Right-multiplying by an elementary rotation only mixes component pairs,
    # which is far cheaper on whole clips than a general Hamilton product.
    for i in range(done, len(axes)):
        axis, s, c = axes[i], sin[i], cos[i]
        if axis == 0:
            x, y, z, w = c * x + s * w, c * y + s * z, c * z - s * y, c * w - s * x
        elif axis == 1:
            x, y, z, w = c * x - s * z, c * y + s * w, c * z + s * x, c * w - s * y
        else:
            x, y, z, w = c * x + s * y, c * y - s * x, c * z + s * w, c * w - s * z
    return np.stack([x, y, z, w], axis=-1)


def _first_two(axes: list[int], sin: np.ndarray, cos: np.ndarray) -> tuple[np.ndarray, ...]:
    """Components of the first one or two elementary rotations, in closed form.

    ``sin`` and ``cos`` hold the half angles with the angle index first.
    """
    zero = np.zeros(sin.shape[1:])
    comps = [zero, zero, zero, cos[0]]
    comps[axes[0]] = sin[0]
    if len(axes) < 2 or axes[1] == axes[0]:
        return (*comps, 1)
    a, b = axes[0], axes[1]
    s0, c0, s1, c1 = sin[0], cos[0], sin[1], cos[1]
    comps = [zero, zero, zero, c0 * c1]
    comps[a], comps[b] = s0 * c1, c0 * s1
    comps[3 - a - b] = s0 * s1 if (b - a) % 3 == 1 else -(s0 * s1)  # i*j = k, j*i = -k
    return (*comps, 2)


def to_euler(q: np.ndarray, order: str) -> np.ndarray:
    """Inverse of :func:`from_euler` for three distinct axes; radians ``[..., 3]``.

    The middle angle lies in [-pi/2, pi/2].  At gimbal lock the last angle is set
    to zero and the first one carries the whole remaining rotation.
    """
    a, b, c = _axis_indices(order)
    if len({a, b, c}) != 3:
        raise ValueError(f"to_euler needs three distinct axes, got {order!r}")
    sign = 1.0 if (b - a) % 3 == 1 else -1.0  # +1 for cyclic orders XYZ, YZX, ZXY
    m = to_matrix(q)
    sin_b = sign * m[..., a, c]
    cos_b = np.hypot(m[..., a, a], m[..., a, b])
    middle = np.arctan2(sin_b, cos_b)
    locked = cos_b < 1e-9
    first = np.where(
        locked,
        np.arctan2(sign * m[..., c, b], m[..., b, b]),
        np.arctan2(-sign * m[..., b, c], m[..., c, c]),
    )
    last = np.where(locked, 0.0, np.arctan2(-sign * m[..., a, b], m[..., a, a]))
    return np.stack([first, middle, last], axis=-1)


def between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Shortest-arc rotation taking direction ``u`` onto direction ``v`` ``[..., 3]``.

    For (nearly) opposite vectors the arc is not unique; a half turn about an
    axis perpendicular to ``u`` is returned instead of a NaN. Components are written out (a hot
    path of retargeting); the half-turn fallback is computed only where it is needed.
    """
    u = np.asarray(u, dtype=float)
    v = np.asarray(v, dtype=float)
    u = u / np.sqrt(np.einsum("...i,...i->...", u, u))[..., None]
    v = v / np.sqrt(np.einsum("...i,...i->...", v, v))[..., None]
    u, v = np.broadcast_arrays(u, v)
    out = np.empty(u.shape[:-1] + (4,))
    out[..., 0] = u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1]
    out[..., 1] = u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2]
    out[..., 2] = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    out[..., 3] = 1.0 + np.einsum("...i,...i->...", u, v)
    opposite = out[..., 3] < 1e-9
    if np.any(opposite):
        uo = u[opposite]
        # Cross with the basis axis least aligned with u gives a safe perpendicular.
        least = np.eye(3)[np.argmin(np.abs(uo), axis=-1)]
        out[opposite] = np.concatenate([np.cross(uo, least), np.zeros((len(uo), 1))], axis=-1)
    return out / np.sqrt(np.einsum("...i,...i->...", out, out))[..., None]


def slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Spherical interpolation from ``a`` (t=0) to ``b`` (t=1) along the shorter arc.

    ``t`` broadcasts against the leading dimensions of ``a`` and ``b``. The weights are left
    undivided by sin(theta), a common factor the final normalisation removes, and the sign of
    ``b`` (shorter arc) is folded into its weight: no ``[..., 4]`` temporaries but the blend
    itself (resampling every clip runs this).
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    t = np.asarray(t, dtype=float)[..., None]
    dot = np.einsum("...i,...i->...", a, b)[..., None]
    sign = np.where(dot < 0, -1.0, 1.0)
    dot = np.abs(dot)
    theta = np.arccos(np.minimum(dot, 1.0))
    u = 1.0 - t
    wa, wb = np.sin(u * theta), np.sin(t * theta)
    close = dot > _NEAR_ONE  # tiny arcs: linear blend is exact to rounding and avoids 0/0
    if np.any(close):
        wa, wb = np.where(close, u, wa), np.where(close, t, wb)
    return normalize(wa * a + (wb * sign) * b)


def make_continuous(q: np.ndarray, axis: int = 0) -> np.ndarray:
    """Flip signs so consecutive quaternions along ``axis`` (time) have dot >= 0.

    ``q`` and ``-q`` are the same rotation, but interpolation, filtering and
    glTF sampler output need a sign-continuous track.
    """
    q = np.moveaxis(np.asarray(q, dtype=float), axis, 0)
    if q.shape[0] < 2:
        return np.moveaxis(q.copy(), 0, axis)
    dots = np.einsum("...i,...i->...", q[1:], q[:-1])  # no [F, J, 4] temporary
    flips = np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)
    signs = np.concatenate([np.ones_like(flips[:1]), flips], axis=0)
    return np.moveaxis(q * signs[..., None], 0, axis)


def angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in radians (0..pi) of the rotation taking ``a`` to ``b``.

    Computed with atan2 of the relative rotation, which stays accurate for tiny
    angles where ``2*arccos(|dot|)`` loses half its digits.
    """
    rel = multiply(conjugate(a), b)
    return 2.0 * np.arctan2(np.linalg.norm(rel[..., :3], axis=-1), np.abs(rel[..., 3]))
