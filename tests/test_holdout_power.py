"""Could the held-out shifts test a candidate? (diagnosis step 5): the check's power from the
candidate's own realisations (`Deviance.held_out_power`), and what the summary and warnings
say of it."""

from __future__ import annotations

import numpy as np
import pandas as pd

from caveflow.core.analysis.ensemble import Ensemble
from caveflow.core.analysis.executor import RunTask, TaskResult
from caveflow.core.analysis.residuals import Deviance, bin_residuals
from caveflow.core.diagnosis.diagnose import (
    HOLDOUT_MIN,
    POWER_MIN,
    Candidate,
    _narrative,
    _power_text,
)

SHIFTS, DRAWPOINTS, K = 60, ["A", "B", "C"], 12


def _rows() -> pd.DataFrame:
    shift = np.repeat(np.arange(SHIFTS), len(DRAWPOINTS))
    return pd.DataFrame({"shift": shift, "drawpoint": DRAWPOINTS * SHIFTS,
                         "pct_column": np.tile(np.linspace(0, 99, SHIFTS), (len(DRAWPOINTS), 1)).T.ravel(),
                         "tonnes": 100.0})


def _ensemble(rng, grade_shift, at=("A",)) -> Ensemble:
    """K realisations: grade 1 with the walk's noise, `grade_shift` added at drawpoints `at`."""
    rows = _rows()
    lift = np.where(rows["drawpoint"].isin(at), grade_shift, 0.0)
    draws = [rows.assign(grade=1.0 + lift + rng.normal(0, 0.1, len(rows)),
                         dilution_pct=np.clip(10 + rng.normal(0, 3, len(rows)), 0, 100)) for _ in range(K)]
    return Ensemble("case", (), [TaskResult(RunTask("case", i, (), None), d, pd.DataFrame())
                                 for i, d in enumerate(draws)])


def _deviance(base: Ensemble, recorded: pd.DataFrame) -> Deviance:
    scale, ref = bin_residuals(base, recorded)
    return Deviance(recorded, ref, scale)


def test_power_is_high_where_the_held_out_rows_separate_the_models_and_low_where_they_do_not():
    rng = np.random.default_rng(3)
    base = _ensemble(rng, 0.0)
    rec = _rows().assign(grade=1.0 + rng.normal(0, 0.1, SHIFTS * len(DRAWPOINTS)), dilution_pct=10.0)
    dev = _deviance(base, rec)
    # a model that lifts drawpoint A's grade by 0.15 (1.5 of the walk's noise a shift): on 60
    # shifts of A, binned, any recordings it made would show it
    assert dev.held_out_power(base, _ensemble(rng, 0.15), HOLDOUT_MIN) == 1.0
    # another draw of the baseline's own law, as a model: nothing on these rows tells them
    # apart, whatever the mine recorded
    assert dev.held_out_power(base, _ensemble(rng, 0.0), HOLDOUT_MIN) < POWER_MIN
    # the baseline as its own model: every stand-in recording is scored alike by both
    assert dev.held_out_power(base, base, HOLDOUT_MIN) == 0.0
    # the same lift at a drawpoint these rows do not hold is as untestable
    held = rec[rec["drawpoint"] != "A"]
    assert _deviance(base, held).held_out_power(base, _ensemble(rng, 0.15), HOLDOUT_MIN) < POWER_MIN


def test_power_does_not_read_the_recorded_values():
    """Power is what the rows could show if the model were right, not what they showed."""
    rng = np.random.default_rng(4)
    base, model = _ensemble(rng, 0.0), _ensemble(rng, 0.15)
    rec = _rows().assign(grade=1.0 + rng.normal(0, 0.1, SHIFTS * len(DRAWPOINTS)), dilution_pct=10.0)
    scale, ref = bin_residuals(base, rec)
    # on the same bins and scale, recordings of any values give the same power
    powers = [Deviance(r, ref, scale).held_out_power(base, model, HOLDOUT_MIN) for r in (rec, rec.assign(grade=5.0))]
    assert powers[0] == powers[1]


def _spent(power) -> Candidate:
    c = Candidate("lateral_dilution", {"side": "east"}, {"rules.lateral_dilution.reach_m": 4.0}, (), 100.0, 2,
                  evidence=120.0, drawpoints=["A"])
    c.holdout_power = power
    return c


def test_the_summary_of_a_mismatch_that_did_not_persist_says_whether_the_held_out_shifts_could_test_it():
    loc = {"mismatches": [{"metric": "dilution_residual", "drawpoints": ["A"], "value": 12.0,
                           "shift_from": 10, "shift_to": 90}]}
    fit = {"holdout": {"before": 0.30, "after": 0.30}, "dilution_rmse": {"holdout": {"before": 20.0, "after": 20.0}}}

    def summary(power):
        return _narrative("none", loc, None, fit, None, [], spent=_spent(power), first_held=70)

    assert "hold too little of its effect to test it (held-out power 0.08" in summary(1 / 12)
    could = summary(0.92)
    assert "could test it (held-out power 0.92" in could and "do not bear it out" in could
    assert "too little" not in could
    # a candidate the check never replayed (no power): the reading stays open
    assert "give it nothing to confirm" in summary(None)
    # and a rejected leader's warning says the same
    assert "could test it" in _power_text(_spent(0.5)) and "too little" in _power_text(_spent(0.49))
    assert _power_text(_spent(None)) == ""
