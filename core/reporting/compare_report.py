"""`caveflow compare`: outputs (JSON, Parquet tables, HTML report) and the printed summary."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import pandas as pd

from ..analysis.compare import Comparison, compare_json
from ..analysis.ensemble import BAND, Ensemble
from . import report
from .outputs import write_parquet


def _fmt(v: Any, spec: str = ".2f") -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def print_summary(c: Comparison, case_name: str, stream: TextIO) -> None:
    st = c.stats
    p = st["ped"]
    print(f"\n{case_name}: measured vs simulated ({st['realisations']} realisations; "
          f"{st['compared_rows']} of {st['recorded_rows']} recorded rows compared)", file=stream)
    print(f"grade RMSE {_fmt(st['grade_rmse'], '.3f')}, dilution RMSE {_fmt(st['dilution_rmse'], '.1f')} %; "
          f"mean relative grade error {_fmt(st['mean_rel_error_pct'], '.1f')} % "
          f"(std {_fmt(st['std_rel_error_pct'], '.1f')} %, median {_fmt(st['median_rel_error_pct'], '.1f')} %)",
          file=stream)
    print(f"PED (Table II), {p['n']} drawpoints diluted on both sides: observed {_fmt(p['observed_mean'], '.1f')} "
          f"+/- {_fmt(p['observed_std'], '.1f')} %, simulated {_fmt(p['simulated_mean'], '.1f')} +/- "
          f"{_fmt(p['simulated_std'], '.1f')} %; Pearson r {_fmt(p['pearson_r'])}, paired t "
          f"{_fmt(p['t_statistic'])}, p {_fmt(p['p_value'], '.3f')}", file=stream)
    print("relative grade error by cluster (Table III): " + "; ".join(
        f"{r.cluster}: {_fmt(r.mean_rel_error_pct, '.1f')} +/- {_fmt(r.std_rel_error_pct, '.1f')} %"
        for r in c.per_cluster.itertuples()), file=stream)


def html_report(c: Comparison, ensemble: Ensemble, drawpoints: pd.DataFrame, case_name: str,
                recorded_name: str) -> str:
    st = c.stats
    summary = ensemble.summary()
    dps = list(drawpoints["id"])
    p = st["ped"]
    table2 = pd.DataFrame([
        ["mean (% of column)", p["observed_mean"], p["simulated_mean"]],
        ["std (% of column)", p["observed_std"], p["simulated_std"]],
        ["drawpoints", p["n"], p["n"]],
    ], columns=["PED", "observed", "simulated"])
    tests = (f"<p>Pearson r = {_fmt(p['pearson_r'])}; paired t = {_fmt(p['t_statistic'])}, p = "
             f"{_fmt(p['p_value'], '.3f')} (p &gt; 0.05: the means do not differ significantly). "
             f"{p['observed_only']} drawpoints diluted only in the recordings, {p['simulated_only']} only in "
             f"the simulation.</p>")
    intro = (f"<p class='note'>{st['realisations']} realisations (ensemble mean and {BAND[0]}-{BAND[1]} % band); "
             f"recordings <code>{recorded_name}</code>: {st['recorded_rows']} rows, {st['compared_rows']} compared, "
             f"{st['recorded_rows_not_drawn_in_simulation']} at shifts the simulation did not draw. Grade RMSE "
             f"{_fmt(st['grade_rmse'], '.3f')}, dilution RMSE {_fmt(st['dilution_rmse'], '.1f')} %. Relative grade "
             f"error: mean {_fmt(st['mean_rel_error_pct'], '.1f')} %, median {_fmt(st['median_rel_error_pct'], '.1f')} % "
             f"(shifts of low measured grade weigh heavily in the mean). Ensemble "
             f"half-width: grade {_fmt(st['ensemble_grade_halfwidth'], '.3f')}, dilution "
             f"{_fmt(st['ensemble_dilution_halfwidth'], '.1f')} %.</p>")
    per_dp = c.per_drawpoint[["drawpoint", "cluster", "n_shifts", "mean_rel_error_pct", "std_rel_error_pct",
                              "grade_rmse"] + [k for k in ("dilution_rmse",) if k in c.per_drawpoint]
                             + ["ped_observed", "ped_simulated"]]
    sections = [
        ("Grade per drawpoint over time", report.series_grid(c.aligned, summary, "grade", "grade_measured",
                                                             "grade", dps, BAND)),
    ]
    if "dilution_measured" in c.aligned:
        sections.append(("Dilution per drawpoint over time",
                         report.series_grid(c.aligned, summary, "dilution_pct", "dilution_measured", "dilution %",
                                            dps, BAND)))
    sections += [
        ("Dilution entry: observed vs simulated (FlowSim Table II)",
         report.table_html(table2, 1) + tests + report.ped_scatter(c.ped)),
        ("Footprint: mean relative grade error per drawpoint",
         report.footprint_map(c.per_drawpoint, drawpoints, "mean_rel_error_pct", "mean rel. grade error (%)")),
        ("Relative grade error by cluster (FlowSim Table III)", report.table_html(c.per_cluster, 2)),
        ("By drawpoint", report.table_html(per_dp, 2)),
    ]
    return report.page(f"{case_name}: measured vs simulated", sections, intro)


def write_comparison(c: Comparison, ensemble: Ensemble, drawpoints: pd.DataFrame, case_name: str,
                     recorded_name: str, out_dir: Path) -> list[str]:
    """Write compare.json, the tables and report.html into `out_dir`; return the file names."""
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {
        "compare.json": lambda p: p.write_text(json.dumps(compare_json(c), indent=2)),
        "compare_drawpoints.parquet": lambda p: write_parquet(c.per_drawpoint, None, p),
        "compare_clusters.parquet": lambda p: write_parquet(c.per_cluster, None, p),
        "compare_ped.parquet": lambda p: write_parquet(c.ped, None, p),
        "compare_shifts.parquet": lambda p: write_parquet(c.aligned, None, p),
        "ensemble.parquet": lambda p: write_parquet(ensemble.summary(), None, p),
        "report.html": lambda p: p.write_text(html_report(c, ensemble, drawpoints, case_name, recorded_name)),
    }
    for name, write in files.items():
        tmp = out_dir / f".{name}.tmp"
        write(tmp)
        tmp.replace(out_dir / name)  # a file is replaced whole, or not at all
    return list(files)
