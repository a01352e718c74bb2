"""The retarget's target on a body: support points equal a plain scan of every vertex, and the
per-rig caches behind them are safe to share."""

from __future__ import annotations

import numpy as np
import pytest

from service.assembly import targets
from service.assembly.targets import _lowest_along, _skin, _sphere_directions, target_from_body
from service.body.assets import BODY_VERTEX_COUNT, load_assets
from service.motion.anatomy import analyse_skeleton
from service.motion.skeleton import children, subtree
from service.rig.rig import load_rig


@pytest.fixture(scope="module")
def body() -> np.ndarray:
    return load_assets().standing_base_vertices()


def _scanned(directions: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Every point's products: the reference `_lowest_along` must reproduce."""
    return np.unique(np.argmin(directions @ points.T, axis=1))


@pytest.mark.parametrize("limit", [0, 10**9])  # always the hull / always the scan
def test_lowest_along_is_the_plain_scan(body, monkeypatch, limit):
    monkeypatch.setattr(targets, "_SCAN_LIMIT", limit)
    rig = load_rig("game_engine")
    directions = _sphere_directions(2048)
    for bone in ("foot_l", "ball_r", "hand_l", "lowerarm_r"):
        points = body[:BODY_VERTEX_COUNT][_skin(rig, BODY_VERTEX_COUNT).members((rig.index(bone),), False)]
        np.testing.assert_array_equal(_lowest_along(directions, points), _scanned(directions, points))
    flat = np.c_[np.random.default_rng(0).random((50, 2)), np.zeros(50)]  # qhull refuses it: scanned
    np.testing.assert_array_equal(_lowest_along(directions, flat), _scanned(directions, flat))


def test_sole_candidates_are_every_foot_part_scanned(body):
    """The cached vertex sets give the same sole points as sets made afresh from the rig's weights."""
    rig = load_rig("game_engine")
    target = target_from_body(body, rig)
    parents = np.asarray(rig.parents)
    anatomy = analyse_skeleton(parents, target.rest, dict(enumerate(target.tails)))
    joints, weights = np.asarray(rig.skin_joints[:BODY_VERTEX_COUNT]), np.asarray(rig.skin_weights[:BODY_VERTEX_COUNT])
    dominant = joints[np.arange(len(joints)), np.argmax(weights, axis=1)]
    directions = _sphere_directions(2048)
    expected = []
    for side in ("l", "r"):
        foot = subtree(children(parents), anatomy.chains[f"foot_{side}"].joints[0])
        for part in [foot] + [[j] for j in foot]:
            members = np.flatnonzero(np.isin(joints, part).any(axis=1) if len(part) > 1 else dominant == part[0])
            expected.append(members[_scanned(directions, body[members])])
    np.testing.assert_array_equal(target.sole_points, body[np.unique(np.concatenate(expected))])
    np.testing.assert_allclose(target.sole_weights.sum(axis=1), 1.0)


def test_cached_arrays_are_read_only(body):
    rig = load_rig("game_engine")
    target_from_body(body, rig)
    skin = _skin(rig, BODY_VERTEX_COUNT)
    assert _skin(rig, BODY_VERTEX_COUNT) is skin  # kept per rig and vertex count
    members = skin.members((rig.index("foot_l"),), False)
    assert skin.members((rig.index("foot_l"),), False) is members
    for shared in (members, _sphere_directions(512), skin.dominant):
        with pytest.raises(ValueError):
            shared[0] = 0
