"""Test helper: run the Khronos glTF validator (npm `gltf-validator`) on GLB bytes.

Goes through tools/validate_gltf.mjs so tests and humans use the same entry point.
A missing validator fails loudly instead of skipping: CI installs it (`make install`).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "tools" / "validate_gltf.mjs"
PACKAGE = REPO / "node_modules" / "gltf-validator" / "package.json"
SEVERITIES = {0: "error", 1: "warning", 2: "info", 3: "hint"}


def _node() -> str:
    """Path of node, failing the test with the fix when the validator is not installed."""
    node = shutil.which("node")
    missing = [name for name, present in (("node", node), ("node_modules/gltf-validator", PACKAGE.is_file())) if not present]
    if missing:
        pytest.fail(f"glTF validator unavailable ({', '.join(missing)} missing): run `make install`", pytrace=False)
    return node


def validate(glb: bytes) -> dict:
    """The validator's full JSON report for `glb` (every issue, no timestamp)."""
    node = _node()
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "asset.glb"
        path.write_bytes(glb)
        result = subprocess.run([node, str(SCRIPT), str(path)], capture_output=True, text=True, timeout=300)
    if result.returncode not in (0, 1):  # 1 only means the report lists errors
        pytest.fail(f"glTF validator did not run (exit {result.returncode}): {result.stderr.strip()}", pytrace=False)
    return json.loads(result.stdout)


def format_messages(report: dict, severities: set[int]) -> str:
    """One line per reported issue of the given severities."""
    return "\n".join(
        f"  {SEVERITIES[m['severity']]} {m['code']} at {m.get('pointer', '-')}: {m['message']}"
        for m in report["issues"]["messages"]
        if m["severity"] in severities
    )


def assert_valid(glb: bytes) -> dict:
    """Assert 0 errors and 0 warnings; infos and hints are allowed but printed."""
    report = validate(glb)
    issues = report["issues"]
    notes = format_messages(report, {2, 3})
    if notes:
        print(f"glTF validator infos/hints:\n{notes}")
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, (
        f"glTF validator: {issues['numErrors']} errors, {issues['numWarnings']} warnings\n"
        + format_messages(report, {0, 1})
    )
    return report
