"""How precise must a fit be to meet the bar? Near-truth models on blind trials (core/diagnosis/near_truth.py).

For each trial seed, the concealed mechanism's numeric parameters are scaled one at a time by
each factor (location and the other parameters the truth's); every such model is judged on
the held-out shifts as a blind trial's fit is, and compared with the truth on the
calibration shifts (the difference of calibration deviances and its paired-bootstrap
standard error). Prints a line per variant to stderr as each trial ends, then one JSON
object: every study and the summary (how many variants meet the bar; of those the
calibration shifts cannot tell from the truth, how many miss it).

Usage: python benchmarks/near_truth.py [--mechanism brow_wear] [--seeds 1,2,3]
       [--factors 0.67,0.8,0.9,1.1,1.25,1.5] [--realisations 16] [--workers 2] [--records f.jsonl]
       [--quick]
`--quick`: one seed, factors 0.9 and 1.1, 4 realisations, on the CI's smaller sector.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from caveflow.core.analysis.executor import LocalExecutor
from caveflow.core.cli import interrupt_on_sigterm
from caveflow.core.diagnosis.near_truth import near_truth, summarise
from caveflow.core.diagnosis.proving import EVAL_REALISATIONS, SMALL_SECTOR
from caveflow.core.diagnosis.synth import concealable


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mechanism", default="brow_wear", choices=concealable())
    ap.add_argument("--seeds", default="1,2,3,4,5,11,12,13,14,15,31,32,33,34,35",
                    help="comma-separated blind-trial seeds (those of the README's confusion runs by default)")
    ap.add_argument("--factors", default="0.67,0.8,0.9,1.1,1.25,1.5", help="comma-separated factors")
    ap.add_argument("--realisations", type=int, default=EVAL_REALISATIONS,
                    help=f"realisations of each model, judged and on the fit's seeds (default {EVAL_REALISATIONS})")
    ap.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per core)")
    ap.add_argument("--records", type=Path, default=None, help="append each study (JSON lines) as it ends")
    ap.add_argument("--quick", action="store_true", help="a smoke run: see the module docstring")
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",") if s]
    factors = tuple(float(f) for f in a.factors.split(",") if f)
    kw = {"realisations": a.realisations}
    if a.quick:
        seeds, factors, kw = seeds[:1], (0.9, 1.1), {"realisations": 4, "case_kw": SMALL_SECTOR}
    interrupt_on_sigterm()  # killed, it still closes its worker pool (`finally` below)
    ex = LocalExecutor(a.workers)
    t0 = time.perf_counter()
    studies = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for seed in seeds:
                study = near_truth(a.mechanism, seed, Path(tmp) / str(seed), ex, factors, **kw)
                studies.append(study)
                if a.records:
                    with a.records.open("a") as f:
                        f.write(json.dumps(study, default=str) + "\n")
                for name, v in study["variants"].items():
                    gap = " / ".join("-" if g is None else f"{g:.2f}" for g in v["gap"].values())
                    print(f"seed {seed} {name}: calibration {v['calibration_minus_true']:+.1f} "
                          f"(se {v['se']:.1f}{', told apart' if v['told_apart'] else ''}), "
                          f"held-out gap closed grade / dilution {gap}", file=sys.stderr)
    finally:
        ex.close()
    out = {"summary": summarise(studies), "mechanism": a.mechanism, "seeds": seeds, "factors": factors,
           "wall_s": round(time.perf_counter() - t0, 1), "studies": studies}
    print(json.dumps(out, indent=1, default=str))


if __name__ == "__main__":
    main()
