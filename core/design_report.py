"""`caveflow design`: its tables (Parquet, JSON), the seed's design charts and the HTML report."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TextIO

import numpy as np
import pandas as pd

from . import report
from .charts import ped_spacing_chart, recovery_cutoff_chart, save

COLUMNS = {"dc_m": "drift spacing (m)", "de_m": "drawpoint spacing (m)", "ore_column_m": "ore column (m)",
           "ped_pct": "PED %", "ped_std": "PED std", "height_at_cutoff_m": "height at cut-off (m)",
           "dilution_at_cutoff_pct": "dilution at cut-off %", "metal_recovery_at_cutoff_pct": "metal recovery %",
           "realisations": "realisations"}


def trend(layouts: pd.DataFrame) -> str:
    """Whether PED falls as spacing grows (seed Fig. 6), in words: the Spearman correlation
    of mean PED with drawpoint spacing and with drift spacing at the main column height."""
    from scipy.stats import spearmanr

    main_h = layouts["ore_column_m"].mode().iloc[0]
    at = layouts[layouts["ore_column_m"] == main_h]
    parts = []
    for col, what in (("de_m", "drawpoint spacing"), ("dc_m", "drift spacing")):
        if at[col].nunique() > 1:
            rho = spearmanr(at[col], at["ped_pct"]).statistic
            how = "falls as it grows" if rho <= -0.5 else "rises as it grows" if rho >= 0.5 else "no clear trend"
            parts.append(f"with {what} Spearman {rho:+.2f} ({how})")
    return f"PED at {main_h:g} m of ore column: " + "; ".join(parts) + "." if parts else ""


def write_design(runs: pd.DataFrame, layouts: pd.DataFrame, curves: dict[str, pd.DataFrame], cutoff_grade: float,
                 out: Path, wall_s: float, executor_name: str) -> list[str]:
    out.mkdir(parents=True, exist_ok=True)
    runs.to_parquet(out / "design_runs.parquet", index=False)
    layouts.to_parquet(out / "design.parquet", index=False)
    pd.concat([c.assign(layout=name) for name, c in curves.items()], ignore_index=True) \
        .to_parquet(out / "design_curves.parquet", index=False)
    ped_png = save(ped_spacing_chart(layouts), out / "ped_spacing.png")
    recovery_png = save(recovery_cutoff_chart(curves, layouts, cutoff_grade), out / "recovery_at_cutoff.png")
    table = layouts[list(COLUMNS)].rename(columns=COLUMNS)
    intro = (f"<p class='note'>{len(layouts)} layouts x {int(layouts['realisations'].iloc[0])} realisations on "
             f"{executor_name} in {wall_s:.0f} s; concurrent draw, no shut-off, cut-off {cutoff_grade:g} read off "
             f"the recovery curves as in the seed. PED: mean over the interior drawpoints.</p><p>{trend(layouts)}</p>")
    sections = [("Layouts", report.table_html(table)),
                ("PED against spacing (seed Fig. 6)", report.png_file(ped_png)),
                ("Recovery at cut-off", report.png_file(recovery_png))]
    (out / "report.html").write_text(report.page("Production-level design: PED and recovery by layout",
                                                 sections, intro))
    (out / "design.json").write_text(json.dumps({
        "cutoff_grade": cutoff_grade, "wall_s": wall_s, "trend": trend(layouts),
        "layouts": json.loads(layouts.replace({np.nan: None}).to_json(orient="records"))}, indent=2))
    return ["design.parquet", "design_runs.parquet", "design_curves.parquet", "design.json", "ped_spacing.png",
            "recovery_at_cutoff.png", "report.html"]


def print_summary(layouts: pd.DataFrame, stream: TextIO) -> None:
    print(f"{'layout (m)':<22} {'PED %':>8} {'+/-':>5} {'height at cut-off':>18} {'recovery %':>11}", file=stream)
    for r in layouts.itertuples(index=False):
        h = "-" if not math.isfinite(r.height_at_cutoff_m) else f"{r.height_at_cutoff_m:.0f} m"
        print(f"{f'{r.dc_m:g} x {r.de_m:g}, {r.ore_column_m:g} column':<22} {r.ped_pct:>8.1f} {r.ped_std:>5.1f} "
              f"{h:>18} {r.metal_recovery_at_cutoff_pct:>11.1f}", file=stream)
    print(trend(layouts), file=stream)
