"""The figures a planner reads may not get worse: grade and dilution RMSE of a candidate against
the baseline on the held-out shifts, with their Monte Carlo spread.

The diagnosis selects on the binned deviance (`residuals`), which weighs a drawpoint by how
sure the model is there. A planner reads the shift-level RMSE of grade and of dilution that
the summary shows. A candidate that lowers the deviance by fitting a few bins while the RMSE
of every drawpoint gets worse (a replay that draws a fraction of the schedule and predicts no
dilution where the mine read 76 %) is no explanation a planner can use. So a mechanism is
named only if neither RMSE is worse than the baseline's beyond its Monte Carlo spread.

The spread: both ensembles are replays with the same seeds (common random numbers), so the
change in RMSE is bootstrapped over the realisations, the same resample for both models
(paired; Efron & Tibshirani 1993), and a change counts as worse when it exceeds
`WORSE_SE` of its bootstrap standard errors.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from .ensemble import Ensemble

METRICS = {"grade": "grade", "dilution": "dilution_pct"}
RESAMPLES = 200
WORSE_SE = 2.0  # a rise in RMSE beyond this many bootstrap standard errors is a worse fit


def row_matrix(ensemble: Ensemble, recorded: pd.DataFrame, column: str) -> np.ndarray:
    """Each realisation's value of `column` at each row of `recorded`, (k, rows), NaN where
    it did not draw (the rows in `recorded`'s order)."""
    keys = recorded[["shift", "drawpoint"]].reset_index(drop=True).assign(_i=lambda d: np.arange(len(d)))
    out = np.full((ensemble.k, len(keys)), np.nan)
    for r, res in enumerate(ensemble.results):
        m = keys.merge(res.draw[["shift", "drawpoint", column]], on=["shift", "drawpoint"], how="inner")
        out[r, m["_i"].to_numpy()] = m[column].to_numpy(float)
    return out


def _rmse(measured: np.ndarray, real: np.ndarray) -> float:
    finite = np.isfinite(real)
    n = finite.sum(axis=0)
    ok = n > 0
    if not ok.any():
        return float("nan")
    mean = np.where(finite, real, 0.0).sum(axis=0)[ok] / n[ok]
    return float(np.sqrt(np.mean((measured[ok] - mean) ** 2)))


def rmse_change(baseline: Ensemble, candidate: Ensemble, recorded: pd.DataFrame, *,
                resamples: int = RESAMPLES, seed: int = 0) -> dict[str, dict[str, Any]]:
    """Per metric recorded (grade, dilution): the RMSE of the ensemble mean against `recorded`
    (the held-out rows) for the baseline and the candidate, the change, its paired bootstrap
    standard error (`se`), and `worse`: the change exceeds `WORSE_SE` standard errors.
    Both ensembles must have the same realisations' seeds."""
    if baseline.k != candidate.k:
        raise ValueError(f"rmse_change: {baseline.k} realisations against {candidate.k}: pair them")
    rng = np.random.default_rng(seed)
    picks = [rng.integers(0, baseline.k, baseline.k) for _ in range(resamples if baseline.k > 1 else 0)]
    out = {}
    for metric, col in METRICS.items():
        if col not in recorded:
            continue
        rec = recorded.dropna(subset=[col])
        if not len(rec):
            continue
        m = rec[col].to_numpy(float)
        b, c = row_matrix(baseline, rec, col), row_matrix(candidate, rec, col)
        before, after = _rmse(m, b), _rmse(m, c)
        diffs = np.array([_rmse(m, c[p]) - _rmse(m, b[p]) for p in picks])
        diffs = diffs[np.isfinite(diffs)]
        se = float(np.std(diffs, ddof=1)) if len(diffs) > 2 else 0.0
        change = after - before
        worse = bool(np.isfinite(change) and change > 0 and change > WORSE_SE * se) or \
            bool(np.isfinite(before) and not np.isfinite(after))  # a model that draws none of these rows
        out[metric] = {"before": round(before, 4), "after": round(after, 4), "change": round(change, 4),
                       "se": round(se, 4), "worse": worse}
    return out
