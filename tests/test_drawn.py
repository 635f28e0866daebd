"""Every recorded row counts: a replay that stops drawing cannot beat one that draws what the
mine drew (`drawn`, the tonnes term of the deviance and of the calibration misfit, and the
held-out shortfall check of the diagnosis)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from caveflow.core.analysis.calibrate import errors_of
from caveflow.core.analysis.compare import measured_scales
from caveflow.core.analysis.drawn import falls_short, shortfall, with_scheduled_tonnes
from caveflow.core.analysis.ensemble import run_ensembles
from caveflow.core.analysis.residuals import Deviance, bin_residuals
from caveflow.core.diagnosis.diagnose import _rejection
from caveflow.core.diagnosis.synth import Concealment, synthesize
from caveflow.core.inputs.case import load_case
from caveflow.core.inputs.layouts import caving_case

# a cave back 12 m up that caves 5 mm a shift: the draw hangs up under it once the broken
# rock below is out, about three fifths of the schedule left undrawn
HUNG = ("rules.cave_direction.enabled=true", "rules.cave_direction.back_height_m=12.0",
        "rules.cave_direction.rate_m_per_shift=0.005", "rules.cave_direction.anisotropy=0.5",
        "rules.cave_direction.azimuth_deg=90.0")


def test_scheduled_tonnes_fill_the_rows_the_mine_left_without():
    sched = pd.DataFrame({"shift": [0, 0, 1], "drawpoint": ["A", "B", "A"], "tonnes": [10.0, 12.0, 11.0]})
    rec = pd.DataFrame({"shift": [0, 0, 1, 2], "drawpoint": ["A", "B", "A", "A"], "grade": [1.0, 0.9, 1.1, 1.0],
                        "tonnes": [9.5, np.nan, np.nan, np.nan]})
    out = with_scheduled_tonnes(rec, sched)
    assert out["tonnes"].tolist()[:3] == [9.5, 12.0, 11.0]  # the mine's where it reported them
    assert np.isnan(out["tonnes"].iloc[3])                  # a shift the schedule does not list
    assert out["grade"].tolist() == rec["grade"].tolist()
    no_tonnes = with_scheduled_tonnes(rec.drop(columns="tonnes"), sched)
    assert no_tonnes["tonnes"].tolist()[:3] == [10.0, 12.0, 11.0]


@pytest.fixture(scope="module")
def lateral_case(tmp_path_factory):
    """A 4 x 3 sector whose recordings (without tonnes, as many mines keep them) hold lateral
    dilution from the west, which the baseline lacks."""
    root = tmp_path_factory.mktemp("drawn")
    d = caving_case(root / "case", seed=5, nx_dp=4, ny_dp=3)
    rec = synthesize(d, Concealment("lateral_dilution", {"side": "west", "reach_m": 6.0}), d / "recorded.csv",
                     root / "truth", noise_seed=1).drop(columns="tonnes")
    case = load_case(d, ['tables.recorded=""'])
    base, hung = run_ensembles(str(case.path), 0, 3, [(), HUNG])
    return case, rec, base, hung


def test_a_replay_that_hangs_up_used_to_win_and_now_never_beats_the_baseline(lateral_case):
    """On grade and dilution alone (the objective before), the hung-up replay scores better
    than the baseline: it loses the late rows where lateral dilution shows, and with them
    the misfit it cannot explain. With the schedule's tonnes at every recorded row it is far
    worse, and the held-out check names it for what it is."""
    case, rec, base, hung = lateral_case
    old_b, old_ref = bin_residuals(base, rec)
    old = Deviance(rec, old_ref, old_b)
    assert old(hung) < old(base), (old(hung), old(base))  # the hole: it used to win

    full = with_scheduled_tonnes(rec, case.schedule)
    b, ref = bin_residuals(base, full)
    dev = Deviance(full, ref, b)
    assert dev(hung) > 2 * dev(base), (dev(hung), dev(base))
    assert dev.by_metric(hung)["tonnes"] > dev.by_metric(base)["grade"] + dev.by_metric(base)["dilution"]
    scales = measured_scales(full)
    assert errors_of(hung, full, scales)["misfit"] > errors_of(base, full, scales)["misfit"]

    short_b, short_h = shortfall(base), shortfall(hung)
    assert short_h["short_pct"] > 30 and short_b["short_t"] < short_h["short_t"]
    assert falls_short(short_h, short_b) and not falls_short(short_b, short_b)
    # even a held-out grade and dilution deviance that fell does not save it, when the tonnes rise
    why = _rejection(short_h, short_b, {"grade": 0.0, "tonnes": 100.0}, {"grade": 1e9, "tonnes": 10.0}, {})
    assert why is not None and "undrawn" in why and "the recorded tonnes contradict it" in why
    # where the recorded tonnes show the same shortfall (the mine's drawpoints hung up too), it stands
    assert _rejection(short_h, short_b, {"grade": 0.0, "tonnes": 10.0}, {"grade": 1e9, "tonnes": 10.0}, {}) is None


def _ensemble(draws):
    from caveflow.core.analysis.ensemble import Ensemble
    from caveflow.core.analysis.executor import RunTask, TaskResult

    return Ensemble("case", (), [TaskResult(RunTask("case", i, (), None), d, pd.DataFrame()) for i, d in enumerate(draws)])


def test_a_held_out_rmse_that_rises_beyond_its_spread_is_worse_and_one_within_it_is_not():
    from caveflow.core.analysis.rmse_check import rmse_change

    rng = np.random.default_rng(0)
    rows = pd.DataFrame({"shift": np.repeat(np.arange(50), 2), "drawpoint": ["A", "B"] * 50})
    truth = 1.0 + 0.1 * np.sin(np.arange(100) / 7)
    rec = rows.assign(grade=truth + rng.normal(0, 0.05, 100), dilution_pct=np.full(100, 10.0))

    def realisations(bias):
        return [rows.assign(grade=truth + bias + rng.normal(0, 0.05, 100), dilution_pct=10.0 + rng.normal(0, 3, 100))
                for _ in range(8)]

    base = _ensemble(realisations(0.0))
    same = rmse_change(base, base, rec)
    assert same["grade"]["change"] == 0.0 and not same["grade"]["worse"]
    worse = rmse_change(base, _ensemble(realisations(0.2)), rec)
    assert worse["grade"]["worse"] and worse["grade"]["change"] > 0.1
    close = rmse_change(base, _ensemble(realisations(0.0)), rec)  # another draw of the same model
    assert not close["grade"]["worse"] and not close["dilution"]["worse"]


def test_the_summary_never_says_explains_it_best_when_a_held_out_rmse_rose():
    from caveflow.core.diagnosis.diagnose import Candidate, _narrative

    loc = {"mismatches": [{"metric": "dilution_residual", "drawpoints": ["A"], "value": 12.0,
                           "shift_from": 10, "shift_to": 90}]}
    sel = Candidate("fines_migration", {}, {"rules.fines_migration.percolation": 0.4}, (), 100.0, 1, 42.0,
                    drawpoints="all")

    def fit(grade_after):
        return {"holdout": {"before": 0.30, "after": grade_after},
                "dilution_rmse": {"holdout": {"before": 20.0, "after": 18.0}}}

    assert "explains it best" in _narrative("fines_migration", loc, sel, fit(0.25), None, [])
    rose = _narrative("fines_migration", loc, sel, fit(0.31), None, [])
    assert "explains it best" not in rose and "not better" in rose
    tried = {"tried": [{"mechanism": "brow_wear", "evidence": 3.0, "why_rejected": "evidence 3.0 is not above 10"}]}
    text = _narrative("unexplained", loc, None, fit(0.3), None, [], tried)
    assert "verdict unexplained" in text and "brow wear" in text and "explains it best" not in text


def test_a_mismatch_that_ends_is_not_called_noise_when_a_candidate_explained_it():
    from caveflow.core.diagnosis.diagnose import Candidate, _narrative

    loc = {"mismatches": [{"metric": "dilution_residual", "drawpoints": ["A"], "value": 12.0,
                           "shift_from": 10, "shift_to": 90}]}
    fit = {"holdout": {"before": 0.3, "after": 0.3}, "dilution_rmse": {"holdout": {"before": 20.0, "after": 20.0}}}
    lateral = Candidate("lateral_dilution", {"side": "east"}, {"rules.lateral_dilution.reach_m": 3.0}, (), 100.0, 2,
                        649.3)
    text = _narrative("none", loc, None, fit, None, [], None, lateral, 120)
    assert "verdict none" in text and "lateral dilution explains the calibration shifts (evidence 649.3)" in text
    assert "from shift 120" in text and "better than noise" not in text
    by_drawpoint = _narrative("none", loc, None, fit, None, [], None, lateral, None)
    assert "each drawpoint's last shifts" in by_drawpoint and "shift None" not in by_drawpoint
    assert "better than noise" in _narrative("none", loc, None, fit, None, [])


def test_an_unexplained_mismatch_must_persist_from_the_calibration_to_the_held_out_shifts():
    from caveflow.core.diagnosis.diagnose import _persisting

    def bins(z_at_a):
        rows = [{"metric": "dilution", "drawpoint": dp, "bin": b, "z": (z_at_a if dp == "A" else 0.0) + 0.1 * (b - 2)}
                for dp in ("A", "B") for b in range(5)]
        return pd.DataFrame(rows)

    m = [{"metric": "dilution_residual", "drawpoints": ["A"], "value": 8.0, "shift_from": 0, "shift_to": 9}]
    kept = _persisting(m, bins(2.0), bins(1.8))
    assert len(kept) == 1 and kept[0]["z_calibration"] == pytest.approx(2.0 * np.sqrt(5), abs=0.01)
    assert _persisting(m, bins(2.0), bins(0.2)) == []   # gone on the held-out shifts: noise
    assert _persisting(m, bins(2.0), bins(-1.8)) == []  # the other way round there
    everywhere = [{**m[0], "drawpoints": "all"}]
    assert _persisting(everywhere, bins(3.0), bins(3.0))  # 15 / sqrt(10) = 4.7 over both drawpoints
