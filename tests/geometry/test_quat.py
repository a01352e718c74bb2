"""Quaternion utilities checked against scipy's Rotation (same x, y, z, w layout)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from service.geometry import quat

RNG = np.random.default_rng(1234)
ORDERS = ["".join(p) for p in itertools.permutations("XYZ")]


def random_quats(*shape: int) -> np.ndarray:
    q = RNG.normal(size=(*shape, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def same_rotation(a: np.ndarray, b: np.ndarray, atol: float = 1e-10) -> bool:
    """q and -q are the same rotation."""
    dot = np.abs(np.sum(a * b, axis=-1))
    return bool(np.all(np.abs(dot - 1.0) < atol))


def test_multiply_matches_scipy_composition() -> None:
    a, b = random_quats(5, 7), random_quats(5, 7)
    expected = (Rotation.from_quat(a.reshape(-1, 4)) * Rotation.from_quat(b.reshape(-1, 4))).as_quat()
    assert same_rotation(quat.multiply(a, b).reshape(-1, 4), expected)


def test_multiply_broadcasts_single_quaternion_over_batch() -> None:
    a, b = random_quats(4), random_quats(3, 4)
    out = quat.multiply(a, b)
    assert out.shape == (3, 4, 4)
    assert same_rotation(out[2, 1], quat.multiply(a[1], b[2, 1]))


def test_conjugate_and_inverse() -> None:
    q = random_quats(10)
    assert same_rotation(quat.multiply(q, quat.conjugate(q)), quat.identity((10,)))
    scaled = 3.0 * q
    np.testing.assert_allclose(quat.multiply(scaled, quat.inverse(scaled)), quat.identity((10,)), atol=1e-12)


def test_normalize_handles_zero() -> None:
    out = quat.normalize(np.array([[0.0, 0, 0, 0], [0, 0, 2, 0]]))
    np.testing.assert_allclose(out, [[0, 0, 0, 1], [0, 0, 1, 0]])


def test_rotate_matches_scipy() -> None:
    q, v = random_quats(20), RNG.normal(size=(20, 3))
    np.testing.assert_allclose(quat.rotate(q, v), Rotation.from_quat(q).apply(v), atol=1e-12)


def test_from_axis_angle_matches_rotvec() -> None:
    axis, ang = RNG.normal(size=(8, 3)), RNG.uniform(-np.pi, np.pi, 8)
    expected = Rotation.from_rotvec(axis / np.linalg.norm(axis, axis=1, keepdims=True) * ang[:, None])
    assert same_rotation(quat.from_axis_angle(axis, ang), expected.as_quat())
    # One axis broadcast over many angles.
    assert quat.from_axis_angle([0, 0, 1], ang).shape == (8, 4)


def test_matrix_round_trip_and_scipy() -> None:
    q = random_quats(50)
    m = quat.to_matrix(q)
    np.testing.assert_allclose(m, Rotation.from_quat(q).as_matrix(), atol=1e-12)
    assert same_rotation(quat.from_matrix(m), q)
    assert np.all(quat.from_matrix(m)[:, 3] >= 0)


def test_from_matrix_half_turns() -> None:
    """Trace -1 matrices are where naive formulas divide by zero."""
    m = np.stack([np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])])
    assert same_rotation(quat.from_matrix(m), np.eye(4)[:3])


@pytest.mark.parametrize("order", ORDERS)
def test_from_euler_is_intrinsic_like_bvh(order: str) -> None:
    angles = RNG.uniform(-np.pi, np.pi, (30, 3))
    # scipy: upper-case letters are intrinsic rotations, R = R_a0 @ R_a1 @ R_a2.
    assert same_rotation(quat.from_euler(angles, order), Rotation.from_euler(order, angles).as_quat())
    manual = np.eye(3)
    for axis, a in zip(order, angles[0]):
        manual = manual @ Rotation.from_euler(axis.lower(), a).as_matrix()
    np.testing.assert_allclose(quat.to_matrix(quat.from_euler(angles[0], order)), manual, atol=1e-12)


def test_from_euler_partial_orders() -> None:
    angles = RNG.uniform(-np.pi, np.pi, (6, 2))
    assert same_rotation(quat.from_euler(angles, "zx"), Rotation.from_euler("ZX", angles).as_quat())
    with pytest.raises(ValueError):
        quat.from_euler(angles, "XYZ")
    with pytest.raises(ValueError):
        quat.from_euler(angles, "XW")


@pytest.mark.parametrize("order", ORDERS)
def test_to_euler_round_trip(order: str) -> None:
    q = random_quats(200)
    angles = quat.to_euler(q, order)
    assert np.all(np.abs(angles[:, 1]) <= np.pi / 2 + 1e-12)
    assert same_rotation(quat.from_euler(angles, order), q)


@pytest.mark.parametrize("order", ORDERS)
def test_to_euler_gimbal_lock(order: str) -> None:
    angles = np.array([[0.3, np.pi / 2, 0.4], [-1.0, -np.pi / 2, 0.25]])
    q = quat.from_euler(angles, order)
    assert same_rotation(quat.from_euler(quat.to_euler(q, order), order), q, atol=1e-9)


def test_between_shortest_arc_and_opposite() -> None:
    u, v = RNG.normal(size=(40, 3)), RNG.normal(size=(40, 3))
    q = quat.between(u, v)
    vn = v / np.linalg.norm(v, axis=1, keepdims=True)
    un = u / np.linalg.norm(u, axis=1, keepdims=True)
    np.testing.assert_allclose(quat.rotate(q, un), vn, atol=1e-12)
    # Shortest arc: the rotation angle equals the angle between the vectors.
    expected_angle = np.arccos(np.clip(np.sum(un * vn, axis=1), -1, 1))
    np.testing.assert_allclose(Rotation.from_quat(q).magnitude(), expected_angle, atol=1e-9)
    opposite = np.array([[1.0, 0, 0], [0, 0, 2], [0.3, -0.2, 0.9]])
    q = quat.between(opposite, -opposite)
    assert np.all(np.isfinite(q))
    np.testing.assert_allclose(
        quat.rotate(q, opposite), -opposite, atol=1e-12
    )


def test_slerp_matches_scipy_and_takes_short_path() -> None:
    a, b = random_quats(), random_quats()
    times = np.linspace(0, 1, 11)
    expected = Slerp([0, 1], Rotation.from_quat([a, b]))(times).as_quat()
    got = quat.slerp(a, -b, times)  # -b is the same rotation: must not take the long way
    assert same_rotation(got, expected, atol=1e-9)


def test_slerp_batched_and_nearly_equal() -> None:
    a = random_quats(6)
    b = quat.normalize(a + 1e-12)
    out = quat.slerp(a, b, np.full(6, 0.5))
    assert out.shape == (6, 4) and np.all(np.isfinite(out))
    assert same_rotation(out, a, atol=1e-9)
    c = random_quats(6)
    mid = quat.slerp(a, c, 0.5)
    np.testing.assert_allclose(quat.angle(a, mid), quat.angle(mid, c), atol=1e-9)


def test_make_continuous_over_time_axis() -> None:
    base = quat.from_axis_angle([0, 1, 0], np.linspace(0, 6 * np.pi, 100))  # crosses w=0
    track = np.stack([base, base], axis=1) * RNG.choice([-1.0, 1.0], size=(100, 2, 1))
    fixed = quat.make_continuous(track, axis=0)
    assert np.all(np.sum(fixed[1:] * fixed[:-1], axis=-1) > 0)
    assert same_rotation(fixed, track)
    assert quat.make_continuous(track[:1]).shape == (1, 2, 4)


def test_angle_matches_scipy_and_is_accurate_when_small() -> None:
    a, b = random_quats(25), random_quats(25)
    expected = (Rotation.from_quat(a).inv() * Rotation.from_quat(b)).magnitude()
    np.testing.assert_allclose(quat.angle(a, b), expected, atol=1e-10)
    np.testing.assert_allclose(quat.angle(a, -a), 0.0, atol=1e-12)
    tiny = quat.multiply(a, quat.from_axis_angle([1, 0, 0], 1e-9))
    np.testing.assert_allclose(quat.angle(a, tiny), 1e-9, rtol=1e-5)


def test_unit_vectors_and_zero_vectors() -> None:
    v = np.array([[3.0, 0.0, 4.0], [0.0, 0.0, 0.0], [1e-13, 0.0, 0.0]])
    np.testing.assert_allclose(quat.unit(v), [[0.6, 0.0, 0.8], [0, 0, 0], [0, 0, 0]])  # no direction: zero
    np.testing.assert_allclose(quat.unit([0.0, 2e-6, 0.0], eps=1e-6), [0.0, 1.0, 0.0])
    assert not np.any(quat.unit([0.0, 5e-7, 0.0], eps=1e-6))
