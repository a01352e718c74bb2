"""The serving hot path (`ShapeGlb`: GLB straight from PCA weights) writes the GLB that
`decode_f32` + `body_glb` write, for every rig, within float32 rounding: same document, same
buffer layout and static data; positions, normals and joint offsets within a few float32 ulps
(the two products round differently at BLAS block edges)."""

from __future__ import annotations

import numpy as np
import pytest
from gltf_validator import assert_valid

from service.assembly.body_glb import body_glb
from service.assembly.shape_glb import ShapeGlb
from service.gltf.patch import split_glb
from service.rig import RIG_NAMES

# metres for positions and inverse binds; unit normals of tiny faces amplify a position ulp
TOLERANCE = {"POSITION": 2e-6, "IBM": 2e-6, "NORMAL": 1e-4}


@pytest.mark.parametrize("rig", RIG_NAMES)
def test_same_glb_as_decode_then_body_glb(small_model, rig):
    exporter = ShapeGlb(small_model.mean, small_model.basis.reshape(small_model.k, -1), rig)
    rng = np.random.default_rng(5)
    for scale in (0.0, 1.0, 2.5):
        w = rng.normal(size=small_model.k) * scale
        extras = {"semantic_bodies": {"id": "x", "achieved": {"height": 170.25}}}
        fast, slow = exporter.glb(w, extras), body_glb(small_model.decode_f32(w), rig, extras=extras)
        fast_doc, fast_bin = split_glb(fast)
        changing = _attribute_ranges(fast_doc)
        slow_doc, slow_bin = split_glb(slow)
        fast_nodes, slow_nodes = fast_doc.pop("nodes"), slow_doc.pop("nodes")
        assert fast_doc == slow_doc  # accessors (bounds included), views, skin, material, extras
        for a, b in zip(fast_nodes, slow_nodes):
            assert a.keys() == b.keys() and a.get("name") == b.get("name")
            assert np.allclose(a.get("translation", [0] * 3), b.get("translation", [0] * 3), atol=1.5e-6)
        for name, (lo, hi) in changing.items():
            a, b = (np.frombuffer(x[lo:hi], dtype="<f4") for x in (fast_bin, slow_bin))
            assert np.allclose(a, b, rtol=0, atol=TOLERANCE[name]), name
        static = sorted(changing.values())
        cuts = [0] + [c for r in static for c in r] + [len(fast_bin)]
        for lo, hi in zip(cuts[::2], cuts[1::2]):  # everything else: byte-identical
            assert fast_bin[lo:hi] == slow_bin[lo:hi]
    assert_valid(fast)


def _attribute_ranges(doc: dict) -> dict[str, tuple[int, int]]:
    """Byte ranges in the BIN chunk of the data a body changes: positions, normals, inverse binds."""
    attributes = doc["meshes"][0]["primitives"][0]["attributes"]
    accessors = {"POSITION": attributes["POSITION"], "NORMAL": attributes["NORMAL"],
                 "IBM": doc["skins"][0]["inverseBindMatrices"]}
    out = {}
    for name, accessor in accessors.items():
        view = doc["bufferViews"][doc["accessors"][accessor]["bufferView"]]
        out[name] = (view.get("byteOffset", 0), view.get("byteOffset", 0) + view["byteLength"])
    return out
