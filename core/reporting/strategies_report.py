"""`caveflow strategies`: its tables (Parquet, JSON), chart and HTML report, and the printed
summary. The chart and report use the house style of `report` (as `compare` does)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import pandas as pd

from ..planning.strategies import METRICS, Study, wide
from . import report
from .charts import save
from .outputs import write_parquet

SHOWN = ["tonnes_t", "grade", "dilution_pct", "metal_recovery_pct", "dilution_at_shutoff_pct", "life_shifts",
         "drawpoints_shut", "value_musd"]
HEADINGS = {"tonnes_t": "tonnes (kt)", "grade": "grade", "dilution_pct": "dilution %",
            "metal_recovery_pct": "metal recovery %", "dilution_at_shutoff_pct": "dilution at shut-off %",
            "life_shifts": "life (shifts)", "drawpoints_shut": "shut", "value_musd": "value (M$)"}


def _f(v: Any, spec: str = ".2f") -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def chart(summary: pd.DataFrame, study: Study):
    """Value and metal recovery against dilution, one point per strategy, error bars from the
    realisations' 10th to 90th percentiles."""
    fig = report.figure(7.6, 3.2)
    by = {m: summary[summary["metric"] == m].set_index("strategy") for m in ("dilution_pct", "value_musd",
                                                                             "metal_recovery_pct")}
    names = [s.name for s in study.strategies if s.name != study.reference] + [study.reference]  # reference on top
    colours = [report.SIMULATED if n != study.reference else report.MEASURED for n in names]
    for p, (metric, label) in enumerate((("value_musd", "value (M$)"), ("metal_recovery_pct", "metal recovery (%)"))):
        ax = fig.add_subplot(1, 2, p + 1)
        x, y = by["dilution_pct"].loc[names], by[metric].loc[names]
        for n, name in enumerate(names):
            ax.errorbar(x.loc[name, "mean"], y.loc[name, "mean"],
                        xerr=[[x.loc[name, "mean"] - x.loc[name, "p10"]], [x.loc[name, "p90"] - x.loc[name, "mean"]]],
                        yerr=[[y.loc[name, "mean"] - y.loc[name, "p10"]], [y.loc[name, "p90"] - y.loc[name, "mean"]]],
                        fmt="o", ms=4, color=colours[n], ecolor=colours[n], elinewidth=0.8, capsize=2)
            ax.annotate(name, (x.loc[name, "mean"], y.loc[name, "mean"]), fontsize=5.5, xytext=(3, 3),
                        textcoords="offset points")
        ax.set(xlabel="dilution (% of tonnes drawn)", ylabel=label)
    fig.suptitle(f"Strategies, {study.realisations} realisations each (bars: 10-90 %; red: the reference)",
                 fontsize=8)
    fig.tight_layout()
    return fig


def verdict(summary: pd.DataFrame, study: Study) -> str:
    """Which strategy is worth most, and whether its lead over the reference is more than
    Monte Carlo noise."""
    v = summary[summary["metric"] == "value_musd"].set_index("strategy")
    best = v["mean"].idxmax()
    if best == study.reference:
        others = v.drop(index=best)
        gap = others["diff_to_reference"].max() if len(others) else math.nan
        return (f"The reference, {best}, is worth the most ({_f(v.loc[best, 'mean'])} M$); the next best is "
                f"{_f(-gap)} M$ behind it.")
    row = v.loc[best]
    real = "more than" if row["significant"] else "within"
    return (f"{best} is worth the most: {_f(row['mean'])} M$, {_f(row['diff_to_reference'], '+.2f')} M$ against "
            f"{study.reference} (95 % interval {_f(row['ci95_low'], '+.2f')} to {_f(row['ci95_high'], '+.2f')} M$ "
            f"over {study.realisations} paired realisations): {real} Monte Carlo noise.")


def crn_table(summary: pd.DataFrame, study: Study) -> pd.DataFrame:
    """Per strategy (not the reference), for value and metal recovery: the variance of its
    difference to the reference with common random numbers, and with independent seeds
    (var(a) + var(b)), and their ratio."""
    s = summary[(summary["strategy"] != study.reference) & summary["metric"].isin(["value_musd",
                                                                                   "metal_recovery_pct"])]
    out = s[["strategy", "metric", "var_paired", "var_independent"]].copy()
    out["ratio"] = out["var_paired"] / out["var_independent"]
    return out.reset_index(drop=True)


def html_page(summary: pd.DataFrame, runs: pd.DataFrame, study: Study, case_name: str, fig_html: str) -> str:
    table = wide(summary, SHOWN)
    table["tonnes_t"] = table["tonnes_t"] / 1e3
    table = table.rename(columns={**HEADINGS, "d_value_musd": "value vs ref (M$)",
                                  "d_value_musd_ci95": "+/- 95 %", "d_metal_recovery_pct": "recovery vs ref (points)",
                                  "d_metal_recovery_pct_ci95": "+/-  95 %"})
    desc = pd.DataFrame([(s.name, s.description) for s in study.strategies], columns=["strategy", "rule"])
    e = study.economics
    intro = (f"<p class='note'>{len(study.strategies)} strategies x {study.realisations} realisations with common "
             f"random numbers (realisation r has the same seed in every strategy). Reference: "
             f"<b>{study.reference}</b>. Value at {e['metal_price']:g} $/t of metal, plant recovery "
             f"{e['metallurgical_recovery']:g}, {e['cost_per_t']:g} $/t drawn. Intervals: Student t over the "
             f"paired differences.</p><p>{verdict(summary, study)}</p>")
    crn = crn_table(summary, study)
    crn_note = ("<p class='note'>Variance of each strategy's difference to the reference: paired (common random "
                "numbers, as run) against var(a) + var(b), what it would be with independent seeds. A ratio "
                "under 1 is the variance common random numbers removed.</p>")
    sections = [("Strategies", report.table_html(desc)),
                ("Results (means over the realisations)", report.table_html(table)),
                ("Value and recovery against dilution", fig_html),
                ("Common random numbers", crn_note + report.table_html(crn, digits=4)),
                ("Every realisation", report.table_html(runs, digits=2))]
    return report.page(f"{case_name}: shut-off and draw strategies", sections, intro)


def write_study(summary: pd.DataFrame, runs: pd.DataFrame, study: Study, case_name: str, out: Path,
                wall_s: float, independent: bool) -> list[str]:
    out.mkdir(parents=True, exist_ok=True)
    write_parquet(summary, None, out / "strategies.parquet")
    write_parquet(runs, None, out / "strategy_runs.parquet")
    fig_html = report.png_file(save(chart(summary, study), out / "strategies.png"))  # drawn once
    (out / "report.html").write_text(html_page(summary, runs, study, case_name, fig_html))
    record = {"case": case_name, "reference": study.reference, "realisations": study.realisations,
              "common_random_numbers": not independent, "economics": study.economics, "wall_s": wall_s,
              "verdict": verdict(summary, study),
              "metrics": {m: {"unit": u, "meaning": d} for m, (u, d) in METRICS.items()},
              "strategies": [{"name": s.name, "rule": s.description, "overrides": list(s.overrides)}
                             for s in study.strategies],
              "summary": json.loads(summary.replace({np.nan: None}).to_json(orient="records"))}
    (out / "strategies.json").write_text(json.dumps(record, indent=2))
    return ["strategies.parquet", "strategy_runs.parquet", "strategies.json", "strategies.png", "report.html"]


def print_summary(summary: pd.DataFrame, study: Study, stream: TextIO) -> None:
    table = wide(summary, ["dilution_pct", "metal_recovery_pct", "dilution_at_shutoff_pct", "value_musd"])
    print(f"{'strategy':<28} {'dilution %':>10} {'recovery %':>10} {'dil. at shut %':>14} {'value M$':>9} "
          f"{'vs reference (95 %)':>22}", file=stream)
    for r in table.itertuples(index=False):
        d = "reference" if r.strategy == study.reference else \
            f"{r.d_value_musd:+.2f} +/- {r.d_value_musd_ci95:.2f}"
        print(f"{r.strategy[:28]:<28} {r.dilution_pct:>10.1f} {r.metal_recovery_pct:>10.1f} "
              f"{r.dilution_at_shutoff_pct:>14.1f} {r.value_musd:>9.2f} {d:>22}", file=stream)
    print(verdict(summary, study), file=stream)
