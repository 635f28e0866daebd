"""brow_wear: openings widen with cumulative tonnes up to a cap; solid brow rock joins the flow."""

from __future__ import annotations

import numpy as np
import pandas as pd

from caveflow.core.engine.footprint import build_footprint, footprint_of
from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from caveflow.core.model.grid import GRANULAR, GridState
from conftest import run_cli, write_case

WEAR = '[rules.brow_wear]\nenabled = true\nrate_m_per_kt = 10.0\nmax_width_m = 4.0\nscope = ["DP1"]\n'


def test_only_scoped_openings_widen_and_stop_at_the_maximum(tmp_path):
    r = simulate(load_case(write_case(tmp_path / "c", rules=WEAR, shifts=80)))
    fp = r.context.footprint
    # DP1 drew 240 t: 2 m + 10 m/kt x 0.24 kt = 4.4 m, capped at 4 m; DP2 is out of scope
    assert fp.width[0] == 4.0 and fp.width[1] == 2.0
    assert (fp.openings[0] >= 0).sum() == 16 and (fp.openings[1] >= 0).sum() == 4
    worn = r.events[r.events["kind"] == "brow_worn"]
    assert set(worn["drawpoint"]) == {"DP1"}
    # the opening gained cells once, when 2 m + wear first reached the next cell centres (> 3 m)
    assert len(worn) == 1 and 3.0 < worn["value"].iloc[0] < 4.0
    # a widened opening draws from cells outside the original 2 x 2 of DP1
    nz, ny = 24, 8
    o = r.extraction.loc[r.extraction["dp"] == 0, "origin"].to_numpy()
    i, k = o // (ny * nz), o % nz
    assert ((k == 0) & ((i < 2) | (i > 3))).any()


def test_solid_brow_cells_turn_granular_and_are_drawn(tmp_path):
    folder = write_case(tmp_path / "c", rules=WEAR, shifts=80)
    bm = pd.read_csv(folder / "block_model.csv")
    # a solid brow: the extraction-level cells round DP1's 2 x 2 opening (x 1-5 m, y 2-6 m)
    brow = (bm["z"] < 0.5) & bm["x"].between(1, 5) & bm["y"].between(2, 6) \
        & ~(bm["x"].between(2, 4) & bm["y"].between(3, 5))
    bm.loc[brow, "material"] = "solid"
    bm.to_csv(folder / "block_model.csv", index=False)
    case = load_case(folder)
    r = simulate(case)
    g = r.context.grid
    assert (g.state[1:5, 2:6, 0] != -1).all()          # the worn brow is broken rock now
    assert (g.state[0, :, 0] == GRANULAR).all()
    drawn = set(r.extraction["origin"].tolist())
    brow_cells = np.flatnonzero(g.insitu_material == g.material_code("solid"))
    assert drawn & set(brow_cells.tolist())             # and some of it was drawn


def test_unknown_drawpoint_in_scope_is_a_case_error(tmp_path):
    folder = write_case(tmp_path / "c", rules=WEAR.replace('["DP1"]', '["DP9"]'))
    p = run_cli("run", str(folder), "--out", str(tmp_path / "out"))
    assert p.returncode == 2
    assert "rules.brow_wear.scope" in p.stderr and "DP9" in p.stderr


def test_a_widened_opening_does_not_carry_into_the_next_run_of_the_case(tmp_path):
    """Runs of one case share its footprint as built (`footprint.footprint_of`), each on its
    own copy: the first run's worn openings are not the second run's starting ones."""
    case = load_case(write_case(tmp_path / "c", rules=WEAR, shifts=80))
    first, second = simulate(case), simulate(case)
    assert first.context.footprint.width[0] == 4.0 and second.context.footprint.width[0] == 4.0
    pd.testing.assert_frame_equal(first.draw, second.draw, check_exact=True)
    pd.testing.assert_frame_equal(first.extraction, second.extraction, check_exact=True)
    grid = GridState.from_block_model(case.block_model)
    codes = np.array([grid.material_code("waste")], np.int64)
    fresh = footprint_of(case, grid, codes)
    assert fresh.width[0] == 2.0 and (fresh.openings[0] >= 0).sum() == 4


def test_drawpoints_edited_in_place_get_their_own_footprint(tmp_path):
    case = load_case(write_case(tmp_path / "c"))
    grid = GridState.from_block_model(case.block_model)
    codes = np.array([grid.material_code("waste")], np.int64)
    assert (footprint_of(case, grid, codes).openings[0] >= 0).sum() == 4
    case.drawpoints.loc[0, "width"] = 4.0
    fp = footprint_of(case, grid, codes)
    np.testing.assert_array_equal(fp.openings, build_footprint(case, grid, codes).openings)
    assert (fp.openings[0] >= 0).sum() == 16


def test_the_kept_footprints_keep_no_block_model_alive(tmp_path):
    import gc
    import weakref

    case = load_case(write_case(tmp_path / "c"))
    simulate(case)
    gone = weakref.ref(case.block_model)
    del case
    gc.collect()
    assert gone() is None
