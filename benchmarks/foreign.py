"""Foreign-form trials: the diagnosis blind on recordings whose concealed effect has a form no
fitted plugin has (`benchmarks/foreign_laws.py`; the laws, ranges and seeds were fixed in
docs/foreign-forms.md before any was run).

For each law (two a mechanism) and each seed, a generated sector, the law concealed at random,
the history (what the truth drew) as the schedule, recordings without tonnes and with grade
assayed on about half the sampled shifts; with seeds 43-45 (`--base-off-from`) the truth's
flow exponent, arching threshold and repose angle differ from the case's as well. Pure noise
(`none`) on seeds 41-50. Trials run `--jobs` at a time, each in its own process with its
replays in that process. Prints each trial as it ends (stderr), then one JSON summary: per
mechanism and per law the verdicts, the right share, the right share among the trials whose
concealed law itself lowers the held-out deviance by the check's margin
(`truth_opens_holdout_gap`) and among those where it would also pass the evidence bar
(`truth_would_pass`), and the held-out gap closed in grade and in dilution RMSE of the
right verdicts. `--summarise FILE.jsonl`
prints the summary of trials recorded earlier (`--records`) without running any.

Usage: python benchmarks/foreign.py [--quick] [--jobs 2] [--laws a,b] [--seeds 41,42] [--summarise F.jsonl]
       [--records trials.jsonl] [--hold-out time|drawpoint] [--fit-fraction 0.7]
`--quick`: the CI-sized sector and search (3 x 3 drawpoints, 3 realisations, 6 evaluations).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
from foreign_laws import LAWS, run_foreign_trial

from caveflow.core.analysis.executor import SerialExecutor
from caveflow.core.diagnosis.diagnose import EVIDENCE_MIN, HOLDOUT_MIN
from caveflow.core.diagnosis.proving import FIT_FRACTION, SMALL_SECTOR, trial_record

QUICK = {"realisations": 3, "max_evaluations": 6, "case_kw": SMALL_SECTOR, "fit_top": 1, "eval_realisations": 8}
FULL: dict = {}
LAW_SEEDS = (41, 42, 43, 44, 45)
NOISE_SEEDS = tuple(range(41, 51))
BASE_OFF_FROM = 43


def one(law: str, seed: int, base_off: bool, folder: str, kw: dict) -> dict:
    t = run_foreign_trial(law, seed, Path(folder) / f"{law}_{seed}", SerialExecutor(), base_off=base_off, **kw)
    return {**trial_record(t), "law": law, "base_off": base_off}


def truth_opens_holdout_gap(r: dict) -> bool:
    """Does the concealed law itself, replayed on the trial's fresh realisations, lower the
    held-out deviance below the baseline's by more than the diagnosis's margin (HOLDOUT_MIN)?
    Where it does not, the held-out check, which a named mechanism must pass, gives even the
    truth no margin: a miss there says little about the search. (The
    check's RMSE test is left out here: it allows a rise within the Monte Carlo spread,
    which the trial records do not carry for the truth.)"""
    dev = r["holdout_deviance"]
    return sum(v["baseline"] for v in dev.values()) - sum(v["true"] for v in dev.values()) > HOLDOUT_MIN


def truth_would_pass(r: dict) -> bool:
    """Would the concealed law itself, offered to the diagnosis as a candidate, pass both of the
    checks a named mechanism must pass: calibration evidence above EVIDENCE_MIN (on the fit's
    own realisations, its parameters counted) and a held-out gain above the margin? Where the
    truth's base parameters are off the case's, the law is taken alone, on the case's base
    parameters, as a candidate is fitted (`true_law_alone`; a record without it, the whole
    truth). Where it would not pass, a right verdict needs a fitted model that the recordings
    support better than the truth itself."""
    alone = r.get("true_law_alone")
    if alone:
        return alone["evidence"] > EVIDENCE_MIN and alone["holdout_gain"] > HOLDOUT_MIN
    return r["true_evidence"] > EVIDENCE_MIN and truth_opens_holdout_gap(r)


def _right_of(rs: list[dict]) -> str:
    return f"{sum(bool(r['correct']) for r in rs)} of {len(rs)}"


def summarise(records: list[dict]) -> dict:
    out: dict = {"trials": len(records)}
    for key in ("concealed", "law"):
        groups: dict = {}
        for r in records:
            groups.setdefault(r[key], []).append(r)
        table = {}
        for name, rs in groups.items():
            right = [r for r in rs if r["correct"]]
            gaps = [(r["gap_closed_grade"], r["gap_closed_dilution"]) for r in right]
            half = [g for g in gaps if all(v is None or v >= 0.5 for v in g)]
            verdicts: dict = {}
            for r in rs:
                verdicts[r["verdict"]] = verdicts.get(r["verdict"], 0) + 1
            winnable = [r for r in rs if r["concealed"] != "none" and truth_opens_holdout_gap(r)]
            table[name] = {"right": f"{len(right)} of {len(rs)}", "verdicts": verdicts,
                           "right_where_the_truth_opens_the_holdout_gap": _right_of(winnable),
                           "right_where_the_truth_itself_would_pass":
                               _right_of([r for r in rs if r["concealed"] != "none" and truth_would_pass(r)]),
                           "half_gap_closed_grade_and_dilution": f"{len(half)} of {len(right)}",
                           "gaps_closed_grade_dilution": [[None if v is None else round(v, 2) for v in g] for g in gaps],
                           "median_wall_s": float(np.median([r["wall_s"] for r in rs]))}
        out[f"by_{key}"] = table
    mech = [r for r in records if r["concealed"] != "none"]
    if mech:
        out["right_over_the_mechanisms"] = _right_of(mech)
        winnable = [r for r in mech if truth_opens_holdout_gap(r)]
        out["right_where_the_truth_opens_the_holdout_gap"] = _right_of(winnable)
        out["right_where_the_truth_itself_would_pass"] = _right_of([r for r in mech if truth_would_pass(r)])
    noise = [r for r in records if r["concealed"] == "none"]
    if noise:
        out["none_on_pure_noise"] = f"{sum(r['correct'] for r in noise)} of {len(noise)}"
    return out


def _fraction(text: str) -> float:
    """A share of the recorded shifts to fit on, as `caveflow diagnose --fit-fraction` takes it."""
    try:
        f = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number from 0.2 to 0.95") from None
    if not 0.2 <= f <= 0.95:
        raise argparse.ArgumentTypeError(f"{f}: expected 0.2 to 0.95")
    return f


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the CI-sized sector and search")
    ap.add_argument("--jobs", type=int, default=2, help="trials at a time (default 2)")
    ap.add_argument("--laws", default=",".join(list(LAWS) + ["none"]), help="comma-separated laws (and none)")
    ap.add_argument("--seeds", default=None, help="comma-separated seeds (default: 41-45, noise 41-50)")
    ap.add_argument("--base-off-from", type=int, default=BASE_OFF_FROM,
                    help="seeds from this one on have the truth's base parameters off the case's (default 43)")
    ap.add_argument("--records", type=Path, default=None, help="append each trial's record here (JSON lines)")
    ap.add_argument("--summarise", type=Path, default=None, help="only summarise the trials recorded in this file")
    ap.add_argument("--hold-out", choices=("time", "drawpoint"), default="time",
                    help="how the diagnosis holds recorded rows out (calibrate.split_recorded; default time)")
    ap.add_argument("--fit-fraction", type=_fraction, default=FIT_FRACTION,
                    help=f"the share of recorded shifts the diagnosis fits on (default {FIT_FRACTION})")
    a = ap.parse_args()
    if a.summarise:
        print(json.dumps(summarise([json.loads(line) for line in a.summarise.read_text().splitlines() if line]),
                         indent=2, default=str))
        return
    kw = {**(QUICK if a.quick else FULL), "hold_out": a.hold_out, "fit_fraction": a.fit_fraction}
    laws = [w for w in a.laws.split(",") if w]
    given = [int(s) for s in a.seeds.split(",")] if a.seeds else None
    jobs = [(law, s, law != "none" and s >= a.base_off_from) for law in laws
            for s in (given or (NOISE_SEEDS if law == "none" else LAW_SEEDS))]
    t0 = time.perf_counter()
    records = []
    with tempfile.TemporaryDirectory() as tmp, ProcessPoolExecutor(a.jobs) as pool:
        futures = {pool.submit(one, law, s, off, tmp, kw): (law, s) for law, s, off in jobs}
        for f in as_completed(futures):
            r = {**f.result(), "hold_out": a.hold_out, "fit_fraction": a.fit_fraction}
            records.append(r)
            if a.records:
                with a.records.open("a") as fh:
                    fh.write(json.dumps(r, default=str) + "\n")
            print(f"{r['law']} seed {r['seed']}{' (base off)' if r['base_off'] else ''}: verdict {r['verdict']} "
                  f"(grade gap {r['gap_closed_grade']}, dilution gap {r['gap_closed_dilution']}; {r['wall_s']:.0f} s)",
                  file=sys.stderr, flush=True)
    out = summarise(records)
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out, indent=2, default=str))


if __name__ == "__main__":
    main()
