"""The README's tarfile + numpy loader runs on a real dataset folder as printed."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[2] / "README.md"

pytestmark = pytest.mark.slow


def _loader_code() -> str:
    text = README.read_text()
    match = re.search(r"<!-- dataset-loader:tarfile -->\n```python\n(.*?)```", text, re.S)
    assert match, "the README lost its tarfile loader"
    return match.group(1)


def test_the_readme_tarfile_loader_reads_every_sample(local_run):
    code = _loader_code()
    assert "/data/small" in code
    scope: dict = {}
    exec(compile(code.replace("/data/small", str(local_run)), "README loader", "exec"), scope)
    everything = list(scope["samples"](local_run))
    assert len(everything) == 192
    meta, arrays, images = everything[-1]
    assert meta["key"] == "000000191" and arrays["vertices"].shape == (13380, 3)
    assert set(images) == {f"cam{c}.{kind}.png" for c in range(2) for kind in ("depth", "seg", "rgb")}
