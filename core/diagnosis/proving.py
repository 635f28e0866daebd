"""Blind trials of the diagnosis on concealed recordings: the confusion test's engine.

A trial (`run_trial`): a caving sector is generated (`layouts.caving_case`, its own seed),
one mechanism (or none) is concealed with random parameters and location
(`synth.random_concealment`), recordings are synthesised and sampled with noise, and
`diagnose` runs on them blind. Then, knowing the truth, the trial is scored:

* the verdict against the concealed mechanism;
* the located drawpoints against those the mechanism acts on (overlap: do they share any,
  and the fraction of the located ones that are true);
* the fitted parameters beside the true ones;
* how detectable the concealment was: the evidence the true model itself has over the
  baseline (`true_evidence`, the same BIC rule, its parameters counted); below the
  threshold, a `none` is the right answer for these recordings;
* on the held-out shifts, the fraction of the gap closed: (baseline error - fitted error) /
  (baseline error - true model's error), where the true model is the case with the
  concealment switched on (its error is the noise floor). The three models are replayed
  for this on `EVAL_REALISATIONS` realisations each, with common seeds the diagnosis never
  used (on the diagnosis's own 4, a weak effect's gap is Monte Carlo noise, and seeds the
  fit saw would favour the fit), and the gap's bootstrap spread over those realisations is
  reported beside it (`held_out_errors`). The error is measured two ways: the shift-level
  RMSE of grade and of dilution, and the binned deviance (the diagnosis's held-out check,
  on the baseline's scale) of grade, of dilution and of all metrics. The shift-level RMSE
  is dominated by each drawpoint's shift-to-shift noise: for a local effect the true model's own RMSE is often no lower than
  the baseline's, and its gap is then undefined; a deviance gap is measured only where the
  true model lowers that deviance by more than `HOLDOUT_MIN`.

`confusion` tallies trials into a matrix (rows: concealed, columns: verdict).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..analysis.calibrate import Split
from ..analysis.compare import measured_scales
from ..analysis.ensemble import Ensemble, run_ensembles
from ..analysis.executor import Executor
from ..analysis.residuals import Deviance, bin_residuals
from ..inputs.case import load_case
from ..inputs.layouts import caving_case
from ..plugin.registry import load_registry
from .diagnose import EVIDENCE_MIN, FIT_TOP, HOLDOUT_MIN, RESELECT, _bic, diagnose
from .diagnose import _errors as errors
from .synth import concealable, random_concealment, synthesize

UNEXPLAINED = "unexplained"  # a located mismatch no candidate explains: wrong for every class here


def trial_classes(registry=None) -> tuple[str, ...]:
    """The classes of the blind trials: every rule set `synth` can conceal, then `none`."""
    return (*concealable(registry), "none")
FIT_FRACTION = 0.7  # the diagnosis's default split
# the held-out errors are measured on this many realisations of each model, with seeds the
# diagnosis never used: on its own few, a weak effect's measured gap is Monte Carlo noise
# (two rates 3 % apart can differ by a factor of two there)
EVAL_REALISATIONS = 16
EVAL_SEED_OFFSET = 1  # realisation seeds step by a large odd number: case seed + 1 starts a disjoint set
BOOTSTRAP = 200       # resamples of the realisations for the measured gap's spread
# the bar a trial is held to: the fitted model closes this share of the held-out gap, for each metric
BAR = 0.5
BAR_METRICS = ("grade", "dilution")
# the CI-sized sector of the quick blind trials (`layouts.caving_case` keywords)
SMALL_SECTOR = {"nx_dp": 3, "ny_dp": 3, "contact_m": 14, "column_m": 22}


@dataclass
class Trial:
    concealed: str
    verdict: str
    true_drawpoints: list[str]
    located: list[str]
    explained: list[str] | str
    true_settings: dict[str, Any]
    fitted: dict[str, Any]
    gap_closed_grade: float | None
    gap_closed_dilution: float | None
    # the same on the held-out bins' deviance (the diagnosis's held-out check), where a local
    # effect is not drowned by every drawpoint's shift-level noise
    gap_closed_deviance: float | None
    gap_closed_deviance_by_metric: dict[str, float | None]   # grade, dilution, tonnes
    # the bootstrap spread of each metric's gap closed (`held_out_errors`)
    gap_closed_se: dict[str, float | None]
    holdout_deviance: dict[str, dict[str, float]]             # per metric: baseline, fitted, true
    holdout: dict[str, dict[str, float | None]]
    evidence: dict[str, float]
    true_evidence: float      # what the true model itself gains over the baseline (BIC rule)
    wall_s: float
    seed: int
    # why a verdict fell as it did: the diagnosis's warnings (rejected on the held-out shifts,
    # beaten by a refit) and every candidate's options, evidence and held-out misfit
    warnings: list[str] = field(default_factory=list)
    candidates: list[dict[str, Any]] = field(default_factory=list)
    holdout_misfit_baseline: float | None = None
    # the rule set that concealed it, when it is a form of `concealed` other than that
    # mechanism's own rule (`RuleSet.mechanism`)
    concealed_rule: str | None = None
    eval_realisations: int = EVAL_REALISATIONS  # realisations a model's held-out errors were measured on
    # where the truth's base parameters are off the case's: the concealed effect alone, on the
    # case's base parameters (as a mechanism candidate is fitted), its `evidence` and its
    # `holdout_gain` (the baseline's held-out deviance less its own)
    true_law_alone: dict[str, float] | None = None

    @property
    def detectable(self) -> bool:
        """Would the true model itself pass the evidence threshold? If not, a miss says the
        effect is below what these recordings can show, not that the diagnosis failed."""
        return self.concealed == "none" or self.true_evidence > EVIDENCE_MIN

    @property
    def correct(self) -> bool:
        return self.concealed == self.verdict

    def overlap(self) -> bool | None:
        """Do the located drawpoints (or, if none were located, the explained ones) include a
        true one? None for `none`."""
        if self.concealed == "none":
            return None
        found = self.located or ([] if self.explained == "all" else list(self.explained))
        if self.explained == "all" and not found:
            return True
        return bool(set(found) & set(self.true_drawpoints))


def held_out_errors(models: dict[str, Ensemble], recorded: pd.DataFrame, split: Split,
                    scales: dict[str, float], *, resamples: int = BOOTSTRAP, seed: int = 0) -> dict[str, Any]:
    """The held-out errors of `models` (baseline, fitted, true; ensembles with the same seeds)
    on the rows of `recorded` that `split` holds out:
    per model the shift-level RMSE (`rmse`) and the binned deviance per metric (`deviance`,
    on the baseline's bins and scale, as the diagnosis's held-out check), and, per metric,
    the spread of the gap closed (`gap_se`: half the 16-84 % range over `resamples`
    bootstrap resamples of the realisations, drawn alike for the three models, so that their
    common random numbers stay paired; Efron & Tibshirani 1993). None where the gap is not
    measured (`_gap`)."""
    rec_held = split.held_out(recorded)
    base = models["baseline"]
    base_held, ref_held = bin_residuals(base, rec_held, scale=bin_residuals(base, recorded)[0])
    held_dev = Deviance(rec_held, ref_held, base_held)
    values = {name: held_dev.values(e) for name, e in models.items()}
    deviance = {name: held_dev.score(v) for name, v in values.items()}
    rng = np.random.default_rng(seed)
    gaps: dict[str, list[float]] = {m: [] for m in deviance["baseline"]}
    for _ in range(resamples if base.k > 1 else 0):
        pick = rng.integers(0, base.k, base.k)
        d = {n: held_dev.score(v, pick) for n, v in values.items()}
        for m in gaps:
            g = _gap(d["baseline"][m], d["fitted"][m], d["true"][m])
            if g is not None:
                gaps[m].append(g)
    full = {m: _gap(deviance["baseline"][m], deviance["fitted"][m], deviance["true"][m], HOLDOUT_MIN) for m in gaps}
    spread = {m: (float(np.diff(np.percentile(v, [16, 84]))[0] / 2) if full[m] is not None and len(v) > 10 else None)
              for m, v in gaps.items()}
    return {"rmse": {n: errors(e, rec_held, scales) for n, e in models.items()},
            "deviance": deviance, "gap_se": spread}


def _gap(before: float | None, after: float | None, floor: float | None, min_gap: float = 1e-9) -> float | None:
    """(before - after) / (before - floor): the share of the gap closed; None where there is
    no gap, the true model being no better than the baseline by more than `min_gap`."""
    if None in (before, after, floor) or before - floor <= min_gap:
        return None
    return float((before - after) / (before - floor))


def blind_case(mechanism: str, seed: int, folder: Path, case_kw: dict[str, Any] | None = None):
    """The case and concealment of blind trial `seed` (module docstring), made in `folder`:
    the generated sector, `mechanism` concealed with random parameters and location, its
    recordings synthesised; returns (the case with its recordings, the concealment)."""
    case_dir = caving_case(folder / "case", seed=1000 + seed, **(case_kw or {}))
    conc = random_concealment(case_dir, mechanism, np.random.default_rng(seed))
    synthesize(case_dir, conc, case_dir / "recorded.csv", folder / "truth", noise_seed=seed)
    return load_case(case_dir, ['tables.recorded="recorded.csv"']), conc


def run_trial(mechanism: str, seed: int, folder: Path, executor: Executor, *, realisations: int = 4,
              max_evaluations: int = 12, case_kw: dict[str, Any] | None = None, fit_top: int = FIT_TOP,
              eval_realisations: int = EVAL_REALISATIONS, reselect: int = RESELECT, hold_out: str = "time") -> Trial:
    """One blind trial (module docstring), in `folder`. The held-out errors of the baseline,
    the fitted and the true model are measured on `eval_realisations` (2 or more)
    realisations of each, with seeds the diagnosis never used, on the rows the diagnosis held
    out (`hold_out`: `calibrate.split_recorded`)."""
    if eval_realisations < 2:
        raise ValueError(f"eval_realisations: {eval_realisations}; expected 2 or more (the gap's spread "
                         "is a bootstrap over them)")
    t0 = time.perf_counter()
    case, conc = blind_case(mechanism, seed, folder, case_kw)
    rec = case.recorded
    d = diagnose(case, rec, realisations=realisations, executor=executor, max_evaluations=max_evaluations,
                 fit_fraction=FIT_FRACTION, fit_top=fit_top, reselect=reselect, hold_out=hold_out)
    r = d.report
    split = d.split  # on shifts and drawpoints alone: the same rows of `rec` as of the diagnosis's
    rec_cal = split.calibration(rec)
    scales = measured_scales(rec_cal)
    seed_case = int(case.config["seed"])
    # the true model is the case as given with the concealment on (as synth made it), not
    # the diagnosis's baseline: a refit found there is the diagnosis's, not the truth
    (true_ens,) = run_ensembles(str(case.path), seed_case, realisations, [tuple(conc.overrides())], executor)
    # on the fit's own realisations (the first K of the diagnosis's baseline replays), as the
    # candidates' evidence is
    fit_base = Ensemble(d.baseline.case_path, d.baseline.overrides, d.baseline.results[:realisations])
    base_cal, ref_cal = bin_residuals(fit_base, rec_cal)
    k_true = len(conc.settings) if conc.mechanism != "none" else 0
    true_evidence = _bic(base_cal.chi2(), Deviance(rec_cal, ref_cal, base_cal)(true_ens), k_true,
                         len(base_cal.bins))
    # the held-out errors, on ensembles of their own (`held_out_errors`)
    fitted_overrides = d.selected.overrides if d.selected is not None else ()
    models = run_ensembles(str(case.path), seed_case + EVAL_SEED_OFFSET, eval_realisations,
                           [(), tuple(fitted_overrides), tuple(conc.overrides())], executor)
    held_err = held_out_errors(dict(zip(("baseline", "fitted", "true"), models, strict=True)), rec, split, scales)
    dev_of, dev_se = held_err["deviance"], held_err["gap_se"]
    true_dev = sum(dev_of["true"].values())
    deviance = {m: {k: round(v[m], 2) for k, v in dev_of.items()} for m in dev_of["baseline"]}
    rmse = held_err["rmse"]
    g = {"before": rmse["baseline"].get("grade_rmse"), "after": rmse["fitted"].get("grade_rmse")}
    dl = {"before": rmse["baseline"].get("dilution_rmse"), "after": rmse["fitted"].get("dilution_rmse")}
    floor = rmse["true"]
    sel = next((e for e in r["explanations"] if e["selected"]), None)
    named = mechanism if mechanism == "none" else load_registry().rule_sets[mechanism].mechanism_name()
    return Trial(
        concealed=named, concealed_rule=None if named == mechanism else mechanism, verdict=r["verdict"], true_drawpoints=list(conc.drawpoints),
        located=list(r["locate"]["flagged"]), explained=sel["drawpoints"] if sel else [],
        true_settings=conc.settings, fitted={**(sel["parameters"] if sel else {}), **(sel["options"] if sel else {})},
        gap_closed_grade=_gap(g["before"], g["after"], floor.get("grade_rmse")),
        gap_closed_dilution=_gap(dl["before"], dl["after"], floor.get("dilution_rmse")),
        # a deviance gap is only measured where the true model itself lowers the held-out
        # deviance by more than the diagnosis's held-out margin: below that the truth is
        # within the noise of the baseline there, and the ratio is noise over noise
        gap_closed_deviance=_gap(sum(dev_of["baseline"].values()), sum(dev_of["fitted"].values()), true_dev,
                                 HOLDOUT_MIN),
        gap_closed_deviance_by_metric={m: _gap(v["baseline"], v["fitted"], v["true"], HOLDOUT_MIN)
                                       for m, v in deviance.items()},
        gap_closed_se=dev_se,
        holdout_deviance=deviance,
        eval_realisations=eval_realisations,
        holdout={"grade_rmse": {"baseline": g["before"], "fitted": g["after"], "true": floor.get("grade_rmse")},
                 "dilution_rmse": {"baseline": dl["before"], "fitted": dl["after"], "true": floor.get("dilution_rmse")}},
        evidence={e["rule"]: e["evidence"] for e in r["explanations"]}, true_evidence=round(true_evidence, 2),
        wall_s=round(time.perf_counter() - t0, 1), seed=seed, warnings=list(r["warnings"]),
        candidates=candidate_rows(r), holdout_misfit_baseline=r["holdout_misfit_baseline"])


def confusion(trials: list[Trial], classes: tuple[str, ...] | None = None) -> pd.DataFrame:
    """Rows: the concealed mechanism (`classes`, by default `trial_classes()`); columns: the
    verdict (the classes and `unexplained`); counts."""
    classes = tuple(classes or trial_classes())
    df = pd.DataFrame({"concealed": [t.concealed for t in trials], "verdict": [t.verdict for t in trials]})
    m = pd.crosstab(df["concealed"], df["verdict"]).reindex(index=list(classes), columns=[*classes, UNEXPLAINED],
                                                             fill_value=0)
    return m.fillna(0).astype(int)


def markdown(matrix: pd.DataFrame) -> str:
    cols = list(matrix.columns)
    lines = ["| concealed \\ verdict | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, row in matrix.iterrows():
        lines.append(f"| {name} | " + " | ".join(f"**{v}**" if c == name else str(v) for c, v in row.items()) + " |")
    return "\n".join(lines)


def candidate_rows(report: dict[str, Any]) -> list[dict[str, Any]]:
    """What a trial keeps of each candidate of a diagnosis's report: why a verdict fell as it did."""
    keys = ("mechanism", "rule", "options", "parameters", "evidence", "misfit_holdout", "holdout_power", "rejected",
            "pruned")
    return [{k: e.get(k) for k in keys} for e in report["explanations"]]


def trial_record(t: Trial) -> dict[str, Any]:
    return {**asdict(t), "correct": t.correct, "overlap": t.overlap(), "detectable": t.detectable}
