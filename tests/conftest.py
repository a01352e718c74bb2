"""Shared fixtures: a small model trained once per test session (few bodies, few trees)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

MOCAP = Path(__file__).resolve().parents[2] / "shared" / "data" / "mocap"
SMALL = dict(population=40, samples=1200, test_targets=60, trees=4, depth=8, min_leaf=30, jobs=2, report=False)


@pytest.fixture(scope="session")
def small_model_dir(tmp_path_factory) -> Path:
    """A trained model folder; `BODIES_TEST_MODEL` reuses one between local runs."""
    from service.training.train import TrainConfig, train

    reuse = os.environ.get("BODIES_TEST_MODEL")
    out = Path(reuse) if reuse else tmp_path_factory.mktemp("model") / "small"
    if not (out / "manifest.json").exists():
        train(out, TrainConfig(**SMALL))
    return out


@pytest.fixture(scope="session")
def small_model(small_model_dir):
    from service.body.model import BodyModel

    return BodyModel.load(small_model_dir)


@pytest.fixture(scope="session")
def mocap_dir() -> Path:
    if not MOCAP.is_dir():
        pytest.skip(f"mocap clips not present at {MOCAP} (CI provides ../shared)")
    return MOCAP


LIVE_SERVER_FIXTURES = {"server", "live"}  # real uvicorn processes: seconds each to start and stop


def pytest_collection_modifyitems(items):
    """Tests on a live server are `slow` (skipped by `make test-fast`), wherever they live."""
    for item in items:
        if LIVE_SERVER_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
