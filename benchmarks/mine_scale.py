"""A diagnosis at mine scale: the 160 Mt panel cave with lateral dilution concealed.

Makes `scenarios.concealed_panel` in `--folder` (once: a folder that already holds it is
reused), then runs `caveflow diagnose` on it with the full method (4 realisations a fit, 12
for the held-out check) and its journal on (`--resume`): stopped, run it again with the same
`--folder` and it goes on from the replays it finished. `--scheduler` sends the replays to a
Dask cluster. Prints one JSON object: the case, the diagnosis's verdict, located drawpoints,
replays, wall time of this invocation and the replays an earlier one had journalled.

Usage: python benchmarks/mine_scale.py --folder DIR [--workers 2] [--scheduler ADDR] [--quick]
`--quick`: 1/16 of the panel (25 drawpoints, 10 Mt, one year) and the CI-sized search.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from scenarios import concealed_panel

from caveflow.core.analysis.executor import JOURNAL

QUICK = {"n_drifts": 5, "per_drift": 5, "draw_mt": 10.0, "years": 1.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", type=Path, required=True, help="where the case, the truth and the diagnosis go")
    ap.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per core)")
    ap.add_argument("--scheduler", default=None, help="a Dask scheduler's address for the replays")
    ap.add_argument("--quick", action="store_true", help="1/16 of the panel and the CI-sized search")
    a = ap.parse_args()
    t0 = time.perf_counter()
    case, recorded = a.folder / "case", a.folder / "case" / "recorded.csv"
    made = False
    if not recorded.exists():
        case, recorded = concealed_panel(a.folder, **(QUICK if a.quick else {}))
        made = True
    out = a.folder / "diagnosis"
    journal = out / JOURNAL
    journalled = len(list(journal.iterdir())) if journal.is_dir() else 0  # replays an earlier run finished
    cmd = [sys.executable, "-m", "caveflow", "diagnose", str(case), "--recorded", str(recorded), "--out", str(out),
           "--resume", "--quiet"]
    if a.quick:
        cmd += ["--realisations", "3", "--max-evaluations", "4"]
    if a.workers:
        cmd += ["--workers", str(a.workers)]
    if a.scheduler:
        cmd += ["--scheduler", a.scheduler]
    t1 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        sys.stderr.write(done.stdout + done.stderr)
        raise SystemExit(done.returncode)
    d = json.loads((out / "diagnosis.json").read_text())
    truth = json.loads((a.folder / "truth" / "truth.json").read_text())
    print(json.dumps({
        "case": "1/16 of the panel (25 drawpoints, 10 Mt)" if a.quick else "160 Mt panel cave, 400 drawpoints, 2 m cells",
        "concealed": truth["concealed"], "verdict": d["verdict"], "located": d["locate"]["flagged"],
        "selected": next((e for e in d["explanations"] if e["selected"]), None),
        "replays": d["replays"], "diagnosis_wall_s_this_run": round(time.perf_counter() - t1, 1),
        "case_made_s": round(t1 - t0, 1) if made else None, "replays_journalled_before": journalled,
    }, indent=1, default=str))


if __name__ == "__main__":
    main()
