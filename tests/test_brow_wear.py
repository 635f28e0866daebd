"""brow_wear: openings widen with cumulative tonnes up to a cap; solid brow rock joins the flow."""

from __future__ import annotations

import numpy as np
import pandas as pd

from caveflow.core.case import load_case
from caveflow.core.engine import simulate
from caveflow.core.grid import GRANULAR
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
