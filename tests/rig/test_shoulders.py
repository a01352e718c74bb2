"""The shoulder hump (deltoid rising above the acromion as the arm is lowered) and its fix."""

from __future__ import annotations

import numpy as np
import pytest

from service.body.assets import BODY_VERTEX_COUNT, load_assets
from service.rig.rig import RIG_NAMES, load_rig
from service.rig.shoulders import corrected_weights, hump


@pytest.mark.parametrize("name", RIG_NAMES)
def test_hump_at_most_a_third_of_makehumans(name):
    rig = load_rig(name)
    before = hump(rig, rig.skin_joints, rig.skin_weights)
    after = hump(rig, *corrected_weights(rig))
    print(f"\n{name}: shoulder hump {before['l'] * 1e3:.1f} / {before['r'] * 1e3:.1f} mm -> "
          f"{after['l'] * 1e3:.1f} / {after['r'] * 1e3:.1f} mm (left / right)")
    for side in ("l", "r"):
        assert before[side] > 0.005  # MakeHuman's weights do make a hump
        assert after[side] <= before[side] / 3


@pytest.mark.parametrize("name", RIG_NAMES)
def test_corrected_weights_are_valid_and_local(name):
    rig = load_rig(name)
    joints, weights = corrected_weights(rig)
    assert joints.shape == weights.shape == rig.skin_weights.shape
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(weights >= 0) and np.all(np.diff(weights, axis=1) <= 1e-15)
    assert np.all(joints[weights == 0] == 0)
    vertices = load_assets().standing_base_vertices()[:BODY_VERTEX_COUNT]
    heads = rig.heads(load_assets().standing_base_vertices())
    arms = [i for i, b in enumerate(rig.bones) if b in ("upperarm_l", "upperarm_r", "mixamorig:LeftArm",
                                                        "mixamorig:RightArm", "LeftArm", "RightArm",
                                                        "upperarm01.L", "upperarm01.R")]
    far = np.min([np.linalg.norm(vertices - heads[a], axis=1) for a in arms], axis=0) > 0.2
    changed = np.any(weights[:BODY_VERTEX_COUNT] != rig.skin_weights[:BODY_VERTEX_COUNT], axis=1)
    assert changed.any() and not (changed & far).any()  # only the shoulders' weights change
