"""A real third-party plugin package (examples/cave_back_plugin), installed into a folder of
its own and found through the `caveflow` entry-point group, as a user's plugin would be."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pandas as pd
import pytest

from conftest import REPO, write_case

EXAMPLE = REPO / "examples" / "cave_back_plugin"


@pytest.fixture(scope="module")
def plugin_env(tmp_path_factory):
    target = tmp_path_factory.mktemp("site")
    # built from a copy: an in-tree build leaves build/ and an egg-info in the repository,
    # and an egg-info on a process's path is an installed entry point to that process
    source = tmp_path_factory.mktemp("src") / EXAMPLE.name
    shutil.copytree(EXAMPLE, source, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                    "--no-build-isolation", "--target", str(target), str(source)],
                   check=True, capture_output=True, text=True)
    env = dict(os.environ, PYTHONPATH=str(target))
    return env


def caveflow(env, *args):
    exe = os.path.join(os.path.dirname(sys.executable), "caveflow")
    return subprocess.run([exe, *args], env=env, capture_output=True, text=True, timeout=600)


def test_entry_point_plugin_is_listed(plugin_env):
    res = caveflow(plugin_env, "plugins")
    assert res.returncode == 0, res.stderr
    assert "cave_back  [cave_back, off by default] (in the void kernel)" in res.stdout
    assert "level = 60 cells" in res.stdout


def test_entry_point_plugin_changes_a_run(plugin_env, tmp_path):
    case = write_case(tmp_path / "c", shifts=250)
    base = caveflow(plugin_env, "run", str(case), "--out", str(tmp_path / "base"), "--quiet")
    assert base.returncode == 0, base.stderr
    with open(case / "case.toml", "a") as fh:
        fh.write("\n[rules.cave_back]\nenabled = true\nlevel = 8\n")
    res = caveflow(plugin_env, "run", str(case), "--out", str(tmp_path / "with"), "--quiet")
    assert res.returncode == 0, res.stderr
    a = pd.read_parquet(tmp_path / "base" / "draw.parquet")
    b = pd.read_parquet(tmp_path / "with" / "draw.parquet")
    # waste lies above level 14: under a cave back at level 8 none of it can reach the drawpoints
    assert a["dilution_pct"].max() > 0 and b["dilution_pct"].fillna(0).max() == 0
    import json
    rules = json.loads((tmp_path / "with" / "run.json").read_text())["rules"]
    assert {"name": "cave_back", "origin": "cave_back", "parameters": {"level": 8.0}, "options": {},
            "kernel_gate": "caveflow_cave_back:below_cave_back"} in rules


def test_without_the_package_the_case_names_the_missing_rule(tmp_path):
    case = write_case(tmp_path / "c", shifts=5, extra="[rules.cave_back]\nenabled = true\n")
    res = caveflow(dict(os.environ), "check", str(case))
    assert res.returncode == 2 and "unknown rule set 'cave_back'" in res.stderr
