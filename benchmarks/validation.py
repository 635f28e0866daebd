"""The long version of tests/validation: wider sweeps, more seeds, and plots.

Writes PNG charts and `validation.json` into --out (default out/validation) and prints the
JSON. What it measures, and the published value each is held against:

* exponent of the movement zone's growth with height, no arching (kinematic model: 0.5);
* flow-zone width / drawpoint width over n 2-4 and arching threshold 2-5, at the stage where
  the movement zone first reaches 6 drawpoint widths high (Sanchez et al. 2019: 2.7-3);
* mean PED against drawpoint spacing and against ore-column height (FlowSim Fig. 6 and text);
* FlowSim's mixing chart and recovery curves for teniente_30x15 drawn past the cut-off, and
  the recovery read at 0.6 % Cu (seed: about 70 m, 74 %).

Usage: python benchmarks/validation.py [--out DIR] [--quick]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402

from caveflow.core.analysis.recovery import mixing_and_recovery, recovery_at_cutoff  # noqa: E402
from caveflow.core.analysis.zones import flow_zone_ratio, kinematic_growth  # noqa: E402
from caveflow.core.engine.simulate import simulate  # noqa: E402
from caveflow.core.inputs.case import load_case  # noqa: E402
from caveflow.core.inputs.layouts import layout_case, ped  # noqa: E402
from caveflow.core.reporting.charts import mixing_chart, ped_design_chart, recovery_chart, save  # noqa: E402
from caveflow.core.reporting.report import figure  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def kinematic_exponent(tmp: Path, seeds) -> dict:
    fits = [kinematic_growth(tmp / f"kin{seed}", seed=seed) for seed in seeds]
    levels = np.arange(5, 70) + 0.5
    return {"levels": levels, "sigma": np.mean([f[1] for f in fits], axis=0), "exponents": [f[0] for f in fits]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="out/validation")
    ap.add_argument("--quick", action="store_true", help="fewer seeds and sweep points (about a minute)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="caveflow-validation-"))
    t0 = time.perf_counter()
    seeds = range(1, 3) if args.quick else range(1, 7)
    report: dict = {}
    try:
        kin = kinematic_exponent(tmp, seeds)
        report["kinematic_exponent"] = {"mean": float(np.mean(kin["exponents"])), "seeds": kin["exponents"],
                                        "expected": "0.5 +/- 0.1 (Nedderman & Tuzun 1978)"}
        fig = figure(5.5, 3.6)
        ax = fig.add_subplot(1, 1, 1)
        ax.loglog(kin["levels"], kin["sigma"], "o", ms=3, label="caveflow, no arching")
        ref = kin["sigma"][0] * np.sqrt(kin["levels"] / kin["levels"][0])
        ax.loglog(kin["levels"], ref, "-", label="sqrt(height)")
        ax.set(xlabel="height above the opening (cells)", ylabel="lateral spread of displacement (cells)",
               title=f"Kinematic growth: exponent {report['kinematic_exponent']['mean']:.3f}")
        ax.legend()
        save(fig, out / "kinematic_width.png")

        ns = (2.0, 3.0) if args.quick else (2.0, 3.0, 4.0)
        thresholds = (3, 4) if args.quick else (2, 3, 4, 5)
        table = {}
        for n in ns:
            for thr in thresholds:
                r = [x for x in (flow_zone_ratio(tmp / f"fz{n:g}_{thr}_{seed}", n=n, threshold=thr, seed=seed)
                                 for seed in seeds) if x is not None]
                table[f"n={n:g},threshold={thr}"] = {"mean": float(np.mean(r)), "std": float(np.std(r)),
                                                     "seeds": len(r)}
        report["flow_zone_ratio"] = {"table": table, "expected": "2.7-3 (Sanchez, Castro & Palma 2019)",
                                     "stage": "movement zone first 6 opening widths high"}
        fig = figure(5.5, 3.6)
        ax = fig.add_subplot(1, 1, 1)
        for n in ns:
            ax.errorbar(thresholds, [table[f"n={n:g},threshold={t}"]["mean"] for t in thresholds],
                        yerr=[table[f"n={n:g},threshold={t}"]["std"] for t in thresholds], marker="o",
                        capsize=3, label=f"n = {n:g}")
        ax.axhspan(2.7, 3.0, color="0.85", label="Sanchez et al. 2019")
        ax.set(xlabel="arching threshold (voids)", ylabel="flow-zone width / drawpoint width",
               title="Flow-zone width at 6 opening widths high")
        ax.legend()
        save(fig, out / "flow_zone_ratio.png")

        spacings = (4, 6, 8) if args.quick else (4, 5, 6, 7, 8, 10)
        contacts = (12, 20, 28) if args.quick else (12, 16, 20, 24, 28, 32)
        by_spacing = {s: float(ped(simulate(load_case(layout_case(tmp / f"s{s}", spacing_x=s, spacing_y=s))))
                               .mean()) for s in spacings}
        by_height = {c: float(ped(simulate(load_case(layout_case(tmp / f"c{c}", contact_m=c,
                                                                   column_m=c + 10)))).mean()) for c in contacts}
        report["ped_vs_spacing"] = {"pct": by_spacing, "expected": "falls as spacing grows (FlowSim Fig. 6)"}
        report["ped_vs_column_height"] = {"pct": by_height, "expected": "rises with column height (seed text)"}
        save(ped_design_chart(by_spacing, by_height, "drawpoint spacing (m, square layout, 2 m openings)"),
             out / "ped_design.png")

        case = load_case(REPO / "schedules" / "teniente_30x15", ["shut_off.cutoff_grade=0"])
        tables = mixing_and_recovery(simulate(case))
        cut = recovery_at_cutoff(tables["recovery_curve"], 0.6)
        report["seed_example"] = {"height_m": cut.height_m, "dilution_pct": cut.dilution_pct,
                                  "metal_recovery_pct": cut.metal_recovery_pct,
                                  "expected": "about 70 m, 40 % dilution, 74 % recovery (FlowSim)"}
        save(mixing_chart(tables["mixing"], "teniente_30x15 drawn past cut-off: mixing chart (FlowSim Fig. 7)"),
             out / "mixing.png")
        save(recovery_chart(tables["recovery"], tables["recovery_curve"], cut.height_m,
                            "teniente_30x15 drawn past cut-off: recovery curves (FlowSim Fig. 8)"), out / "recovery.png")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    text = json.dumps(report, indent=2, default=float)
    (out / "validation.json").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
