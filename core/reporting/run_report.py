"""`caveflow run`'s report: one self-contained page of what a planner looks for after a run.

The per-drawpoint summary (`outputs.drawpoint_summary`, also `summary.parquet`); the footprint
coloured by PED and by height of draw; height of draw (HOD, m) of every drawpoint over the
shifts with its shut-off marked; FlowSim's mixing chart and recovery curves; and the
grade-tonnage curve of the rock drawn: for each cut-off grade, the tonnes drawn at or above
it and their mean grade (every drawpoint-shift as one parcel).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from ..plugin.context import RunResult
from .report import SIMULATED, figure, footprint_map, page, png, png_file, table_html

MAX_LINES = 60  # drawpoints drawn one line each in the HOD chart; more as a band and a few lines


def _row_quantiles(a: np.ndarray, qs: tuple[float, ...]) -> np.ndarray:
    """pandas' `quantile(qs, axis=1)` (NaN skipped, linear interpolation) of a 2-D array, one
    row of the result per quantile. pandas' row-wise path and numpy's NaN-skipping one are
    slow on a mine's shifts x drawpoints, so only the rows with a NaN (shifts before some
    drawpoint first drew) take the latter."""
    gaps = np.isnan(a).any(axis=1)
    out = np.empty((len(qs), len(a)))
    out[:, ~gaps] = np.quantile(a[~gaps], qs, axis=1)
    if gaps.any():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a row of NaN only: NaN, as pandas gives
            out[:, gaps] = np.nanquantile(a[gaps], qs, axis=1)
    return out


def hod_chart(draw: pd.DataFrame, summary: pd.DataFrame) -> str:
    """HOD (m) against shift, a line a drawpoint, a cross where it shut off."""
    fig = figure(7.5, 3.4)
    ax = fig.add_subplot(1, 1, 1)
    ids = list(summary["drawpoint"])
    wide = draw.pivot_table(index="shift", columns="drawpoint", values="hod_m", aggfunc="last").ffill()
    if len(ids) <= MAX_LINES:
        for dp in ids:
            if dp in wide:
                ax.plot(wide.index, wide[dp], lw=0.7, alpha=0.8)
    else:
        q10, q50, q90 = _row_quantiles(wide.to_numpy(float), (0.1, 0.5, 0.9))
        ax.fill_between(wide.index, q10, q90, color=SIMULATED, alpha=0.2, lw=0, label="10-90 % of drawpoints")
        ax.plot(wide.index, q50, color=SIMULATED, lw=1.0, label="median")
        ax.legend(frameon=False, fontsize=7)
    shut = summary.dropna(subset=["shut_shift"])
    if len(shut):
        at = [wide[dp].asof(int(s)) if dp in wide else np.nan for dp, s in zip(shut["drawpoint"], shut["shut_shift"],
                                                                                strict=True)]
        ax.plot(shut["shut_shift"].astype(float), at, "x", color="#c0392b", ms=4, label="shut off")
        ax.legend(frameon=False, fontsize=7)
    ax.set_xlabel("shift")
    ax.set_ylabel("height of draw (m)")
    return png(fig)


def grade_tonnage(draw: pd.DataFrame, steps: int = 60) -> pd.DataFrame:
    """For `steps` cut-offs from 0 to the highest grade drawn: tonnes drawn at or above the
    cut-off (t) and their mass-weighted mean grade."""
    d = draw[(draw["tonnes"] > 0) & draw["grade"].notna()]
    if d.empty:
        return pd.DataFrame({"cutoff": [], "tonnes": [], "mean_grade": []})
    order = np.argsort(-d["grade"].to_numpy(), kind="stable")
    g, t = d["grade"].to_numpy()[order], d["tonnes"].to_numpy()[order]
    cum_t, cum_m = np.cumsum(t), np.cumsum(t * g)
    cutoffs = np.linspace(0.0, float(g.max()), steps)
    n = np.searchsorted(-g, -cutoffs, side="right")   # parcels with grade >= cut-off
    tonnes = np.where(n > 0, cum_t[np.maximum(n - 1, 0)], 0.0)
    metal = np.where(n > 0, cum_m[np.maximum(n - 1, 0)], 0.0)
    return pd.DataFrame({"cutoff": cutoffs, "tonnes": tonnes,
                         "mean_grade": np.divide(metal, tonnes, out=np.full(steps, np.nan), where=tonnes > 0)})


def grade_tonnage_chart(curve: pd.DataFrame) -> str:
    fig = figure(4.8, 3.2)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(curve["cutoff"], curve["tonnes"] / 1e3, color=SIMULATED)
    ax.set_xlabel("cut-off grade")
    ax.set_ylabel("tonnes drawn at or above (kt)", color=SIMULATED)
    ax.set_ylim(bottom=0)
    right = ax.twinx()
    right.plot(curve["cutoff"], curve["mean_grade"], color="#c0392b")
    right.set_ylabel("their mean grade", color="#c0392b")
    right.spines["right"].set_visible(True)
    return png(fig)


def write_run_report(result: RunResult, tables: dict[str, pd.DataFrame], summary: pd.DataFrame, folder: Path) -> Path:
    """`report.html` in `folder` (where `mixing.png` and `recovery.png` already are)."""
    ctx = result.context
    dps = ctx.case.drawpoints.assign(id=lambda d: d["id"].astype(str))
    draw = result.draw
    shown = summary.copy()
    shown["tonnes"] = shown["tonnes"] / 1e3
    shown = shown.rename(columns={"tonnes": "kt", "mean_grade": "grade", "mean_dilution_pct": "dilution %",
                                  "hod_m": "HOD m", "pct_column": "% column", "ore_recovery_pct": "ore recovered %",
                                  "ped_pct": "PED %", "ped_shift": "PED shift", "shut_shift": "shut shift",
                                  "shut_reason": "shut-off", "hang_ups": "hang-ups"})
    shown[["PED shift", "shut shift"]] = shown[["PED shift", "shut shift"]].astype("object").where(
        shown[["PED shift", "shut shift"]].notna(), "-")
    n_shut = int(summary["shut_shift"].notna().sum())
    intro = (f"<p>{len(summary)} drawpoints, {draw['shift'].nunique():,} shifts, {summary['tonnes'].sum() / 1e3:,.1f} kt "
             f"drawn; {int(summary['ped_pct'].notna().sum())} diluted, {n_shut} shut off, "
             f"{int((summary['hang_ups'] > 0).sum())} hung up at least once. Seed {ctx.seed}.</p>")
    sections = [
        ("Drawpoints", table_html(shown, digits=2)),
        ("Footprint: PED and height of draw",
         footprint_map(summary, dps, "ped_pct", "PED (% of column)", sequential=True)
         + footprint_map(summary, dps, "hod_m", "height of draw at the end (m)", sequential=True)),
        ("Height of draw over the shifts", hod_chart(draw, summary)),
        ("Mixing chart and recovery curves (FlowSim Figs. 7 and 8)",
         png_file(folder / "mixing.png") + png_file(folder / "recovery.png")),
        ("Grade-tonnage curve of the rock drawn", grade_tonnage_chart(grade_tonnage(draw))),
    ]
    path = folder / "report.html"
    path.write_text(page(f"{ctx.case.name}: run report", sections, intro))
    return path
