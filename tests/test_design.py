"""`caveflow design` on a tiny production level: every layout's case is written and run,
PED falls as drawpoint spacing grows (FlowSim Fig. 6), and the charts and tables are there."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from caveflow.core.cli import main
from caveflow.core.inputs.case import load_case
from caveflow.core.planning.design import Layout, interior, layout_case, spacing_effects, sweep


def test_a_layout_case_is_a_normal_case_with_concurrent_draw(tmp_path):
    folder = layout_case(tmp_path / "lay", Layout(8.0, 6.0, 10.0), cell=(1.0, 1.0, 0.5), n_drifts=3, per_drift=3,
                         width=2.0, waste_m=4.0, rate_t=12.0, draw_pct=100.0)
    case = load_case(folder)
    assert case.geometry.shape == (24, 18, 28)
    assert len(case.drawpoints) == 9 and set(case.drawpoints["x"]) == {4.0, 12.0, 20.0}
    sched = case.schedule
    assert sched.groupby("shift")["drawpoint"].nunique().eq(9).all()  # concurrent draw
    assert sched.groupby("drawpoint")["tonnes"].sum().iloc[0] >= 8 * 6 * 10 * 2.0  # 100 % of the ore column
    assert interior(case.drawpoints) == ["D11"]
    assert case.config["shut_off"]["cutoff_grade"] is None  # the cut-off is read off the curves


def test_the_sweep_is_every_spacing_at_the_first_height_and_every_height_at_the_middle_spacing():
    s = sweep([26, 30], [13, 15], [150, 100], Layout(30, 15, 150))
    assert len(s) == 5 and Layout(30, 15, 100) in s and Layout(26, 13, 100) not in s


def test_design_sweep_writes_the_seeds_charts_and_ped_falls_with_spacing(tmp_path, capsys):
    out = tmp_path / "design"
    assert main(["design", "--out", str(out), "--drift-spacing", "6", "--drawpoint-spacing", "4,8",
                 "--ore-column", "12,8", "--cell", "1", "--drifts", "3", "--per-drift", "3", "--width", "2",
                 "--realisations", "2", "--workers", "1", "--draw-pct", "160"]) == 0
    assert "layouts x 2 realisations" in capsys.readouterr().out
    for f in ("design.parquet", "design_runs.parquet", "design_curves.parquet", "design.json", "ped_spacing.png",
              "recovery_at_cutoff.png", "report.html"):
        assert (out / f).is_file(), f
    table = pd.read_parquet(out / "design.parquet").set_index("layout")
    assert len(table) == 3 and (table["realisations"] == 2).all()
    assert table.loc["dc6_de4_h12", "ped_pct"] > table.loc["dc6_de8_h12", "ped_pct"]  # FlowSim Fig. 6
    assert np.isfinite(table["metal_recovery_at_cutoff_pct"]).all()
    assert (table["metal_recovery_at_cutoff_pct"].between(1, 100)).all()
    assert len(pd.read_parquet(out / "design_runs.parquet")) == 6
    record = json.loads((out / "design.json").read_text())
    assert "Spearman" in record["trend"] and "per m of drawpoint spacing" in record["trend"]
    effect = record["spacing_effects"]["de_m"]
    assert effect["ci95"][0] <= effect["ped_pct_per_m"] <= effect["ci95"][1]
    assert "dc_m" not in record["spacing_effects"]  # one drift spacing: no slope to give
    assert (out / "layouts" / "dc6_de8_h12" / "case.toml").is_file()


def test_bad_design_options_are_errors(tmp_path, capsys):
    assert main(["design", "--out", str(tmp_path / "d"), "--drawpoint-spacing", "4,x"]) == 2
    assert "--drawpoint-spacing" in capsys.readouterr().err
    assert main(["design", "--out", str(tmp_path / "d"), "--drawpoint-spacing", "13"]) == 2
    assert "not a whole number of 2.5 m cells" in capsys.readouterr().err
    f = tmp_path / "file"
    f.write_text("keep")
    assert main(["design", "--out", str(f)]) == 2
    assert "--out names a file" in capsys.readouterr().err and f.read_text() == "keep"


def _runs(slope_dc: float, slope_de: float, realisations: int, seed: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = [{"dc_m": dc, "de_m": de, "ore_column_m": 150.0, "realisation": r,
             "ped_pct": 90 + slope_dc * dc + slope_de * de + rng.normal(0, 1.3)}
            for dc in (25, 30, 35) for de in (10, 15, 20) for r in range(realisations)]
    rows += [{"dc_m": 30, "de_m": 15, "ore_column_m": 100.0, "realisation": r, "ped_pct": 20.0}
             for r in range(realisations)]  # another height: not in the spacing fit
    return pd.DataFrame(rows)


def test_spacing_effects_recover_known_slopes_and_say_when_noise_hides_them():
    height, eff = spacing_effects(_runs(-0.6, -0.2, 8, seed=1))
    assert height == 150.0
    assert eff["dc_m"].direction == "falls" and eff["de_m"].direction == "falls"
    for axis, true in (("dc_m", -0.6), ("de_m", -0.2)):
        assert eff[axis].low < true < eff[axis].high
        assert abs(eff[axis].slope - true) < 3 * eff[axis].se
    # no effect at all: over 40 noise-only studies the 95 % intervals exclude zero about 5 % of the time
    resolved = sum(e.direction != "not resolved" for s in range(40) for e in spacing_effects(_runs(0, 0, 4, s))[1].values())
    assert resolved <= 10  # of 80 intervals; expected 4
