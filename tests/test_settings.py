"""`Settings`: every BODIES_* variable, validated, with the clip folder defaulting under the data folder."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from service.settings import DEFAULT_WORK, Settings

REPO = Path(__file__).resolve().parents[1]


def test_defaults_and_environment(monkeypatch, tmp_path):
    for name in Settings.model_fields:
        monkeypatch.delenv(f"BODIES_{name.upper()}", raising=False)
    s = Settings()
    assert s.data == Path("data") and s.clips_dir == Path("data") / "clips"
    assert s.animation_work == DEFAULT_WORK and s.animation_workers >= 1 and s.animation_queue == 64
    monkeypatch.setenv("BODIES_DATA", str(tmp_path))
    monkeypatch.setenv("BODIES_ANIMATION_QUEUE", "3")
    s = Settings()
    assert s.clips_dir == tmp_path / "clips" and s.animation_queue == 3
    monkeypatch.setenv("BODIES_CLIPS", str(tmp_path / "lib"))
    assert Settings().clips_dir == tmp_path / "lib"


@pytest.mark.parametrize("name, value", [("BODIES_ANIMATION_WORKERS", "0"), ("BODIES_ANIMATION_QUEUE", "many"),
                                         ("BODIES_ANIMATION_TIMEOUT", "-1"), ("BODIES_ANIMATION_WORK", "nocolon")])
def test_invalid_values_are_refused(monkeypatch, name, value):
    monkeypatch.setenv(name, value)
    with pytest.raises(ValidationError) as err:
        Settings()
    assert name.removeprefix("BODIES_").lower() in str(err.value)


def test_cli_names_a_bad_setting(tmp_path):
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "BODIES_ANIMATION_WORKERS": "zero"}
    r = subprocess.run([sys.executable, "-m", "service", "clips", "list"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "BODIES_" in r.stderr and "animation_workers" in r.stderr
