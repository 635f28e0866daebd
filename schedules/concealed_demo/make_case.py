"""Generate `concealed_demo`: a caving sector whose recordings hide a mechanism the case leaves off.

The case (`layouts.caving_case`): 5 x 4 drawpoints 6 m apart, 1 m cells, ore of smoothly
varying grade under waste, arching and surface flow on, a mine-like uneven schedule.

The recordings are made by `caveflow synth` exactly as a user would make them: the case is
replayed with lateral dilution switched on (an exhausted sector of broken waste along the
east side, 4.5 m into the grid), at a seed no ensemble uses, then sampled sparsely with
assay noise and eye-read dilution. What was concealed goes to `truth/` (not committed, never
read by the diagnosis). `make demo` ends with `caveflow diagnose` on this case.

Usage: python make_case.py [--out DIR]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
CONCEALED = ["--mechanism", "lateral_dilution", "--set", 'side="east"', "--set", "reach_m=4.5"]


def main() -> None:
    from caveflow.core.cli import main as caveflow
    from caveflow.core.inputs.layouts import caving_case

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=HERE, help="folder to write into (default: beside this script)")
    args = ap.parse_args()
    keep = (args.out / "make_case.py").read_text() if (args.out / "make_case.py").exists() else None
    caving_case(args.out, nx_dp=5, ny_dp=4, seed=2026)
    toml = (args.out / "case.toml").read_text()
    toml = toml.replace('schedule = "schedule.csv"\n', 'schedule = "schedule.csv"\nrecorded = "recorded.csv"\n')
    (args.out / "case.toml").write_text(toml)
    if keep is not None:
        (args.out / "make_case.py").write_text(keep)
    code = caveflow(["synth", str(args.out), *CONCEALED, "--out", str(args.out / "recorded.csv"),
                     "--truth", str(args.out / "truth"), "--noise-seed", "2026"])
    sys.exit(code)


if __name__ == "__main__":
    main()
