"""Surface flow (seed, 'Modelling of surface flow'): after every shift no slope of the free
surface exceeds the angle of repose. Where voids reach the surface FlowSim's own climb rule
already levels it to one-cell steps (a void under air climbs sideways into a higher
neighbour), so the test starts from a surface the void rule does not touch: a 6 m bench
left in the block model as `air`, as an earlier lift or a collapse leaves one."""

from __future__ import annotations

import math

import numpy as np
import pytest

from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from caveflow.core.model.grid import AIR, GRANULAR, pile_tops
from caveflow.core.model.void_counts import COUNT_DTYPE
from caveflow.core.plugin.hookspecs import hookimpl
from caveflow.core.plugin.registry import load_registry
from caveflow.plugins.surface_flow import relax_surface, stable_step_cells
from conftest import write_case

NO_COUNTS = np.zeros(1, COUNT_DTYPE)  # no arching counts to keep
NO_CHANGES = np.zeros(1, np.int64)  # no moved cells to record

REPOSE = 37.0


def steepest_slope_deg(state, dx, dy, dz):
    h = pile_tops(state).astype(float) * dz
    sx = np.abs(np.diff(h, axis=0)) / dx
    sy = np.abs(np.diff(h, axis=1)) / dy
    return math.degrees(math.atan(max(sx.max(initial=0), sy.max(initial=0))))


class SlopeRecorder:
    """An observer plugin: the steepest surface slope after each shift."""

    def __init__(self):
        self.slopes = []

    @hookimpl
    def caveflow_shift_finished(self, run, tally):
        dx, dy, dz = run.grid.geometry.cell_size
        self.slopes.append(steepest_slope_deg(run.grid.state, dx, dy, dz))


def run_with_recorder(tmp_path, surface_flow: bool):
    folder = write_case(tmp_path / f"sf{surface_flow}", nx=16, ny=12, nz=30, contact_k=20,
                        surface_k=lambda i, j: 18 if i < 8 else 30,
                        drawpoints=((5.0, 6.0), (11.0, 6.0)), tonnes=[6.0, 3.0], shifts=50,
                        rules=f"[rules.surface_flow]\nenabled = {str(surface_flow).lower()}\n"
                              f"repose_angle = {REPOSE}\n[rules.arching]\nenabled = false\n")
    registry = load_registry(entry_point_plugins=False)
    rec = SlopeRecorder()
    registry.register(rec, name="slope-recorder")
    r = simulate(load_case(folder), registry=registry)
    return r, rec.slopes


def test_no_slope_exceeds_repose_after_any_shift(tmp_path):
    r, slopes = run_with_recorder(tmp_path, True)
    assert len(slopes) == 50
    assert max(slopes) <= REPOSE + 1e-9, max(slopes)
    assert r.context.rule("surface_flow").moved > 0  # it did work


def test_without_surface_flow_the_bench_stays_steeper(tmp_path):
    _, slopes = run_with_recorder(tmp_path, False)
    assert max(slopes) > REPOSE


def test_relax_a_spike_conserves_rock_and_settles():
    nx, ny, nz = 9, 9, 20
    state = np.full((nx, ny, nz), AIR, np.int8)
    state[:, :, :2] = GRANULAR
    state[4, 4, :15] = GRANULAR
    origin = np.where(state == GRANULAR, np.arange(nx * ny * nz).reshape(state.shape), -1).astype(np.int32)
    before = np.sort(origin[origin >= 0])
    lim = stable_step_cells(REPOSE, 1.0, 0.5)  # floor(tan 37 / 0.5) = 1 cell
    assert lim == 1
    heights = np.zeros((nx, ny), np.int64)
    moved = relax_surface(state, origin, lim, lim, np.uint64(3), 0, heights, np.zeros(nx * ny, np.uint8), True,
                          NO_COUNTS, NO_CHANGES)[0]
    assert moved > 0
    assert np.array_equal(heights, pile_tops(state))  # the heights it keeps are right
    # a later relaxation that is told which column changed measures only that one: a pile
    # raised on it spreads again, and the kept heights stay right
    assert np.array_equal(np.sort(origin[origin >= 0]), before)
    state[0, 0, 2:12] = GRANULAR
    origin[0, 0, 2:12] = np.arange(10) + nx * ny * nz
    before = np.sort(origin[origin >= 0])
    touched = np.zeros(nx * ny, np.uint8)
    touched[0] = 1
    again_state, again_origin = state.copy(), origin.copy()
    assert relax_surface(state, origin, lim, lim, np.uint64(3), 1, heights, touched, False, NO_COUNTS, NO_CHANGES)[0] > 0
    assert np.array_equal(heights, pile_tops(state))
    # ... and gives exactly what measuring and visiting every column gives
    relax_surface(again_state, again_origin, lim, lim, np.uint64(3), 1, np.zeros((nx, ny), np.int64),
                  touched, True, NO_COUNTS, NO_CHANGES)
    assert np.array_equal(again_state, state) and np.array_equal(again_origin, origin)
    assert np.array_equal(np.sort(origin[origin >= 0]), before)
    assert np.all((state == GRANULAR) == (origin >= 0))
    h = pile_tops(state)
    assert np.abs(np.diff(h, axis=0)).max() <= lim and np.abs(np.diff(h, axis=1)).max() <= lim
    # a one-cell step is the finest slope, so an unresolvable angle still settles, to one-cell steps
    assert stable_step_cells(30.0, 1.0, 1.0) == 1


def test_warns_when_the_grid_cannot_resolve_the_angle(tmp_path):
    folder = write_case(tmp_path / "cubic", cell=(1.0, 1.0, 1.0), shifts=2,
                        rules="[rules.surface_flow]\nrepose_angle = 37\n")
    with pytest.warns(UserWarning, match="below the finest slope"):
        simulate(load_case(folder))


def test_walk_marks_every_column_whose_top_it_moves(tmp_path, monkeypatch):
    """Surface flow re-measures only the columns the walk marked (`touched_columns`) and trusts
    its kept heights elsewhere. Measuring every column every shift must give the same run:
    a column the walk changed but did not mark would make the two differ."""
    from caveflow.plugins.surface_flow import SurfaceFlow

    folder = write_case(tmp_path / "marks", nx=16, ny=12, nz=30, contact_k=16,
                        surface_k=lambda i, j: 22 if i < 8 else 30,
                        drawpoints=((4.0, 4.0), (11.0, 6.0), (6.0, 9.0)), tonnes=[8.0, 5.0, 6.0],
                        shifts=70, rules=f"[rules.surface_flow]\nrepose_angle = {REPOSE}\n")
    marked = simulate(load_case(folder))
    assert marked.context.rule("surface_flow").moved > 0

    relax = SurfaceFlow.after_shift

    def measure_all(self, run, shift):
        self.full_next = True
        relax(self, run, shift)

    monkeypatch.setattr(SurfaceFlow, "after_shift", measure_all)
    every = simulate(load_case(folder))
    assert marked.context.rule("surface_flow").moved == every.context.rule("surface_flow").moved
    assert marked.draw.equals(every.draw)
    assert np.array_equal(marked.context.grid.state, every.context.grid.state)
    assert np.array_equal(marked.context.grid.origin, every.context.grid.origin)


def test_kept_heights_stay_exact_with_stalled_voids_under_the_surface(tmp_path, monkeypatch):
    """With arching, voids stall in the mass and under the surface; the walk then marks a
    column only where the rock it moves may be the column's top (a run of voids topped by rock
    shows it is not). After every shift's relaxation the heights surface flow keeps must be
    every column's true pile height, and the run must equal one that measures every column.
    (Checked: skipping the mark under any run of voids fails it; threshold 3 stalls too few.)"""
    from caveflow.plugins.surface_flow import SurfaceFlow, pile_heights

    folder = write_case(tmp_path / "stalls", nx=16, ny=12, nz=30, contact_k=16,
                        surface_k=lambda i, j: 24 if i < 8 else 30,
                        drawpoints=((4.0, 4.0), (11.0, 6.0), (6.0, 9.0)), tonnes=[8.0, 5.0, 6.0],
                        shifts=70, rules=f"[rules.surface_flow]\nrepose_angle = {REPOSE}\n"
                                         "[rules.arching]\nenabled = true\nthreshold = 5\n")
    relax = SurfaceFlow.after_shift
    checked = []

    def checking(self, run, shift):
        relax(self, run, shift)
        assert np.array_equal(self.heights, pile_heights(run.grid.state)), f"shift {shift}"
        checked.append(int((run.grid.state == 1).sum()))  # stalled voids left after the shift

    monkeypatch.setattr(SurfaceFlow, "after_shift", checking)
    marked = simulate(load_case(folder))
    assert len(checked) == 70 and max(checked) > 0  # voids did stall

    def measure_all(self, run, shift):
        self.full_next = True
        relax(self, run, shift)

    monkeypatch.setattr(SurfaceFlow, "after_shift", measure_all)
    every = simulate(load_case(folder))
    assert marked.context.rule("surface_flow").moved == every.context.rule("surface_flow").moved > 0
    assert marked.draw.equals(every.draw)
    assert np.array_equal(marked.context.grid.state, every.context.grid.state)
