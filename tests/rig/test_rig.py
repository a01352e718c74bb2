"""Rigs as weighted vertex combinations: hierarchy, placement, floor root, 4-influence weights."""

from __future__ import annotations

import numpy as np
import pytest

from service.body.assets import BODY_VERTEX_COUNT, TOTAL_VERTEX_COUNT, load_assets
from service.body.template import load_template
from service.rig import RIG_NAMES, load_rig
from service.rig.rig import INFLUENCES, build_rig


def standing(vertices: np.ndarray) -> np.ndarray:
    """Shift a body so its lowest body vertex is at y = 0."""
    return vertices - np.array([0.0, vertices[:BODY_VERTEX_COUNT, 1].min(), 0.0])


@pytest.fixture(scope="module")
def base() -> np.ndarray:
    return standing(load_template().base_vertices)


def rig_file_bones(name: str) -> dict:
    data = load_assets().rig_json(name)
    return data["bones"] if isinstance(data.get("bones"), dict) else data


def floor_point(vertices: np.ndarray) -> np.ndarray:
    groups = load_template().joint_groups
    ankles = np.concatenate([groups["joint-l-ankle"], groups["joint-r-ankle"]])
    return vertices[ankles].mean(axis=0) * [1.0, 0.0, 1.0]


def test_rig_names():
    assert RIG_NAMES == ("game_engine", "mixamo", "cmu_mb", "default")
    with pytest.raises(ValueError, match="unknown rig"):
        load_rig("nope")


@pytest.mark.parametrize("name", RIG_NAMES)
def test_hierarchy(name):
    rig = load_rig(name)
    assert load_rig(name) is rig  # cached per process
    file_bones = rig_file_bones(name)
    J = rig.joint_count
    assert len(set(rig.bones)) == J
    assert rig.parents[0] == -1 and np.all(rig.parents[1:] >= 0)
    assert np.all(rig.parents[1:] < np.arange(1, J))  # parents first
    expected = set(file_bones) | ({rig.bones[0]} if rig.synthetic_root else set())
    assert set(rig.bones) == expected
    for j, bone in enumerate(rig.bones):
        if bone in file_bones and file_bones[bone]["parent"]:
            assert rig.bones[rig.parents[j]] == file_bones[bone]["parent"]
            assert rig.roll[j] == pytest.approx(file_bones[bone]["roll"])
    for array in (rig.head_idx, rig.head_w, rig.tail_idx, rig.tail_w):
        assert array.shape[0] == J
    np.testing.assert_allclose(rig.head_w.sum(axis=1), 1.0)
    np.testing.assert_allclose(rig.tail_w.sum(axis=1), 1.0)
    assert rig.head_idx.max() < TOTAL_VERTEX_COUNT and rig.roll.shape == (J,)


def test_floor_roots():
    """game_engine keeps its Root; the others get a synthetic root (default has a `root` bone)."""
    assert load_rig("game_engine").bones[:2] == ("Root", "pelvis") and not load_rig("game_engine").synthetic_root
    assert load_rig("mixamo").bones[:2] == ("root", "mixamorig:Hips")
    assert load_rig("cmu_mb").bones[:2] == ("root", "Hips")
    assert load_rig("default").bones[:2] == ("floor_root", "root")
    for name in ("mixamo", "cmu_mb", "default"):
        rig = load_rig(name)
        assert rig.synthetic_root and rig.roll[0] == 0.0
        assert not np.any((rig.skin_joints == 0) & (rig.skin_weights > 0))  # no skin weights


@pytest.mark.parametrize("name", RIG_NAMES)
def test_placement(name, base):
    """Heads follow the rig file's strategies; batched; linear in the body; root on the floor."""
    rig = load_rig(name)
    groups = load_template().joint_groups
    file_bones = rig_file_bones(name)
    heads, tails = rig.heads(base), rig.tails(base)
    assert heads.shape == tails.shape == (rig.joint_count, 3)
    for j, bone in enumerate(rig.bones[1:], start=1):
        for spec, got in ((file_bones[bone]["head"], heads[j]), (file_bones[bone]["tail"], tails[j])):
            if spec["strategy"] == "CUBE":
                want = base[groups[spec["cube_name"]]].mean(axis=0)
            elif spec["strategy"] == "MEAN":
                want = base[spec["vertex_indices"]].mean(axis=0)
            else:
                want = base[spec["vertex_index"]]
            np.testing.assert_allclose(got, want, atol=1e-12)
    np.testing.assert_allclose(heads[0], floor_point(base), atol=1e-12)
    assert tails[0, 1] == 0.0 and tails[0, 2] > heads[0, 2] + 0.05  # points forward along the floor
    rng = np.random.default_rng(0)
    batch = base[None] * rng.uniform(0.8, 1.2, (2, 3, 1, 3))
    batched = rig.heads(batch)
    assert batched.shape == (2, 3, rig.joint_count, 3)
    np.testing.assert_allclose(batched[1, 2], rig.heads(batch[1, 2]), atol=1e-12)
    np.testing.assert_allclose(rig.heads(base * 1.1), heads * 1.1, atol=1e-12)
    shift = np.array([0.3, 0.0, -0.2])
    np.testing.assert_allclose(rig.heads(base + shift), heads + shift, atol=1e-12)


def test_game_engine_root_stays_on_the_floor(base):
    """The file's Root (joint-ground vertices) drifts under targets; the fitted Root does not."""
    assets = load_assets()
    idx, delta = assets.target("legs/upperlegs-height-decr")
    body = base.copy()
    body[idx] += delta
    body = standing(body)
    spec = rig_file_bones("game_engine")["Root"]["head"]
    assert spec["strategy"] == "MEAN" and abs(body[spec["vertex_indices"], 1].mean()) > 0.01
    np.testing.assert_allclose(load_rig("game_engine").heads(body)[0], floor_point(body), atol=1e-12)


@pytest.mark.parametrize("name", RIG_NAMES)
def test_skin_weights(name):
    """Four largest weights of each vertex from the weights file, renormalised, descending."""
    assets = load_assets()
    rig = load_rig(name)
    assert rig.skin_joints.shape == rig.skin_weights.shape == (TOTAL_VERTEX_COUNT, INFLUENCES)
    np.testing.assert_allclose(rig.skin_weights.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(rig.skin_weights >= 0) and np.all(np.diff(rig.skin_weights, axis=1) <= 0)
    assert np.all(rig.skin_weights[:BODY_VERTEX_COUNT, 0] > 0)
    assert np.all(rig.skin_joints[rig.skin_weights == 0] == 0)  # padding
    file_bones = [str(b) for b in assets[f"weights_{name}_bones"]]
    assert set(file_bones) <= set(rig.bones)  # no weights for bones the rig lacks
    dense = np.zeros((TOTAL_VERTEX_COUNT, rig.joint_count))
    to_joint = np.array([rig.index(b) for b in file_bones])
    dense[assets[f"weights_{name}_vertex"], to_joint[assets[f"weights_{name}_bone"]]] = assets[
        f"weights_{name}_weight"
    ]
    top = -np.sort(-dense, axis=1)[:, :INFLUENCES]
    np.testing.assert_allclose(rig.skin_weights, top / top.sum(axis=1, keepdims=True), atol=1e-6)
    rows = np.arange(TOTAL_VERTEX_COUNT)[:, None]
    used = rig.skin_weights > 0
    np.testing.assert_allclose(dense[rows, rig.skin_joints][used], (top * 1.0)[used], atol=1e-7)
    assert np.array_equal(rig.deforming, dense[:BODY_VERTEX_COUNT].max(axis=0) > 0)


def test_mixamo_weights_renormalised_and_noted():
    rig = load_rig("mixamo")
    assert any("renormalised" in note for note in rig.notes)
    assert not any("renormalised" in note for note in load_rig("game_engine").notes)


def test_deterministic_build():
    a, b = build_rig("cmu_mb", load_assets()), load_rig("cmu_mb")
    assert a.bones == b.bones
    for field in ("parents", "head_idx", "head_w", "tail_idx", "tail_w", "skin_joints", "skin_weights", "roll"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
