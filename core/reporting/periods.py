"""The draw table by day, week or month, for a planning tool or a spreadsheet.

One row per period and drawpoint: the tonnes drawn and scheduled (t, sums), the mass-weighted
grade and dilution (%), and at the period's last shift the cumulative tonnes, % of column,
height of draw (m) and status. Periods come from the schedule's dates when the run has them
(calendar days, ISO weeks from Monday, calendar months); otherwise from the shift index and
the shifts of a day (day = shift // shifts_per_day, week = 7 days, and months need dates).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..inputs.periods import dated, month_start

PERIODS = ("day", "week", "month")


def check_period(period: str, has_dates: bool) -> None:
    """A ValueError with a plain message if `period` cannot be made of a run (with or without
    dates)."""
    if period not in PERIODS:
        raise ValueError(f"--period {period!r}: expected one of {', '.join(PERIODS)}")
    if period == "month" and not has_dates:
        raise ValueError("--period month needs the schedule's dates (months differ in length); "
                         "use day or week, or give the schedule a date column")


def period_keys(draw: pd.DataFrame, period: str, shifts_per_day: int) -> pd.Series:
    """Each draw row's period: its first day as a date (when the run has dates), else the
    index of the period counted from shift 0."""
    check_period(period, dated(draw))
    if dated(draw):
        d = draw["date"]
        if getattr(d.dtype, "tz", None) is not None:
            d = d.dt.tz_localize(None)  # the period of the local wall time
        day = d.dt.normalize()
        if period == "day":
            return day
        if period == "week":
            return day - pd.to_timedelta(day.dt.dayofweek, unit="D")
        return month_start(day)
    days = draw["shift"].to_numpy() // shifts_per_day
    return pd.Series(days if period == "day" else days // 7, index=draw.index)


def by_period(draw: pd.DataFrame, period: str, shifts_per_day: int) -> pd.DataFrame:
    """The draw table aggregated by `period` and drawpoint (module docstring)."""
    key = period_keys(draw, period, shifts_per_day).rename(period)
    d = draw.assign(**{period: key.to_numpy()})
    t = d["tonnes"].to_numpy(float)
    d = d.assign(_metal=t * d["grade"].fillna(0).to_numpy(), _graded=np.where(d["grade"].notna(), t, 0.0),
                 _dil=t * d["dilution_pct"].fillna(0).to_numpy(), _diluted=np.where(d["dilution_pct"].notna(), t, 0.0))
    g = d.sort_values(["drawpoint", "shift"], kind="stable").groupby([period, "drawpoint"], sort=True)
    out = g.agg(first_shift=("shift", "min"), last_shift=("shift", "max"), shifts=("shift", "size"),
                tonnes=("tonnes", "sum"), scheduled_tonnes=("scheduled_tonnes", "sum"), _metal=("_metal", "sum"),
                _graded=("_graded", "sum"), _dil=("_dil", "sum"), _diluted=("_diluted", "sum"),
                cum_tonnes=("cum_tonnes", "last"), pct_column=("pct_column", "last"), status=("status", "last"),
                **({"hod_m": ("hod_m", "last")} if "hod_m" in d else {})).reset_index()
    out["grade"] = np.divide(out["_metal"], out["_graded"], out=np.full(len(out), np.nan), where=out["_graded"] > 0)
    out["dilution_pct"] = np.divide(out["_dil"], out["_diluted"], out=np.full(len(out), np.nan),
                                    where=out["_diluted"] > 0)
    cols = [period, "drawpoint", "first_shift", "last_shift", "shifts", "tonnes", "scheduled_tonnes", "grade",
            "dilution_pct", "cum_tonnes", "pct_column", *(["hod_m"] if "hod_m" in out else []), "status"]
    return out[cols]


def write_periods(draw: pd.DataFrame, period: str, shifts_per_day: int, folder: Path) -> list[str]:
    """`draw_by_<period>.parquet` and `.csv` (a spreadsheet opens it: ISO dates, a point for
    decimals) in `folder`; returns the names written."""
    from .outputs import write_parquet

    table = by_period(draw, period, shifts_per_day)
    name = f"draw_by_{period}"
    write_parquet(table, None, folder / f"{name}.parquet")
    table.to_csv(folder / f"{name}.csv", index=False, float_format="%.6g", date_format="%Y-%m-%d")
    return [f"{name}.parquet", f"{name}.csv"]
