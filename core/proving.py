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
  concealment switched on, run as an ensemble with the same seeds (its error is the noise
  floor). The error is measured two ways: the shift-level RMSE of grade and of dilution, and
  the binned deviance (the diagnosis's held-out check, on the baseline's scale) of grade, of
  dilution and of all metrics. The shift-level RMSE is dominated by each drawpoint's
  shift-to-shift noise: for a local effect the true model's own RMSE is often no lower than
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

from .calibrate import split_shifts
from .case import load_case
from .compare import measured_scales
from .diagnose import EVIDENCE_MIN, FIT_TOP, HOLDOUT_MIN, _bic, diagnose
from .diagnose import _errors as errors
from .ensemble import run_ensembles
from .executor import Executor
from .layouts import caving_case
from .residuals import Deviance, bin_residuals
from .synth import MECHANISMS, random_concealment, synthesize

CLASSES = MECHANISMS + ("none",)
FIT_FRACTION = 0.7  # the diagnosis's default split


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


def _gap(before: float | None, after: float | None, floor: float | None, min_gap: float = 1e-9) -> float | None:
    """(before - after) / (before - floor): the share of the gap closed; None where there is
    no gap, the true model being no better than the baseline by more than `min_gap`."""
    if None in (before, after, floor) or before - floor <= min_gap:
        return None
    return float((before - after) / (before - floor))


def run_trial(mechanism: str, seed: int, folder: Path, executor: Executor, *, realisations: int = 4,
              max_evaluations: int = 12, case_kw: dict[str, Any] | None = None, fit_top: int = FIT_TOP) -> Trial:
    """One blind trial (module docstring), in `folder`."""
    t0 = time.perf_counter()
    case_dir = caving_case(folder / "case", seed=1000 + seed, **(case_kw or {}))
    conc = random_concealment(case_dir, mechanism, np.random.default_rng(seed))
    synthesize(case_dir, conc, case_dir / "recorded.csv", folder / "truth", noise_seed=seed)
    case = load_case(case_dir, ['tables.recorded="recorded.csv"'])
    rec = case.recorded
    d = diagnose(case, rec, realisations=realisations, executor=executor, max_evaluations=max_evaluations,
                 fit_fraction=FIT_FRACTION, fit_top=fit_top)
    r = d.report
    # the true model's own held-out error: the noise floor
    fit_shifts, held = split_shifts(rec, FIT_FRACTION)
    scales = measured_scales(rec[rec["shift"].isin(fit_shifts)])
    seed_case = int(case.config["seed"])
    # the true model is the case as given with the concealment on (as synth made it), not
    # the diagnosis's baseline: a refit found there is the diagnosis's, not the truth
    (true_ens,) = run_ensembles(str(case.path), seed_case, realisations, [tuple(conc.overrides())], executor)
    floor = errors(true_ens, rec, held, scales)
    rec_cal = rec[rec["shift"].isin(fit_shifts)]
    base_cal, ref_cal = bin_residuals(d.baseline, rec_cal)
    k_true = len(conc.settings) if conc.mechanism != "none" else 0
    true_evidence = _bic(base_cal.chi2(), Deviance(rec_cal, ref_cal, base_cal)(true_ens), k_true,
                         len(base_cal.bins))
    # the true model's held-out deviance on the diagnosis's bins and scale (`diagnose`'s chi2_held)
    dev = r["fit"]["deviance"]["holdout"]
    rec_held = rec[rec["shift"].isin(held)]
    base_held, ref_held = bin_residuals(d.baseline, rec_held, scale=bin_residuals(d.baseline, rec)[0])
    held_dev = Deviance(rec_held, ref_held, base_held)
    # per metric: grade and dilution each (the "for grade and for dilution"); their
    # sum is the whole held-out deviance
    dev_of = {"baseline": held_dev.by_metric(d.baseline), "fitted": held_dev.by_metric(d.selected or d.baseline),
              "true": held_dev.by_metric(true_ens)}
    true_dev = sum(dev_of["true"].values())
    deviance = {m: {k: round(v[m], 2) for k, v in dev_of.items()} for m in dev_of["baseline"]}
    g, dl = r["fit"]["holdout"], r["fit"]["dilution_rmse"]["holdout"]
    sel = next((e for e in r["explanations"] if e["selected"]), None)
    return Trial(
        concealed=mechanism, verdict=r["verdict"], true_drawpoints=list(conc.drawpoints),
        located=list(r["locate"]["flagged"]), explained=sel["drawpoints"] if sel else [],
        true_settings=conc.settings, fitted={**(sel["parameters"] if sel else {}), **(sel["options"] if sel else {})},
        gap_closed_grade=_gap(g["before"], g["after"], floor.get("grade_rmse")),
        gap_closed_dilution=_gap(dl["before"], dl["after"], floor.get("dilution_rmse")),
        # a deviance gap is only measured where the true model itself lowers the held-out
        # deviance by more than the diagnosis's held-out margin: below that the truth is
        # within the noise of the baseline there, and the ratio is noise over noise
        gap_closed_deviance=_gap(dev["before"], dev["after"], true_dev, HOLDOUT_MIN),
        gap_closed_deviance_by_metric={m: _gap(v["baseline"], v["fitted"], v["true"], HOLDOUT_MIN)
                                       for m, v in deviance.items()},
        holdout_deviance=deviance,
        holdout={"grade_rmse": {"baseline": g["before"], "fitted": g["after"], "true": floor.get("grade_rmse")},
                 "dilution_rmse": {"baseline": dl["before"], "fitted": dl["after"], "true": floor.get("dilution_rmse")}},
        evidence={e["mechanism"]: e["evidence"] for e in r["explanations"]}, true_evidence=round(true_evidence, 2),
        wall_s=round(time.perf_counter() - t0, 1), seed=seed, warnings=list(r["warnings"]),
        candidates=[{k: e[k] for k in ("mechanism", "options", "parameters", "evidence", "misfit_holdout")}
                    for e in r["explanations"]],
        holdout_misfit_baseline=r["holdout_misfit_baseline"])


def confusion(trials: list[Trial]) -> pd.DataFrame:
    """Rows: the concealed mechanism; columns: the verdict; counts."""
    df = pd.DataFrame({"concealed": [t.concealed for t in trials], "verdict": [t.verdict for t in trials]})
    m = pd.crosstab(df["concealed"], df["verdict"]).reindex(index=list(CLASSES), columns=list(CLASSES), fill_value=0)
    return m.fillna(0).astype(int)


def markdown(matrix: pd.DataFrame) -> str:
    cols = list(matrix.columns)
    lines = ["| concealed \\ verdict | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, row in matrix.iterrows():
        lines.append(f"| {name} | " + " | ".join(f"**{v}**" if c == name else str(v) for c, v in row.items()) + " |")
    return "\n".join(lines)


def trial_record(t: Trial) -> dict[str, Any]:
    return {**asdict(t), "correct": t.correct, "overlap": t.overlap(), "detectable": t.detectable}
