"""The walk's fast paths give FlowSim's rule exactly: counted arching, bands on threads, and
the block model read in chunks."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from caveflow.core.engine.draw import plan_regions
from caveflow.core.engine.kernel_builder import load_kernel
from caveflow.core.engine.simulate import simulate
from caveflow.core.errors import CaseError
from caveflow.core.inputs import block_model
from caveflow.core.inputs.case import load_case
from caveflow.core.model.grid import VOID
from caveflow.core.model.void_counts import COUNT_DTYPE, POPCOUNT9
from caveflow.plugins.arching import void_may_climb
from conftest import write_case


def _no_void_left_that_may_climb(state: np.ndarray, threshold: int) -> list[tuple[int, int, int]]:
    """Voids that FlowSim's rule would still let climb: enough voids round them (eq. 5,
    the reference gate) and rock above to fall in. The walk must leave none."""
    nx, ny, nz = state.shape
    origin = np.zeros(1, np.int32)
    bad = []
    for i, j, k in zip(*np.nonzero(state == VOID), strict=True):
        if k == nz - 1 or not void_may_climb(state, origin, i, j, k, np.array([float(threshold)])):
            continue
        above = state[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2, k + 1]
        if (above == 0).any():
            bad.append((int(i), int(j), int(k)))
    return bad


@pytest.mark.parametrize("threshold", [3, 4, 6])
def test_counted_arching_keeps_exact_counts_and_leaves_no_climbable_void(tmp_path, threshold):
    # 120 shifts: enough draw for surface flow to slide cells (50 shifts gave none)
    folder = write_case(tmp_path / "c", nx=16, ny=10, nz=30, drawpoints=((4.0, 5.0), (11.0, 5.0)),
                        shifts=120, tonnes=[5.0, 3.0],
                        rules=f"[rules.arching]\nthreshold = {threshold}\n[rules.surface_flow]\nenabled = true\n")
    r = simulate(load_case(folder))
    state = r.context.grid.state
    assert (state == VOID).sum() > 20  # arching held voids in the mass
    assert _no_void_left_that_may_climb(state, threshold) == []
    kernel = load_kernel([])
    fresh = np.zeros(state.size, COUNT_DTYPE)
    kernel.void_counts(state, fresh)
    # the counts the walk kept, and surface flow between shifts (it keeps them itself: the grid
    # is not compared with a copy), equal a recount
    assert r.context.void_counts_to_keep() is not None and r.context.rule("surface_flow").moved > 0
    kept = r.context.void_counts_to_keep()
    assert np.array_equal(kept, fresh)


def test_void_masks_say_which_cells_round_are_voids_and_count_them():
    # the walk's masks against a plain numpy statement of seed eq. 5's neighbourhood: bit b of
    # a cell's mask is the cell at offset (b // 3 - 1, b % 3 - 1) at its level, voids and air
    # alike, nothing outside the grid; their popcount is the 3 x 3 count
    rng = np.random.default_rng(7)
    state = rng.choice(np.array([-1, 0, 1, 2], np.int8), size=(7, 5, 4), p=[0.1, 0.5, 0.3, 0.1])
    masks = np.zeros(state.size, COUNT_DTYPE)
    load_kernel([]).void_counts(state, masks)
    masks = masks.reshape(state.shape)
    padded = np.pad(state > 0, ((1, 1), (1, 1), (0, 0)))
    count = np.zeros(state.shape, np.int64)
    for b in range(9):
        di, dj = b // 3 - 1, b % 3 - 1
        void_there = padded[1 + di:1 + di + state.shape[0], 1 + dj:1 + dj + state.shape[1], :]
        assert np.array_equal((masks >> b) & 1 == 1, void_there), b
        count += void_there
    assert np.array_equal(POPCOUNT9[masks], count)


def test_bands_give_the_same_result_on_one_or_two_threads(tmp_path):
    dps = tuple((x + 0.5, 4.0) for x in range(6, 140, 11))
    folder = write_case(tmp_path / "wide", nx=144, ny=8, nz=20, drawpoints=dps, shifts=40, tonnes=2.5)
    case = load_case(folder)
    regions, serial = plan_regions(144, np.zeros((1, 1), np.int64), 8, 20)
    assert len(regions) == 2
    one = simulate(case, threads=1)
    two = simulate(case, threads=2)
    pd.testing.assert_frame_equal(one.draw, two.draw)
    assert np.array_equal(one.context.grid.state, two.context.grid.state)
    assert np.array_equal(one.context.grid.origin, two.context.grid.origin)
    # rock is conserved across the cut and drawpoints on it were drawn too
    grid = one.context.grid
    everything = np.sort(np.concatenate([grid.origin[grid.origin >= 0], one.extraction["origin"].to_numpy()]))
    assert np.array_equal(everything, np.arange(grid.geometry.n_cells))
    assert (one.draw.groupby("drawpoint")["tonnes"].sum() > 0).all()


def test_regions_keep_a_free_column_between_bands():
    openings = np.array([[(c * 4 + 1) * 5] for c in range(128)], np.int64)  # one cell per column
    regions, serial = plan_regions(128, openings, 4, 5)
    (a, b) = regions
    assert a.hi + 2 + 1 < b.lo - 2  # between the columns each band touches, one is free
    assert a.mine.sum() + b.mine.sum() + serial.mine.sum() == 128
    assert serial.mine.sum() >= 5  # openings on the cut are drawn serially


def test_block_model_read_in_chunks_is_the_same_and_names_the_right_row(tmp_path, monkeypatch):
    folder = write_case(tmp_path / "bm")
    whole = load_case(folder).block_model
    monkeypatch.setattr(block_model, "CHUNK_ROWS", 97)
    chunked = load_case(folder).block_model
    for name in ("material", "grade", "mass"):
        assert np.array_equal(getattr(whole, name), getattr(chunked, name))
    assert whole.geometry == chunked.geometry
    bm = pd.read_csv(folder / "block_model.csv")
    bm.loc[500, "grade"] = -1.0
    bm.to_csv(folder / "block_model.csv", index=False)
    with pytest.raises(CaseError) as err:
        load_case(folder)
    assert err.value.row == 501 and err.value.column == "grade"
    bm.loc[500, "grade"] = 1.0
    bm.loc[700, ["x", "y", "z"]] = bm.loc[20, ["x", "y", "z"]].to_numpy()
    bm.to_csv(folder / "block_model.csv", index=False)
    with pytest.raises(CaseError) as err:
        load_case(folder)
    assert err.value.row == 701 and "also given in row 21" in err.value.message


def test_surface_flow_measuring_only_changed_columns_changes_nothing(tmp_path, monkeypatch):
    from caveflow.plugins.surface_flow import SurfaceFlow

    folder = write_case(tmp_path / "sf", nx=14, ny=10, nz=30, drawpoints=((4.0, 5.0), (10.0, 5.0)),
                        shifts=160, tonnes=[4.0, 2.5], contact_k=10)
    case = load_case(folder)
    quick = simulate(case)
    setup = SurfaceFlow.setup

    def always_full(self, run):
        setup(self, run)
        self.others_write_state = True  # measure every column every shift

    monkeypatch.setattr(SurfaceFlow, "setup", always_full)
    full = simulate(case)
    assert full.context.rule("surface_flow").moved == quick.context.rule("surface_flow").moved > 0
    pd.testing.assert_frame_equal(quick.draw, full.draw)
    assert np.array_equal(quick.context.grid.origin, full.context.grid.origin)
