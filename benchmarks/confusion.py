"""The diagnosis's confusion matrix: blind trials on recordings with a concealed mechanism.

For each class (brow_wear, fines_migration, cave_direction, lateral_dilution, none) and each
trial, a caving sector is generated with its own seed, the mechanism concealed with random
parameters and location, recordings synthesised with sampling noise, and `caveflow
diagnose` run blind (core/diagnosis/proving.py). Prints one JSON object: the matrix, its diagonal
share, the rate of `none` on pure noise, the located-drawpoint overlap, the held-out gap
closed (grade and dilution RMSE, and the binned deviance of grade and of dilution, measured
on 16 realisations of the baseline, fitted and true models that the diagnosis never saw) per
class, how many correct trials closed half the held-out deviance gap for both and which fell
short of it by more than the gap's bootstrap spread, and every trial;
`--markdown` also prints the matrix as the README shows it.

Usage: python benchmarks/confusion.py [--trials 5] [--workers 2] [--quick] [--classes a,b]
       [--first-seed N | --seeds 4,12,35] [--realisations K] [--markdown] [--records trials.jsonl]
`--quick` is the CI-sized version: one trial per class on a smaller sector, 3 realisations.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from caveflow.core.analysis.executor import LocalExecutor
from caveflow.core.cli import interrupt_on_sigterm
from caveflow.core.diagnosis.proving import (
    BAR,
    BAR_METRICS,
    SMALL_SECTOR,
    confusion,
    markdown,
    run_trial,
    trial_record,
)

# the built-in mechanisms' classes, in the order of the tables in docs/
CLASSES = ("brow_wear", "fines_migration", "cave_direction", "lateral_dilution", "none")

QUICK = {"realisations": 3, "max_evaluations": 6, "case_kw": SMALL_SECTOR}
FULL = {"realisations": 4, "max_evaluations": 12, "case_kw": {}}


def summarise(trials) -> dict:
    m = confusion(trials, CLASSES)
    out = {"matrix": {r: {c: int(v) for c, v in row.items()} for r, row in m.iterrows()},
           "diagonal_share": float(np.trace(m.to_numpy()) / max(1, m.to_numpy().sum())),
           "trials": len(trials)}
    per = {}
    for cls in CLASSES:
        ts = [t for t in trials if t.concealed == cls]
        if not ts:
            continue
        g = [t.gap_closed_grade for t in ts if t.correct and t.gap_closed_grade is not None]
        d = [t.gap_closed_dilution for t in ts if t.correct and t.gap_closed_dilution is not None]
        dv = [t.gap_closed_deviance for t in ts if t.correct and t.gap_closed_deviance is not None]
        ov = [t.overlap() for t in ts if t.correct and t.overlap() is not None]
        by = {m: [v for t in ts if t.correct if (v := t.gap_closed_deviance_by_metric.get(m)) is not None]
              for m in BAR_METRICS}
        # the bar, trial by trial: half the held-out gap closed for grade and for dilution
        # (a metric whose gap the true model itself does not open, `proving._gap`, is not counted)
        measurable = [t for t in ts if t.correct and any(t.gap_closed_deviance_by_metric.get(m) is not None
                                                          for m in BAR_METRICS)]
        half = [t for t in measurable if all(t.gap_closed_deviance_by_metric.get(m) is None
                                             or t.gap_closed_deviance_by_metric[m] >= BAR for m in BAR_METRICS)]
        # the misses that are clear of the bar: below half by more than the gap's own
        # bootstrap spread (`proving.held_out_errors`) in grade or in dilution
        clear_miss = [t for t in measurable if t not in half and any(
            (g := t.gap_closed_deviance_by_metric.get(m)) is not None
            and g + (t.gap_closed_se.get(m) or 0.0) < BAR for m in BAR_METRICS)]
        per[cls] = {"correct": sum(t.correct for t in ts), "of": len(ts),
                    "located_overlap": f"{sum(ov)} of {len(ov)}" if ov else None,
                    "median_gap_closed_grade": float(np.median(g)) if g else None,
                    "median_gap_closed_dilution": float(np.median(d)) if d else None,
                    "median_gap_closed_deviance": float(np.median(dv)) if dv else None,
                    **{f"gap_closed_deviance_{m}": {"median": float(np.median(v)), "min": float(np.min(v))}
                       for m, v in by.items() if v},
                    "half_gap_closed_grade_and_dilution": f"{len(half)} of {len(measurable)}",
                    "below_half_by_more_than_its_spread": [t.seed for t in clear_miss],
                    "median_wall_s": float(np.median([t.wall_s for t in ts])),
                    "detectable": sum(t.detectable for t in ts),
                    "median_true_evidence": float(np.median([t.true_evidence for t in ts]))}
    out["per_class"] = per
    det = [t for t in trials if t.detectable]
    if det:
        md = confusion(det, CLASSES)
        out["detectable_trials"] = len(det)
        out["detectable_matrix"] = {r: {c: int(v) for c, v in row.items()} for r, row in md.iterrows()}
        out["detectable_diagonal_share"] = float(np.trace(md.to_numpy()) / max(1, md.to_numpy().sum()))
    if "none" in per:
        out["none_on_pure_noise"] = f"{per['none']['correct']} of {per['none']['of']}"
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=5, help="trials per class (default 5)")
    ap.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per core)")
    ap.add_argument("--quick", action="store_true", help="CI size: one trial per class, a smaller sector")
    ap.add_argument("--classes", default=",".join(CLASSES), help="comma-separated classes to run")
    ap.add_argument("--markdown", action="store_true", help="also print the matrix as a Markdown table")
    ap.add_argument("--first-seed", type=int, default=1, help="seed of the first trial (trial t uses first + t)")
    ap.add_argument("--seeds", default=None,
                    help="comma-separated trial seeds (instead of --trials and --first-seed), e.g. to rerun "
                         "the trials a change should mend")
    ap.add_argument("--realisations", type=int, default=None,
                    help="realisations a fit (default: 4, or 3 with --quick)")
    ap.add_argument("--reselect", type=int, default=None,
                    help="re-select each fit among its N best evaluations on fresh realisations "
                         "(diagnose's `reselect`; default: diagnose's RESELECT, off)")
    ap.add_argument("--records", type=Path, default=None,
                    help="append each trial's record to this file (JSON lines) as it ends: a long run stopped "
                         "early keeps the trials it finished")
    ap.add_argument("--hold-out", choices=("time", "drawpoint"), default="time",
                    help="how the diagnosis holds recorded rows out (calibrate.split_recorded; default time)")
    a = ap.parse_args()
    kw = {**(QUICK if a.quick else FULL), "hold_out": a.hold_out}
    if a.reselect is not None:
        kw["reselect"] = a.reselect
    if a.realisations is not None:
        kw["realisations"] = a.realisations
    trials_per = 1 if a.quick else a.trials
    seeds = ([int(s) for s in a.seeds.split(",") if s] if a.seeds
             else [a.first_seed + t for t in range(trials_per)])
    classes = [c for c in a.classes.split(",") if c]
    interrupt_on_sigterm()  # killed, it still closes its worker pool (`finally` below)
    ex = LocalExecutor(a.workers)
    t0 = time.perf_counter()
    trials = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for cls in classes:
                for seed in seeds:
                    trial = run_trial(cls, seed, Path(tmp) / f"{cls}_{seed}", ex, **kw)
                    trials.append(trial)
                    if a.records:
                        with a.records.open("a") as f:
                            f.write(json.dumps(trial_record(trial), default=str) + "\n")
                    print(f"{cls} seed {seed}: verdict {trial.verdict} ({trial.wall_s:.0f} s)", file=sys.stderr)
    finally:
        ex.close()
    out = summarise(trials)
    out["settings"] = {**kw, "trials_per_class": len(seeds), "seeds": seeds}
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    out["trial_records"] = [trial_record(t) for t in trials]
    print(json.dumps(out, indent=1, default=str))
    if a.markdown:
        print(markdown(confusion(trials, CLASSES)))
        det = [t for t in trials if t.detectable]
        if det:
            print(f"\ndetectable trials only ({len(det)}):")
            print(markdown(confusion(det, CLASSES)))


if __name__ == "__main__":
    main()
