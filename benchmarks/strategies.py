"""Strategy study figures for the README (issue 8): wall time of the 10-strategy x
8-realisation study of `teniente_30x15`, and what common random numbers do to the variance
of the strategies' differences.

Runs `caveflow strategies` twice on the shipped study file: as shipped (common random
numbers: realisation r has the same seed in every strategy) and with `--independent` (each
strategy its own seeds). For each strategy and for value and metal recovery it prints the
variance of the K paired differences to the reference both ways, and their ratio. Prints one
JSON object. About 6 minutes on 2 cores.

Usage: python benchmarks/strategies.py [--realisations K] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
CASE = REPO / "schedules" / "teniente_30x15"
STUDY = CASE / "strategies.toml"
METRICS = ("value_musd", "metal_recovery_pct")


def cpu_steal() -> list[int]:
    with open("/proc/stat") as fh:
        return [int(v) for v in fh.readline().split()[1:]]


def study(out: Path, extra: list[str]) -> tuple[float, pd.DataFrame]:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "caveflow.core.cli", "strategies", str(CASE), "--strategies", str(STUDY),
                    "--out", str(out), *extra], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t, pd.read_parquet(out / "strategies.parquet")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realisations", type=int, default=None, help="K (default: the study file's, 8)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the outputs in this folder")
    args = ap.parse_args()
    extra = [] if args.realisations is None else ["--realisations", str(args.realisations)]
    tmp = args.keep or Path(tempfile.mkdtemp(prefix="caveflow-strategies-"))
    before = cpu_steal()
    wall_crn, crn = study(tmp / "crn", extra)
    wall_ind, ind = study(tmp / "independent", extra + ["--independent"])
    after = cpu_steal()
    d = [a - b for a, b in zip(after, before, strict=True)]
    rows = []
    for metric in METRICS:
        a = crn[crn["metric"] == metric].set_index("strategy")
        b = ind[ind["metric"] == metric].set_index("strategy")
        ref = a.index[a["diff_to_reference"].abs().fillna(0).eq(0) & a["var_paired"].fillna(0).eq(0)]
        for name in a.index:
            rows.append({"strategy": name, "metric": metric, "var_crn": float(a.loc[name, "var_paired"]),
                         "var_independent": float(b.loc[name, "var_paired"]),
                         "ci95_halfwidth_crn": float((a.loc[name, "ci95_high"] - a.loc[name, "ci95_low"]) / 2),
                         "ci95_halfwidth_independent": float((b.loc[name, "ci95_high"] - b.loc[name, "ci95_low"]) / 2)})
    table = pd.DataFrame(rows)
    table = table[table["var_independent"] > 0]
    table["ratio"] = table["var_crn"] / table["var_independent"]
    out = {"case": "teniente_30x15", "strategies": int(crn["strategy"].nunique()),
           "realisations": args.realisations or 8, "study_wall_s": wall_crn, "study_independent_wall_s": wall_ind,
           "cpu_steal_pct": 100 * d[7] / max(sum(d), 1) if len(d) > 7 else None,
           # strategies with the reference's own rule (diff 0 with common random numbers) left out
           "median_variance_ratio": {m: float(np.median(table.loc[(table["metric"] == m)
                                                                   & ~table["strategy"].isin(ref), "ratio"]))
                                     for m in METRICS},
           "same_rule_strategies": [str(s) for s in ref],
           "variances": json.loads(table.to_json(orient="records"))}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
