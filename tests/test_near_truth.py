"""The near-truth study (core/diagnosis/near_truth.py): how precise a fit must be to meet the bar."""

import math

import numpy as np
import pytest

from caveflow.core.analysis.executor import SerialExecutor
from caveflow.core.diagnosis.near_truth import (
    near_truth,
    paired_difference,
    scaled_variants,
    summarise,
)
from caveflow.core.diagnosis.proving import SMALL_SECTOR
from caveflow.core.diagnosis.synth import Concealment


def test_variants_move_one_numeric_setting_at_a_time():
    """Each numeric setting is scaled by each factor, the others and the location kept;
    integers are rounded, flags and lists are not settings to scale, and a factor that
    leaves a value as it is makes no variant."""
    conc = Concealment("brow_wear", {"rate_m_per_kt": 2.0, "max_width_m": 8.0, "rings": 3, "on": True,
                                     "scope": ["P00", "P10"]}, ["P00", "P10"])
    v = scaled_variants(conc, (0.9, 1.1))
    assert sorted(v) == ["max_width_m x0.9", "max_width_m x1.1", "rate_m_per_kt x0.9", "rate_m_per_kt x1.1"]
    assert v["rate_m_per_kt x1.1"].settings == {**conc.settings, "rate_m_per_kt": 2.2}
    assert v["max_width_m x0.9"].settings["max_width_m"] == pytest.approx(7.2)
    assert all(x.drawpoints == conc.drawpoints and x.mechanism == "brow_wear" for x in v.values())
    ints = scaled_variants(conc, (0.5,))
    assert ints["rings x0.5"].settings["rings"] == 2 and isinstance(ints["rings x0.5"].settings["rings"], int)
    assert conc.settings["rate_m_per_kt"] == 2.0  # the truth is not changed


class _MeanDeviance:
    """A stand-in for `residuals.Deviance`: the mean over the (picked) realisations."""

    def score(self, values, pick=None):
        real = values[0] if pick is None else values[0][pick]
        return {"grade": float(real.mean())}


def test_the_calibration_difference_is_paired_over_realisations():
    """Two ensembles whose realisations differ by a constant (the same seeds, a shifted
    model) differ by that constant with no spread: the bootstrap picks the same realisations
    of both. Unpaired noise of the same size has a spread near its standard error."""
    rng = np.random.default_rng(3)
    a = [rng.normal(100.0, 20.0, (16, 1))]
    diff, se = paired_difference(_MeanDeviance(), [a[0] + 5.0], a, resamples=300)
    assert diff == pytest.approx(5.0) and se == pytest.approx(0.0, abs=1e-9)
    b = [rng.normal(100.0, 20.0, (16, 1))]
    _, se = paired_difference(_MeanDeviance(), b, a, resamples=300)
    assert 0.5 * 20 * math.sqrt(2 / 16) < se < 1.5 * 20 * math.sqrt(2 / 16)


def test_a_near_truth_study_runs_on_a_small_blind_trial(tmp_path):
    """On the CI's small sector with brow wear concealed: every variant has its calibration
    difference, its spread and its held-out gap, and meets the bar exactly where every gap
    measured is half closed; the summary counts them."""
    study = near_truth("brow_wear", 1, tmp_path, SerialExecutor(), (0.5,), realisations=2, case_kw=SMALL_SECTOR)
    assert sorted(study["variants"]) == ["max_width_m x0.5", "rate_m_per_kt x0.5"]
    for v in study["variants"].values():
        assert math.isfinite(v["calibration_minus_true"]) and v["se"] >= 0
        assert v["told_apart"] == (abs(v["calibration_minus_true"]) > 2 * v["se"])
        gaps = [g for g in v["gap"].values() if g is not None]
        assert v["meets_bar"] == (all(g >= 0.5 for g in gaps) if gaps else None)
    s = summarise([study])
    assert s["trials"] == 1 and s["variants_judged"] <= 2 and s["not_told_apart_miss_bar"] <= s["not_told_apart"]
