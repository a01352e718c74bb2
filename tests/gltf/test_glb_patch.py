"""The template-patching GLB path describes exactly what write_glb would have written."""

from __future__ import annotations

import numpy as np
import pytest
from gltf_validator import assert_valid

from service.assembly.body_glb import body_glb, body_mesh
from service.gltf.reader import read_glb_skinned
from service.gltf.writer import write_glb


@pytest.mark.parametrize("rig", ["game_engine", "cmu_mb"])
def test_patched_glb_equals_full_writer(small_model, rig):
    vertices = small_model.decode(np.full(small_model.k, 0.8))
    extras = {"achieved": {"height": 170.0}}
    fast = body_glb(vertices, rig, extras=extras)
    full = write_glb(body_mesh(vertices, rig), extras=extras)
    a, b = read_glb_skinned(fast), read_glb_skinned(full)
    for key in ("positions", "uvs", "indices", "skin_joints", "skin_weights", "translations",
                "inverse_bind_matrices", "parents"):
        np.testing.assert_array_equal(np.asarray(a[key]), np.asarray(b[key]), err_msg=key)
    # write_glb renormalises normals in float64 once more: the two agree to float32 rounding
    np.testing.assert_allclose(a["normals"], b["normals"], atol=1e-6)
    assert a["joint_names"] == b["joint_names"] and a["extras"] == b["extras"]
    assert_valid(fast)


def test_patched_glb_is_deterministic_and_shape_specific(small_model):
    v1 = small_model.decode(np.zeros(small_model.k))
    v2 = small_model.decode(np.full(small_model.k, -1.0))
    assert body_glb(v1) == body_glb(v1)
    assert body_glb(v1) != body_glb(v2)
