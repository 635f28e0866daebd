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
    assert ("cave_back  [cave_back, off by default; a diagnose candidate, synth can conceal it] "
            "(in the void kernel)") in res.stdout
    assert "level = 60 cells" in res.stdout
    # --no-plugins (or $CAVEFLOW_NO_PLUGINS): the built-in rules only, no third-party code imported
    bare = caveflow(plugin_env, "--no-plugins", "plugins")
    assert bare.returncode == 0 and "cave_back" not in bare.stdout and "arching" in bare.stdout
    env = dict(plugin_env, CAVEFLOW_NO_PLUGINS="1")
    assert "cave_back" not in caveflow(env, "plugins").stdout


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


@pytest.mark.science
@pytest.mark.long(40)
def test_a_third_party_rule_is_concealed_and_found_like_a_built_in(plugin_env, tmp_path):
    """`synth` conceals the example plugin through its `conceal_at_random`, and `diagnose`
    fits it through its `DiagnosisHints` and names it, with the built-in rules as rivals:
    the same hooks the built-in mechanisms use, nothing in core naming any of them."""
    from caveflow.core.inputs.layouts import caving_case

    # 3 x 3 drawpoints, ore to 16-20 m, 28 m of grid: the hook puts the back 0-2 m above the
    # ore's median top; a production record keeps the tonnes of every shift (hang-ups show)
    folder = caving_case(tmp_path / "case", seed=9, nx_dp=3, ny_dp=3)
    rec = tmp_path / "recorded.csv"
    res = caveflow(plugin_env, "synth", str(folder), "--mechanism", "cave_back", "--out", str(rec),
                   "--noise-seed", "2", "--tonnes-every-shift")
    assert res.returncode == 0, res.stderr
    import json
    truth = json.loads((tmp_path / "truth" / "truth.json").read_text())["concealed"]
    assert truth["mechanism"] == "cave_back" and 16 <= truth["settings"]["level"] <= 22
    out = tmp_path / "dg"
    res = caveflow(plugin_env, "diagnose", str(folder), "--recorded", str(rec), "--out", str(out),
                   "--realisations", "3", "--max-evaluations", "4", "--workers", "2", "--quiet")
    assert res.returncode == 0, res.stderr
    d = json.loads((out / "diagnosis.json").read_text())
    tried = {e["mechanism"] for e in d["explanations"]}
    assert {"cave_back", "brow_wear", "lateral_dilution"} <= tried
    assert d["verdict"] == "cave_back", (d["verdict"], d.get("summary"))
    (found,) = [e for e in d["explanations"] if e["selected"]]
    assert abs(found["parameters"]["rules.cave_back.level"] - truth["settings"]["level"]) <= 2
