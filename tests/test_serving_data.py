"""The service image's trimmed data (tools/serving_data.py, run by the Dockerfile): the same bodies
from fewer bytes, and a clear error where training would need what was left out."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from service.body.assets import AssetError, Assets, TRAINING_ONLY_ARRAYS, _LazyArrays, cache_file, ensure_assets
from service.body.model import BodyModel

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

import serving_data  # noqa: E402


def test_trimmed_model_makes_the_same_bodies(small_model_dir, tmp_path):
    trimmed = tmp_path / "model"
    shutil.copytree(small_model_dir, trimmed)
    before = json.loads((small_model_dir / "manifest.json").read_text())
    result = serving_data.trim_model(trimmed)
    assert result == {"components": before["components"], "dropped": before["components_stored"] - before["components"]}
    assert result["dropped"] > 0, "the small model stores more components than it uses"
    assert np.load(trimmed / "pca_components.npy").shape[0] == before["components"]
    full, cut = BodyModel.load(small_model_dir), BodyModel.load(trimmed)
    assert cut.version == full.version and json.loads((trimmed / "manifest.json").read_text())["serving_copy"]
    w = np.random.default_rng(0).normal(size=(3, full.k))
    assert np.array_equal(cut.decode(w), full.decode(w)) and np.array_equal(cut.decode_f32(w[0]), full.decode_f32(w[0]))


def test_serving_cache_keeps_the_template_and_names_what_is_missing(tmp_path):
    ensure_assets()
    dest = tmp_path / cache_file().name
    dropped = serving_data.serving_cache(cache_file(), dest)
    assert dropped > 50e6 and dest.stat().st_size < cache_file().stat().st_size - dropped * 0.9
    full, served = Assets(_LazyArrays(cache_file())), Assets(_LazyArrays(dest))
    assert np.array_equal(served.base_vertices(), full.base_vertices())
    assert served.rig_json("game_engine") == full.rig_json("game_engine")
    with pytest.raises(AssetError, match="serving copy without the morph targets"):
        served[TRAINING_ONLY_ARRAYS[0]]
