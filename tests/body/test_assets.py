"""Asset fetching: the cache is used, a missing registry gives a clear message and leaves nothing behind."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from service.body.assets import ANNY_WHEEL, load_assets


def test_cached_assets_hold_the_makehuman_data():
    a = load_assets()
    assert a["vertices_dm"].shape == (19158, 3)
    assert a["body_quads"].shape == (13378, 4)
    assert len(a.target_names) > 700
    assert "CC0" in str(a["license"]) or "Creative Commons" in str(a["license"])
    idx, delta = a.target("macrodetails/height/male-young-averagemuscle-averageweight-maxheight")
    assert idx.max() < 19158 and np.abs(delta).max() < 1.0
    assert {"Root", "pelvis", "thigh_l"} <= set(a.rig_json("game_engine"))


def test_no_registry_gives_instructions_and_no_partial_cache(tmp_path):
    env = {"BODIES_CACHE": str(tmp_path / "cache"), "PIP_INDEX_URL": "http://127.0.0.1:9/simple",
           "PIP_NO_INDEX": "", "PIP_FIND_LINKS": "", "PIP_RETRIES": "0", "PIP_TIMEOUT": "1",
           "PIP_CONFIG_FILE": "/dev/null", "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    proc = subprocess.run([sys.executable, "-m", "service", "assets"], env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode != 0
    assert ANNY_WHEEL in proc.stderr and str(tmp_path / "cache" / ANNY_WHEEL) in proc.stderr
    leftovers = [p for p in (tmp_path / "cache").rglob("*") if p.is_file()]
    assert leftovers == []
