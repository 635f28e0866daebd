"""Drawpoints anywhere: an opening's cells follow the drawpoint's position and width, and
`caveflow check` says where the grid cannot lay an opening close to its drawpoint or a
schedule asks a drawpoint for more than its column holds."""

from __future__ import annotations

import numpy as np
import pytest

from caveflow.core.model.grid import GridGeometry
from caveflow.core.model.openings import opening_cells, opening_offset, square_cells
from conftest import run_cli, write_case


def _geom(d=3.0, n=20):
    """Cells of d m with centres at d/2 + k d."""
    return GridGeometry(shape=(n, n, 4), cell_size=(d, d, d), origin=(d / 2, d / 2, d / 2))


@pytest.mark.parametrize("d", [1.0, 2.5, 3.0])
def test_the_area_is_within_half_a_cell_of_width_squared_whatever_the_offset(d):
    geom = _geom(d)
    rng = np.random.default_rng(4)
    for _ in range(400):
        w = float(rng.uniform(0.5, 6) * d)
        x, y = (float(v) for v in rng.uniform(4 * d, 16 * d, 2))
        cells = opening_cells(geom, x, y, w, 0)
        n = round(np.sqrt(len(cells)))
        assert n * n == len(cells)                       # a square of whole cells
        assert abs(n * d - w) <= 0.5 * d + 1e-9 or n == 1  # within half a cell of the width
        ox, oy = opening_offset(geom, x, y, w)
        assert abs(ox) <= 0.5 * d + 1e-9 and abs(oy) <= 0.5 * d + 1e-9


def test_a_drawpoint_0_9_m_off_a_cell_centre_gets_one_3_m_cell_not_four():
    geom = _geom(3.0)
    # cell centres at 1.5, 4.5, ...: a 3 m opening at 10.5 + 0.9 m
    assert len(opening_cells(geom, 11.4, 10.5, 3.0, 0)) == 1
    assert len(opening_cells(geom, 12.0, 12.0, 3.0, 0)) == 1   # on a cell corner: still one cell
    assert len(square_cells(geom, 12.0, 12.0, 3.0, 0)) == 4    # the worn square takes every centre within it


def test_openings_on_cell_centres_and_edges_are_as_before():
    """Where a drawpoint sits on a cell centre (odd widths in cells) or a cell edge (even), the
    opening is the square of cell centres within its width, as it always was."""
    geom = _geom(1.0)
    for x, w in [(10.5, 1.0), (10.5, 3.0), (10.0, 2.0), (10.0, 4.0)]:
        assert set(opening_cells(geom, x, x, w, 0)) == set(square_cells(geom, x, x, w, 0))


def test_check_warns_of_an_opening_laid_off_its_drawpoint_and_of_a_schedule_beyond_the_column(tmp_path):
    # 1 m cells, 2 m openings: DP1 on a cell edge (exact), DP2 on a cell centre (half a cell off)
    case = write_case(tmp_path / "c", drawpoints=((3.0, 4.0), (8.5, 4.5)), shifts=400, tonnes=3.0)
    res = run_cli("check", str(case))
    assert res.returncode == 0, res.stderr
    assert "drawpoint 'DP2' at (8.5, 4.5) m: its 2 m opening is laid" in res.stderr
    assert "'DP1' at" not in res.stderr
    assert "the schedule asks for 1,200 t, more than its column holds" in res.stderr


def test_a_run_lays_a_one_cell_opening_on_a_cell_corner_and_warns(tmp_path):
    """A 1 m opening on the corner of four 1 m cells: one cell (the square rule took all four,
    four times the area), and the run says it is laid half a cell off."""
    from caveflow.core.engine.footprint import footprint_of
    from caveflow.core.inputs.case import load_case
    from caveflow.core.model.grid import GridState

    case_dir = write_case(tmp_path / "c", drawpoints=((3.0, 4.0),), width=1.0, shifts=5, tonnes=1.0)
    case = load_case(case_dir)
    grid = GridState.from_block_model(case.block_model)
    fp = footprint_of(case, grid, np.array([grid.material_code("waste")]))
    assert (fp.openings[0] >= 0).sum() == 1
    res = run_cli("run", str(case_dir), "--out", str(tmp_path / "o"), "--quiet")
    assert res.returncode == 0, res.stderr
    assert "drawpoint 'DP1' at (3, 4) m: its 1 m opening is laid +0.50 m along x and +0.50 m along y" in res.stderr
