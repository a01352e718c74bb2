"""three.js (the web viewers' loader) loads our GLBs with their skeleton and animation."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from live_server import REPO
from service.assembly.animate import AnimationOptions, animate_body
from service.assembly.body_glb import body_glb


def _load(glb: bytes, tmp_path) -> dict:
    path = tmp_path / "body.glb"
    path.write_bytes(glb)
    proc = subprocess.run(["node", str(REPO / "tools" / "load_threejs.mjs"), str(path)], capture_output=True,
                          text=True, cwd=REPO, timeout=60)
    assert proc.returncode == 0, f"three.js could not load the GLB (run `make install`): {proc.stderr}"
    return json.loads(proc.stdout)


@pytest.mark.parametrize("rig,joints", [("game_engine", 53), ("mixamo", 53), ("cmu_mb", 32)])
def test_threejs_loads_skinned_body(small_model, tmp_path, rig, joints):
    seen = _load(body_glb(small_model.decode(np.zeros(small_model.k)), rig), tmp_path)
    assert seen["skinned"] and seen["bones"] == joints and seen["vertices"] == 14517


def test_threejs_loads_animation(small_model, mocap_dir, tmp_path):
    clip = (mocap_dir / "cmu_131_01.bvh").read_bytes()
    result = animate_body(small_model.decode(np.zeros(small_model.k)), "game_engine", clip,
                          AnimationOptions(fps=30, end=2.0))
    seen = _load(result.data, tmp_path)
    assert seen["skinned"] and len(seen["animations"]) == 1
    anim = seen["animations"][0]
    assert anim["duration"] == pytest.approx(result.duration_s, abs=0.05) and anim["tracks"] > 20
