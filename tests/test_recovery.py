"""Mixing chart and recovery curves (FlowSim Figs. 7-8) from the drawn rocks' in-situ origins."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from caveflow.core.analysis.recovery import (
    achieved_recovery,
    mixing_and_recovery,
    recovery_at_cutoff,
)
from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from caveflow.core.model.columns import tonnes_per_metre
from conftest import write_case


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = write_case(tmp_path_factory.mktemp("rec") / "c", nz=24, contact_k=14, shifts=150, tonnes=3.0)
    return simulate(load_case(folder))


def test_mixing_fractions_and_recovery_are_consistent_with_the_draw(run):
    t = mixing_and_recovery(run, slice_m=2.0, band_m=1.0)
    mix, rec, curve = t["mixing"], t["recovery"], t["recovery_curve"]
    assert np.allclose(mix.groupby("extracted_height_m")["fraction"].sum(), 1.0)
    assert np.isclose(mix["mass_t"].sum(), run.draw["tonnes"].sum())
    assert np.isclose(curve["drawn_t"].sum(), run.draw["tonnes"].sum())
    # each slice's recovery only grows with extracted height and never passes 100 %
    for _, g in rec.groupby("slice"):
        assert g["recovered_pct"].is_monotonic_increasing
    assert rec["recovered_pct"].between(0, 100 + 1e-9).all()
    # the first metre drawn comes mostly from the bottom slice; the top ore slice is drawn later
    first = mix[mix["extracted_height_m"] == mix["extracted_height_m"].min()].set_index("slice")
    assert first["fraction"].idxmax() == 0 and 3 not in first.index
    # early draw is all from low slices; dilution rises with height
    assert curve["dilution_pct"].iloc[0] == 0 and curve["dilution_pct"].iloc[-1] > 0
    assert curve["metal_recovery_pct"].is_monotonic_increasing


def test_recovery_at_cutoff_reads_the_first_band_below_cutoff():
    curve = pd.DataFrame({"extracted_height_m": [10, 20, 30, 40], "grade": [1.0, 0.8, 0.5, 0.2],
                          "dilution_pct": [0, 20, 50, 80], "ore_recovery_pct": [10, 30, 45, 50],
                          "metal_recovery_pct": [10, 30, 45, 50]})
    r = recovery_at_cutoff(curve, 0.6)
    assert (r.height_m, r.dilution_pct, r.metal_recovery_pct) == (20, 50, 30)
    with pytest.raises(ValueError, match="never falls below"):
        recovery_at_cutoff(curve, 0.1)
    # a dilution limit reads the same curve: 40 % is first reached in the 30 m band
    d = recovery_at_cutoff(curve, dilution_limit_pct=40)
    assert (d.height_m, d.metal_recovery_pct) == (20, 30)
    with pytest.raises(ValueError, match="one of"):
        recovery_at_cutoff(curve)


def test_tonnes_per_metre_is_area_times_density(run):
    fp = run.context.footprint
    # each of the two drawpoints owns 48 columns of 1 x 1 m at 2 t/m3: 96 t per metre drawn
    np.testing.assert_allclose(tonnes_per_metre(run.context.grid, fp.influence, fp.level), [96.0, 96.0])


def test_achieved_recovery_matches_the_draw(run):
    a = achieved_recovery(run)
    g = run.context.grid
    ore_metal_insitu = float((g.insitu_mass * g.insitu_grade).sum())
    drawn_metal = float((run.draw["tonnes"] * run.draw["grade"].fillna(0)).sum())
    assert np.isclose(a["metal_recovery_pct"], 100 * drawn_metal / ore_metal_insitu)
