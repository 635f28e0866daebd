"""core's subpackages are layers and imports only point down them (pyproject.toml's
[tool.importlinter] contracts, also run by `make lint`): checked here so CI holds them.

import-linter reads packages from disk, and an editable install maps caveflow.core and
caveflow.plugins to folders outside caveflow/; so the package is installed, as a user gets
it, into a folder of its own and checked there."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO

LINT = Path(sys.executable).parent / "lint-imports"


@pytest.mark.skipif(not LINT.exists(), reason="import-linter not installed (the dev extra)")
def test_core_imports_point_down_its_layers_and_name_no_built_in_plugin(tmp_path):
    target, source = tmp_path / "site", tmp_path / "src"
    # built from a copy: an in-tree build would leave build/ and an egg-info in the repository
    source.mkdir()
    for rel in ("caveflow", "core", "plugins"):
        shutil.copytree(REPO / rel, source / rel, ignore=shutil.ignore_patterns("__pycache__"))
    for rel in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / rel, source / rel)
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                    "--target", str(target), str(source)], check=True, capture_output=True, text=True)
    env = dict(os.environ, PYTHONPATH=str(target))
    res = subprocess.run([str(LINT), "--config", str(REPO / "pyproject.toml"), "--no-cache"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-2000:]
    assert "3 kept, 0 broken" in res.stdout
