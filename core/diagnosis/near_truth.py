"""How precise must a fit be? The truth's parameters moved a little, judged as a fit is.

The bar for a blind trial (`proving.run_trial`) is that the fitted model closes half
the gap between the baseline's held-out error and the true model's own. This module asks
what that demands of a fit that is nearly right: in a blind trial's case, each numeric
parameter of the concealed mechanism is scaled by a few factors (the others, and the
location, exactly the truth's), and every such near-truth model is

* judged on the held-out shifts as the trial judges a fit (`proving.held_out_errors`, the
  baseline, the near-truth and the true model replayed on the judge's fresh realisations);
* compared with the truth on the calibration shifts, the only shifts a fit may see: its
  calibration deviance (chi-square of the calibration bins on the baseline's scale, as the
  diagnosis's fit minimises) minus the truth's, on realisations from the case seed (the
  fit's own seeds), with the difference's standard error from a paired bootstrap of the
  realisations (Efron & Tibshirani 1993).

A near-truth model whose calibration deviance is within twice that error of the truth's
cannot be told from the truth by the calibration shifts on that many realisations (the fit
uses fewer); if it still misses the bar, no fit on these recordings can be relied on to
meet it. `benchmarks/near_truth.py` runs the study and prints its figures.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ..analysis.calibrate import split_recorded
from ..analysis.compare import measured_scales
from ..analysis.ensemble import run_ensembles
from ..analysis.executor import Executor
from ..analysis.residuals import Deviance, bin_residuals
from .diagnose import HOLDOUT_MIN
from .proving import (
    BAR,
    BAR_METRICS,
    BOOTSTRAP,
    EVAL_REALISATIONS,
    EVAL_SEED_OFFSET,
    FIT_FRACTION,
    _gap,
    blind_case,
    held_out_errors,
)
from .synth import Concealment

TELL_APART = 2.0  # calibration deviances further apart than this many standard errors differ


def scaled_variants(conc: Concealment, factors: tuple[float, ...]) -> dict[str, Concealment]:
    """The concealment with one numeric setting at a time multiplied by each factor (integers
    rounded; a variant equal to the truth is left out), named "setting xF"."""
    out = {}
    for key, value in conc.settings.items():
        if isinstance(value, bool) or not isinstance(value, int | float):
            continue
        for f in factors:
            moved = round(value * f) if isinstance(value, int) else round(value * f, 6)
            if moved != value:
                out[f"{key} x{f:g}"] = replace(conc, settings={**conc.settings, key: moved})
    return out


def paired_difference(dev: Deviance, values_a: list[np.ndarray], values_b: list[np.ndarray], *,
                      resamples: int = BOOTSTRAP, seed: int = 0) -> tuple[float, float]:
    """Deviance of ensemble a minus that of b (`Deviance.values` of each, the same realisation
    seeds), and the difference's standard error over `resamples` bootstrap resamples of the
    realisations, drawn alike for both so that their common random numbers stay paired."""
    k = values_a[0].shape[0]
    diff = sum(dev.score(values_a).values()) - sum(dev.score(values_b).values())
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(resamples):
        pick = rng.integers(0, k, k)
        draws.append(sum(dev.score(values_a, pick).values()) - sum(dev.score(values_b, pick).values()))
    return float(diff), float(np.std(draws))


def near_truth(mechanism: str, seed: int, folder: Path, executor: Executor, factors: tuple[float, ...], *,
               realisations: int = EVAL_REALISATIONS, case_kw: dict[str, Any] | None = None) -> dict[str, Any]:
    """The study of the module docstring on blind trial `seed` of `mechanism`: per variant
    its calibration deviance minus the truth's (`calibration_minus_true`, with `se` and
    `told_apart`), its held-out gap closed per metric (`gap`, None where the truth opens no
    gap, with its bootstrap spread `gap_se`) and whether it meets the bar (`meets_bar`, None
    where no metric has a gap)."""
    case, conc = blind_case(mechanism, seed, folder, case_kw)
    rec = case.recorded
    split = split_recorded(rec, FIT_FRACTION)
    rec_cal = split.calibration(rec)
    scales = measured_scales(rec_cal)
    variants = scaled_variants(conc, factors)
    confs = [(), tuple(conc.overrides())] + [tuple(v.overrides()) for v in variants.values()]
    case_seed = int(case.config["seed"])
    judged = run_ensembles(str(case.path), case_seed + EVAL_SEED_OFFSET, realisations, confs, executor)
    fitted_on = run_ensembles(str(case.path), case_seed, realisations, confs, executor)
    base_cal, ref_cal = bin_residuals(fitted_on[0], rec_cal)
    cal = Deviance(rec_cal, ref_cal, base_cal)
    cal_values = [cal.values(e) for e in fitted_on]
    rows = {}
    for i, name in enumerate(variants, start=2):
        diff, se = paired_difference(cal, cal_values[i], cal_values[1])
        h = held_out_errors({"baseline": judged[0], "fitted": judged[i], "true": judged[1]}, rec, split, scales)
        dev = h["deviance"]
        gap = {m: _gap(dev["baseline"][m], dev["fitted"][m], dev["true"][m], HOLDOUT_MIN) for m in BAR_METRICS}
        measured = [g for g in gap.values() if g is not None]
        rows[name] = {"settings": variants[name].settings, "calibration_minus_true": round(diff, 2), "se": round(se, 2),
                      "told_apart": bool(abs(diff) > TELL_APART * se), "gap": gap,
                      "gap_se": {m: h["gap_se"][m] for m in BAR_METRICS},
                      "meets_bar": (all(g >= BAR for g in measured) if measured else None)}
    true_cal, true_se = paired_difference(cal, cal_values[0], cal_values[1])
    return {"mechanism": mechanism, "seed": seed, "true_settings": conc.settings, "realisations": realisations,
            "baseline_minus_true_calibration": round(true_cal, 2), "baseline_minus_true_se": round(true_se, 2),
            "variants": rows}


def summarise(studies: list[dict[str, Any]]) -> dict[str, Any]:
    """Over the variants of trials with a held-out gap: how many meet the bar, and of those the
    calibration shifts cannot tell from the truth, how many miss it."""
    judged = [v for s in studies for v in s["variants"].values() if v["meets_bar"] is not None]
    alike = [v for v in judged if not v["told_apart"]]
    return {"variants_judged": len(judged), "meet_bar": sum(v["meets_bar"] for v in judged),
            "not_told_apart": len(alike), "not_told_apart_miss_bar": sum(not v["meets_bar"] for v in alike),
            "trials": len(studies), "trials_with_gap": sum(any(v["meets_bar"] is not None
                                                               for v in s["variants"].values()) for s in studies)}
