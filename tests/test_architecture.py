"""The code's shape rules (issue 8): settings read in one place, small modules, generated README tables.

The layer contract itself is `lint-imports` (run by `make test`, configured in pyproject.toml)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SERVICE = REPO / "service"
MAX_MODULE_LINES = 450
sys.path.insert(0, str(REPO / "tools"))

import readme_tables  # noqa: E402


def _modules() -> list[Path]:
    return sorted(SERVICE.rglob("*.py"))


def test_environment_is_read_only_by_the_settings_module():
    readers = [str(p.relative_to(REPO)) for p in _modules()
               if re.search(r"os\.environ|os\.getenv|getenv\(", p.read_text()) and p.name != "settings.py"]
    assert readers == []


def test_no_module_is_over_the_size_limit():
    long = {str(p.relative_to(REPO)): n for p in _modules() if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES}
    assert long == {}


def test_readme_tables_are_generated():
    """README.md holds exactly what `make readme` generates from Settings and docs/figures/."""
    readme = (REPO / "README.md").read_text()
    assert readme_tables.render(readme) == readme, "run `make readme` (tools/readme_tables.py)"


def test_settings_table_lists_every_setting():
    from service.settings import Settings

    table = readme_tables.settings_table()
    for name in Settings.model_fields:
        assert f"`BODIES_{name.upper()}`" in table
