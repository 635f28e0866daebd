"""core's subpackages are layers and imports only point down them (pyproject.toml's
[tool.importlinter] contracts, also run by `make lint`): checked here so CI holds them."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO

LINT = Path(sys.executable).parent / "lint-imports"


@pytest.mark.skipif(not LINT.exists() and shutil.which("lint-imports") is None, reason="import-linter not installed")
def test_core_imports_point_down_its_layers_and_name_no_built_in_plugin():
    res = subprocess.run([str(LINT if LINT.exists() else "lint-imports")], cwd=REPO, capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stdout[-3000:]
    assert "3 kept, 0 broken" in res.stdout
