"""Tiny cases for tests: a few thousand cells, a few drawpoints, written as CSV so tests can
corrupt single rows. Kernels compile once per process and are cached on disk afterwards."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

REPO = Path(__file__).resolve().parents[1]
# the benchmarks' trial harnesses (e.g. the foreign-form laws) are tested too
sys.path.insert(0, str(REPO / "benchmarks"))
SHIPPED = REPO / "schedules" / "teniente_30x15"


def write_case(folder: Path, *, nx: int = 12, ny: int = 8, nz: int = 24, cell=(1.0, 1.0, 0.5),
               contact_k: int = 14, drawpoints=((3.0, 4.0), (9.0, 4.0)), width: float = 2.0,
               shifts: int = 60, tonnes: float | list[float] = 3.0, density: float = 2.0,
               rules: str = "", extra: str = "", dilution: str = '["waste"]',
               surface_k=None) -> Path:
    """Write a case: ore (grade 1) below level `contact_k`, waste (grade 0) above; where
    `surface_k(i, j)` is given, cells at and above that level are `air` (an uneven surface)."""
    folder.mkdir(parents=True, exist_ok=True)
    dx, dy, dz = cell
    X, Y, Z = np.meshgrid(dx / 2 + dx * np.arange(nx), dy / 2 + dy * np.arange(ny),
                          dz / 2 + dz * np.arange(nz), indexing="ij")
    ore = Z.ravel() < contact_k * dz
    material = np.where(ore, "ore", "waste").astype(object)
    if surface_k is not None:
        ci, cj, ck = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
        top = np.vectorize(surface_k)(ci, cj)
        material[(ck >= top).ravel()] = "air"
    pd.DataFrame({"x": X.ravel(), "y": Y.ravel(), "z": Z.ravel(), "grade": np.where(ore, 1.0, 0.0),
                  "material": material}).to_csv(folder / "block_model.csv", index=False)
    ids = [f"DP{i + 1}" for i in range(len(drawpoints))]
    pd.DataFrame({"id": ids, "x": [p[0] for p in drawpoints], "y": [p[1] for p in drawpoints],
                  "z": 0.0, "width": width, "cluster": "A"}).to_csv(folder / "drawpoints.csv", index=False)
    per = tonnes if isinstance(tonnes, list) else [tonnes] * len(ids)
    rows = [(s, d, per[i]) for s in range(shifts) for i, d in enumerate(ids)]
    pd.DataFrame(rows, columns=["shift", "drawpoint", "tonnes"]).to_csv(folder / "schedule.csv", index=False)
    (folder / "case.toml").write_text(f"""name = "tiny"
seed = 7
dilution_materials = {dilution}
[tables]
block_model = "block_model.csv"
drawpoints = "drawpoints.csv"
schedule = "schedule.csv"
[grid]
default_density = {density}
[flow]
n = 2.0
{rules}
{extra}
""")
    return folder


@pytest.fixture
def tiny_case(tmp_path: Path) -> Path:
    return write_case(tmp_path / "tiny")


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run the installed `caveflow` command as a user would."""
    exe = Path(sys.executable).parent / "caveflow"
    env = dict(os.environ)
    return subprocess.run([str(exe), *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=600)


# ---- the validation suite's record of measured vs published values (tests/validation) ----
VALIDATION = "caveflow_validation"

# Test order, by marker (registered in pyproject.toml). With `pytest -n 2 --maxschedchunk 1`
# (make test) xdist hands tests out one at a time in collection order, so the longest go
# first and the many short ones fill the gaps; otherwise one worker can be left with the
# longest at the end while the other idles.
# * `long(seconds)`: a test that takes about that long on one core; the longest start first.
# * `early`: started third, the first test of the second worker: it compiles a kernel of its
#   own while the first worker compiles the default one (the others wait for that lock).


def _seconds(item) -> float:
    mark = item.get_closest_marker("long")
    if mark is None:
        return 0.0
    return float(mark.args[0] if mark.args else mark.kwargs.get("seconds", 60))


@pytest.hookimpl(trylast=True)  # after `-m` has deselected: the order is of the tests that run
def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: -_seconds(item))
    early = [i for i, item in enumerate(items) if item.get_closest_marker("early")]
    for n, i in enumerate(early):
        if len(items) > 3:
            items.insert(2 + n, items.pop(i))


@pytest.fixture
def record(request):
    """Record a validation figure (check, measured, expected, source) for the summary at the
    end of the run; kept on the test's report so it survives pytest-xdist's workers."""
    def _record(check: str, measured: str, expected: str, source: str) -> None:
        request.node.user_properties.append((VALIDATION, (check, measured, expected, source)))
    return _record


def pytest_terminal_summary(terminalreporter):
    rows = [value for reports in terminalreporter.stats.values() for rep in reports
            if getattr(rep, "when", None) == "call"
            for key, value in getattr(rep, "user_properties", []) if key == VALIDATION]
    if not rows:
        return
    tr = terminalreporter
    tr.section("caveflow validation: measured vs published")
    for check, measured, expected, source in rows:
        tr.write_line(f"{check}: measured {measured}; expected {expected} ({source})")
