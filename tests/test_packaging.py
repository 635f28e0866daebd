"""The installed package imports as caveflow.core / caveflow.plugins, never as bare names."""

import subprocess
import sys


def test_imports_from_outside_the_repo(tmp_path):
    code = ("import importlib.util, caveflow.core.engine.simulate, caveflow.plugins.arching;"
            "print(importlib.util.find_spec('core') is None, importlib.util.find_spec('plugins') is None)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "True"]


def test_console_script_is_installed():
    from importlib.metadata import entry_points

    (ep,) = [e for e in entry_points(group="console_scripts") if e.name == "caveflow"]
    assert ep.value == "caveflow.core.cli:main"
