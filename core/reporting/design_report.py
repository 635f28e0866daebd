"""`caveflow design`: its tables (Parquet, JSON), FlowSim's design charts and the HTML report."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TextIO

import numpy as np
import pandas as pd

from ..planning.design import SpacingEffect, spacing_effects
from . import report
from .charts import ped_spacing_chart, recovery_cutoff_chart, save
from .outputs import write_parquet

COLUMNS = {"dc_m": "drift spacing (m)", "de_m": "drawpoint spacing (m)", "ore_column_m": "ore column (m)",
           "ped_pct": "PED %", "ped_std": "PED std", "ped_se": "PED s.e.", "height_at_cutoff_m": "height at cut-off (m)",
           "dilution_at_cutoff_pct": "dilution at cut-off %", "metal_recovery_at_cutoff_pct": "metal recovery %",
           "realisations": "realisations"}


AXES = {"de_m": ("along the drift", "drawpoint spacing"), "dc_m": ("between drifts", "drift spacing")}


def trend(runs: pd.DataFrame, height: float, effects: dict[str, SpacingEffect]) -> str:
    """Whether PED falls as spacing grows (FlowSim Fig. 6), in words: each spacing's slope with
    its 95 % interval (`design.spacing_effects(runs)` gives `height` and `effects`), and the
    Spearman correlation of the layouts' mean PED with it, at that column height."""
    from scipy.stats import spearmanr

    if not effects:
        return ""
    means = runs[runs["ore_column_m"] == height].groupby(["dc_m", "de_m"], as_index=False)["ped_pct"].mean()
    parts = []
    for axis in ("de_m", "dc_m"):
        if axis not in effects:
            continue
        e, (where, what) = effects[axis], AXES[axis]
        rho = spearmanr(means[axis], means["ped_pct"]).statistic
        parts.append(f"{where}, {e.slope:+.2f} % of column per m of {what} (95 %: {e.low:+.2f} to {e.high:+.2f}; "
                     f"{e.direction}; Spearman of the layout means {rho:+.2f})")
    text = f"PED at {height:g} m of ore column: " + "; ".join(parts) + "."
    if any(e.direction == "not resolved" for e in effects.values()):
        text += (" An interval that includes zero is a trend these realisations cannot tell from noise: it "
                 "narrows as 1/sqrt(realisations) (--realisations).")
    return text


def write_design(runs: pd.DataFrame, layouts: pd.DataFrame, curves: dict[str, pd.DataFrame], cutoff_grade: float,
                 out: Path, wall_s: float, executor_name: str) -> list[str]:
    out.mkdir(parents=True, exist_ok=True)
    write_parquet(runs, None, out / "design_runs.parquet")
    write_parquet(layouts, None, out / "design.parquet")
    write_parquet(pd.concat([c.assign(layout=name) for name, c in curves.items()], ignore_index=True), None,
                  out / "design_curves.parquet")
    ped_png = save(ped_spacing_chart(layouts), out / "ped_spacing.png")
    recovery_png = save(recovery_cutoff_chart(curves, layouts, cutoff_grade), out / "recovery_at_cutoff.png")
    table = layouts[list(COLUMNS)].rename(columns=COLUMNS)
    height, effects = spacing_effects(runs)
    text = trend(runs, height, effects)
    intro = (f"<p class='note'>{len(layouts)} layouts x {int(layouts['realisations'].iloc[0])} realisations on "
             f"{executor_name} in {wall_s:.0f} s; concurrent draw, no shut-off, cut-off {cutoff_grade:g} read off "
             f"the recovery curves as in FlowSim. PED: mean over the interior drawpoints; bars on the chart: one "
             f"standard error of the mean over the realisations.</p><p>{text}</p>")
    sections = [("Layouts", report.table_html(table)),
                ("PED against spacing (FlowSim Fig. 6)", report.png_file(ped_png)),
                ("Recovery at cut-off", report.png_file(recovery_png))]
    (out / "report.html").write_text(report.page("Production-level design: PED and recovery by layout",
                                                 sections, intro))
    (out / "design.json").write_text(json.dumps({
        "cutoff_grade": cutoff_grade, "wall_s": wall_s, "trend": text,
        "spacing_effects": {"ore_column_m": height, **{a: {"ped_pct_per_m": e.slope, "se": e.se, "ci95": [e.low, e.high],
                                                           "direction": e.direction} for a, e in effects.items()}},
        "layouts": json.loads(layouts.replace({np.nan: None}).to_json(orient="records"))}, indent=2))
    return ["design.parquet", "design_runs.parquet", "design_curves.parquet", "design.json", "ped_spacing.png",
            "recovery_at_cutoff.png", "report.html"]


def print_summary(layouts: pd.DataFrame, runs: pd.DataFrame, stream: TextIO) -> None:
    print(f"{'layout (m)':<22} {'PED %':>8} {'+/-':>5} {'height at cut-off':>18} {'recovery %':>11}", file=stream)
    for r in layouts.itertuples(index=False):
        h = "-" if not math.isfinite(r.height_at_cutoff_m) else f"{r.height_at_cutoff_m:.0f} m"
        print(f"{f'{r.dc_m:g} x {r.de_m:g}, {r.ore_column_m:g} column':<22} {r.ped_pct:>8.1f} {r.ped_std:>5.1f} "
              f"{h:>18} {r.metal_recovery_at_cutoff_pct:>11.1f}", file=stream)
    print(trend(runs, *spacing_effects(runs)), file=stream)
