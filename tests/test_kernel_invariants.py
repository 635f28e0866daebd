"""Invariants of the void walk on tiny grids: rock is neither created nor lost, tonnes drawn
follow the schedule within half a cell, voids and rock never share a cell, runs repeat."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from caveflow.core.engine.kernel_builder import compile_lock
from caveflow.core.engine.simulate import interleave, simulate
from caveflow.core.inputs.case import load_case
from caveflow.core.model.grid import GRANULAR
from conftest import write_case

CELL_T = 1.0 * 1.0 * 0.5 * 2.0  # cell volume x density of the tiny case


@pytest.fixture(scope="module")
def uneven_run(tmp_path_factory):
    folder = write_case(tmp_path_factory.mktemp("inv") / "case", shifts=80,
                        drawpoints=((3.0, 4.0), (9.0, 4.0), (6.0, 2.0)), tonnes=[2.3, 4.1, 0.7])
    case = load_case(folder)
    return case, simulate(case)


def test_rock_is_conserved_and_never_duplicated(uneven_run):
    case, r = uneven_run
    grid = r.context.grid
    in_grid = grid.origin[grid.origin >= 0]
    drawn = r.extraction["origin"].to_numpy()
    everything = np.sort(np.concatenate([in_grid, drawn]))
    assert np.array_equal(everything, np.arange(grid.geometry.n_cells))  # each rock exactly once
    voids = grid.state > 0
    assert np.all(grid.origin[voids] == -1) and np.all(grid.origin[~voids] >= 0)
    assert voids.sum() == len(drawn)  # one void per cell drawn (no air in this case)


def test_tonnes_follow_schedule_within_half_a_cell(uneven_run):
    case, r = uneven_run
    d = r.draw.sort_values(["drawpoint", "shift"])
    sched_cum = d.groupby("drawpoint")["scheduled_tonnes"].cumsum()
    gap = (d["cum_tonnes"] - sched_cum).abs()
    assert gap.max() <= 0.5 * CELL_T + 1e-9
    assert r.draw["tonnes"].sum() == pytest.approx(len(r.extraction) * CELL_T)
    per_dp = r.extraction.groupby("dp").size().to_numpy() * CELL_T
    assert per_dp == pytest.approx(r.draw.groupby("drawpoint", sort=False)["tonnes"].sum().to_numpy())


def test_grade_and_dilution_are_mass_weighted(uneven_run):
    case, r = uneven_run
    grid = r.context.grid
    ex = r.extraction.assign(grade=grid.insitu_grade[r.extraction["origin"]].astype(float),
                             waste=grid.insitu_material[r.extraction["origin"]] == grid.material_code("waste"))
    per = ex.groupby(["shift", "dp"]).agg(grade=("grade", "mean"), dil=("waste", "mean"))
    ids = r.context.footprint.ids
    drew = r.draw[r.draw["tonnes"] > 0].set_index(["shift", "drawpoint"])
    for (shift, dp), row in per.iterrows():
        assert drew.loc[(shift, ids[dp]), "grade"] == pytest.approx(row["grade"])
        assert drew.loc[(shift, ids[dp]), "dilution_pct"] == pytest.approx(100 * row["dil"])


def test_same_seed_same_result_other_seed_differs(tiny_case):
    case = load_case(tiny_case)
    a, b, c = simulate(case), simulate(case), simulate(case, seed=8)
    pd.testing.assert_frame_equal(a.draw, b.draw)
    assert np.array_equal(a.extraction["origin"], b.extraction["origin"])
    assert not np.array_equal(a.extraction["origin"], c.extraction["origin"])


def test_interleave_spreads_each_drawpoint_over_the_shift():
    order = interleave(np.array([8, 2, 0, 4]), np.random.default_rng(0).random(4))
    assert np.bincount(order, minlength=4).tolist() == [8, 2, 0, 4]
    pos = {d: np.flatnonzero(order == d) / len(order) for d in (0, 1, 3)}
    # each drawpoint's draws are spread evenly: mean position near the middle of the shift
    for d, p in pos.items():
        assert abs(p.mean() - 0.5) < 0.5 / len(p) + 0.1, d


def test_climb_swaps_only_with_granular_cells_above(tiny_case):
    """After a run no granular cell hangs above a void with nothing else to hold it without
    arching: every void is air at the top of its column (arching and surface flow off)."""
    text = (tiny_case / "case.toml").read_text()
    text += "\n[rules.arching]\nenabled = false\n[rules.surface_flow]\nenabled = false\n"
    (tiny_case / "case.toml").write_text(text)
    r = simulate(load_case(tiny_case))
    state = r.context.grid.state
    assert (state > 0).any()  # there are voids to check
    for i in range(state.shape[0]):
        for j in range(state.shape[1]):
            col = state[i, j]
            g = np.flatnonzero(col == GRANULAR)
            if len(g):
                assert np.all(col[: g.max() + 1] == GRANULAR), (i, j)  # no void below the pile top


def test_kernel_and_grid_agree_on_cell_states():
    from caveflow.core.engine import kernel_template
    from caveflow.core.model import grid

    for name in ("GRANULAR", "VOID", "AIR", "SOLID"):
        assert int(getattr(grid, name)) == getattr(kernel_template, name)


def test_grid_fields_are_declared_and_density_is_recovered(tmp_path):
    from caveflow.core.model.grid import FIELDS

    case = load_case(write_case(tmp_path / "d", density=2.4, shifts=2))
    r = simulate(case)
    g = r.context.grid
    g.check_fields()
    assert set(FIELDS) == {"state", "origin", "insitu_material", "insitu_grade", "insitu_mass"}
    assert g.insitu_density == pytest.approx(2.4)
    assert g.insitu_mass == pytest.approx(2.4 * 1.0 * 1.0 * 0.5)


def test_interleave_is_the_stable_sort_by_draw_time():
    """The compiled bucket sort gives exactly numpy's stable sort of the draw times
    (m + phase_d) / n_d, ties (equal phases, equal counts) in drawpoint order."""
    def by_numpy(counts, phase):
        idx = np.repeat(np.arange(len(counts)), counts)
        within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        return idx[np.argsort((within + phase[idx]) / counts[idx], kind="stable")]

    r = np.random.default_rng(7)
    for t in range(300):
        counts = r.integers(0, r.integers(1, 30), r.integers(1, 400))
        if t % 5 == 0:
            counts[:] = 3  # many equal times
        if counts.sum() == 0:
            continue
        phase = r.random(len(counts)) if t % 7 else np.zeros(len(counts))
        assert np.array_equal(interleave(counts, phase), by_numpy(counts, phase))


def test_a_shifts_phases_are_its_own_stream_kept_or_not(monkeypatch):
    """`order_phases` row k is drawn from shift k's own stream (`shift_rng`), whether the
    table is kept for the next replay or (a schedule too large to keep) made afresh."""
    from caveflow.core.engine import simulate as engine

    shifts = np.array([0, 3, 4, 9, 250])
    want = np.array([engine.shift_rng(17, int(s)).random(6) for s in shifts])
    kept = engine.order_phases(17, shifts, 6)
    assert np.array_equal(kept, want) and not kept.flags.writeable
    assert engine.order_phases(17, shifts, 6) is kept
    monkeypatch.setattr(engine, "PHASES_KEPT_MAX", 10)
    assert np.array_equal(engine.order_phases(17, shifts, 6), want)
    assert not np.array_equal(engine.order_phases(18, shifts, 6), want)


def test_a_kernel_compiling_holds_its_lock_against_other_processes(tmp_path, monkeypatch):
    """While one process compiles a kernel module (holds its lock), another cannot take the
    same lock and so waits for the cache instead of compiling too; afterwards it can."""
    monkeypatch.setenv("CAVEFLOW_CACHE_DIR", str(tmp_path))
    take = ("import fcntl, sys\n"
            "with open(sys.argv[1], 'a') as f:\n"
            "    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)\n")
    lock = str(tmp_path / "kernels" / "caveflow_kernel_x.lock")
    with compile_lock("caveflow_kernel_x"):
        held = subprocess.run([sys.executable, "-c", take, lock], capture_output=True, text=True)
    free = subprocess.run([sys.executable, "-c", take, lock], capture_output=True, text=True)
    assert held.returncode != 0 and "BlockingIOError" in held.stderr
    assert free.returncode == 0, free.stderr


def test_the_drawers_compile_call_draws_nothing(tmp_path):
    """The drawer's first, compiling calls of the kernel (`ShiftDrawer._compile`, made in
    this test's process afresh) leave the grid as it was: a schedule of no tonnes replays to
    no void, no draw and no moved cell."""
    from caveflow.core.engine import draw

    case = load_case(write_case(tmp_path / "c", tonnes=0.0, shifts=3))
    draw._compiled.clear()
    r = simulate(case)
    assert draw._compiled  # the compiling calls were made
    assert len(r.extraction) == 0
    state = r.context.grid.state
    assert (state == GRANULAR).all()
    assert (r.context.grid.origin.reshape(-1) == np.arange(state.size)).all()


@pytest.mark.science
@pytest.mark.long(90)
def test_eight_processes_on_a_cold_kernel_cache_all_succeed_and_compile_it_once(tmp_path):
    """Eight runs started together on an empty kernel cache (a batch of jobs on a fresh node):
    every one succeeds, one compiles the kernel under the cache's lock, the others load it."""
    import json
    import os
    import subprocess
    import sys

    case = write_case(tmp_path / "c", shifts=5)
    env = dict(os.environ, CAVEFLOW_CACHE_DIR=str(tmp_path / "cache"))
    exe = os.path.join(os.path.dirname(sys.executable), "caveflow")
    procs = [subprocess.Popen([exe, "run", str(case), "--out", str(tmp_path / f"o{i}"), "--quiet"], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for i in range(8)]
    codes = [p.wait(timeout=1200) for p in procs]
    assert codes == [0] * 8, [p.stderr.read().decode()[-500:] for p in procs]
    compiled = [json.loads((tmp_path / f"o{i}" / "run.json").read_text())["kernel"]["compiled"] for i in range(8)]
    assert sum(1 for c in compiled if c) == 1, compiled
    assert len(list((tmp_path / "cache" / "kernels").glob("caveflow_kernel_*.py"))) == 1
