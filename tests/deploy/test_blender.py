"""A real engine client: Blender (`bpy` from PyPI, headless) imports a static
and an animated GLB of ours with its own glTF importer. Checked: one armature with the rig's bones
driving the mesh through an Armature modifier, every vertex weighted (weights summing to 1), and
the animation's action playing (bones move between frames; the mesh deforms with them).

Blender runs in a subprocess (`blender_check.py`) of its own venv, `.venv-blender` (`make blender`):
bpy pins numpy below 2, which the service's dependencies (onnx) do not allow, and it is a whole
application whose state must not leak into the test process.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from service.assembly.animate import AnimationOptions, animate_body
from service.assembly.body_glb import body_glb
from service.motion.library import ClipLibrary
from pygltflib import GLTF2

CHECK = Path(__file__).with_name("blender_check.py")
BLENDER_PYTHON = Path(__file__).resolve().parents[2] / ".venv-blender" / "bin" / "python"
if not BLENDER_PYTHON.exists():
    pytest.skip("no .venv-blender with bpy (make blender)", allow_module_level=True)
RIG = "game_engine"


@pytest.fixture(scope="module")
def glbs(small_model, tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("blender")
    weights = small_model.solve({"height": 178.0, "weight": 75.0}).weights
    vertices = small_model.decode(weights)
    static, animated = base / "static.glb", base / "walk.glb"
    static.write_bytes(body_glb(vertices, RIG))
    walk = ClipLibrary(base / "clips").get("walk")
    animated.write_bytes(animate_body(vertices, RIG, walk, AnimationOptions(fps=30)).data)
    return {"static": static, "animated": animated}


def blender(path: Path) -> dict:
    r = subprocess.run([str(BLENDER_PYTHON), str(CHECK), str(path)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_blender_imports_a_static_body(glbs):
    info = blender(glbs["static"])
    print(f"Blender {info['version']}")
    bones = len(GLTF2.load_binary(str(glbs["static"])).skins[0].joints)
    assert info["armatures"] == 1 and info["bones"] == bones
    assert info["armature_modifier"] and info["skinned_meshes"] == 1
    assert info["vertices"] > 13_000 and info["weighted_fraction"] == 1.0
    assert abs(info["weight_sum_min"] - 1.0) < 1e-3 and abs(info["weight_sum_max"] - 1.0) < 1e-3
    assert 1.6 < info["height_m"] < 1.95, "metres, Z up in Blender"
    assert info["actions"] == 0


@pytest.mark.slow
def test_blender_plays_an_animated_body(glbs):
    info = blender(glbs["animated"])
    assert info["actions"] >= 1 and info["frame_end"] - info["frame_start"] >= 30
    assert info["bone_motion"] > 0.05, "bones move between frames"
    assert info["mesh_motion"] > 0.01, "the skinned mesh deforms with them"
