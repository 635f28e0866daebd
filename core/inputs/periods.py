"""Schedules as planners write them: tonnes a day, a week or a month, spread over shifts.

`[schedule] period = "day" | "week" | "month"` says each row of the schedule is a period's
tonnes for a drawpoint; they are split over the period's shifts (`shifts_per_day`, by
default 24 h over `shifts.hours`), evenly or by `profile`, the share of a day's tonnes each
shift of the day draws (it must sum to 1). The periods are counted by the `shift` column
(0, 1, 2 ... for day and week), or by the `date` column when the schedule has one (then the
first period starts shift 0, and a month has its calendar days); a month needs dates. The
replay then sees an ordinary shift schedule: shift s of period p is p's first shift + s.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..errors import CaseError
from .tables import ROW

PERIODS = ("shift", "day", "week", "month")


def dated(table: pd.DataFrame) -> bool:
    """Does every row of `table` (a schedule or a draw table) carry a date?"""
    return "date" in table and bool(table["date"].notna().all())


def month_start(days: pd.Series) -> pd.Series:
    """The first day of each day's month (days at midnight, as `Series.dt.normalize` gives)."""
    return days - pd.to_timedelta(days.dt.day - 1, unit="D")


def shifts_per_day(path: Path, config: Mapping[str, Any]) -> int:
    """The shifts of a day: `schedule.shifts_per_day`, else 24 h over `shifts.hours`."""
    given = config["schedule"]["shifts_per_day"]
    if given is None:
        per = 24.0 / float(config["shifts"]["hours"])
        if abs(per - round(per)) > 1e-9:
            raise CaseError(path, f"shifts of {config['shifts']['hours']} h do not divide a day: give "
                            "schedule.shifts_per_day", column="schedule.shifts_per_day")
        return int(round(per))
    if isinstance(given, bool) or not isinstance(given, int) or given < 1:
        raise CaseError(path, f"schedule.shifts_per_day must be a whole number >= 1, got {given!r}",
                        column="schedule.shifts_per_day")
    return given


def check_schedule_config(path: Path, config: Mapping[str, Any]) -> None:
    """`[schedule]`'s keys are sound (CaseError naming the key)."""
    s = config["schedule"]
    if s["period"] not in PERIODS:
        raise CaseError(path, f"schedule.period = {s['period']!r}; expected one of {list(PERIODS)}",
                        column="schedule.period")
    per = shifts_per_day(path, config)
    prof = s["profile"]
    if prof is not None:
        ok = isinstance(prof, list) and len(prof) == per and all(
            isinstance(v, int | float) and not isinstance(v, bool) and v >= 0 for v in prof)
        if not ok or abs(sum(prof) - 1.0) > 1e-6:
            raise CaseError(path, f"schedule.profile must give the share of a day's tonnes for each of its {per} "
                            f"shifts, each >= 0, summing to 1; got {prof!r}", column="schedule.profile")


def expand_periods(path: Path, schedule: pd.DataFrame, config: Mapping[str, Any]) -> pd.DataFrame:
    """The shift schedule of a period schedule (module docstring); a shift schedule as it is.
    Each output row keeps `_row`, the input row it came from, for error messages."""
    period = config["schedule"]["period"]
    if period == "shift":
        return schedule
    per_day = shifts_per_day(path, config)
    profile = np.asarray(config["schedule"]["profile"] or [1.0 / per_day] * per_day, float)
    has_dates = dated(schedule)
    if period == "month" and not has_dates:
        raise CaseError(path, "schedule.period = \"month\" needs a date column (the month's first day): "
                        "months differ in length", column="date")
    if has_dates:
        tz = getattr(schedule["date"].dtype, "tz", None)
        dates = schedule["date"].dt.tz_localize(None) if tz is not None else schedule["date"]  # local wall time
        day0 = dates.min().normalize()
        if period == "month":
            starts = month_start(dates.dt.normalize())
            days = dates.dt.days_in_month.to_numpy()
        else:
            starts = dates.dt.normalize()
            days = np.full(len(schedule), 1 if period == "day" else 7)
        first_day = (starts - day0).dt.days.to_numpy()
    else:
        index = schedule["shift"].to_numpy()
        days = np.full(len(schedule), 1 if period == "day" else 7)
        first_day = index * days
    n_shifts = days * per_day
    rep = np.repeat(np.arange(len(schedule)), n_shifts)
    within = np.arange(len(rep)) - np.repeat(np.cumsum(n_shifts) - n_shifts, n_shifts)
    share = profile[within % per_day] / days[rep]
    out = pd.DataFrame({"shift": np.repeat(first_day * per_day, n_shifts) + within,
                        "drawpoint": schedule["drawpoint"].to_numpy()[rep],
                        "tonnes": schedule["tonnes"].to_numpy()[rep] * share})
    if has_dates:
        local = pd.Series(starts.to_numpy()[rep]) + pd.to_timedelta(within * 24.0 / per_day, unit="h")
        out["date"] = (local.dt.tz_localize(tz, ambiguous="NaT", nonexistent="shift_forward")
                       if tz is not None else local)
    out[ROW] = schedule[ROW].to_numpy()[rep]
    out = out.sort_values(["shift", ROW], kind="stable").reset_index(drop=True)
    dup = out.duplicated(["shift", "drawpoint"]).to_numpy()
    if dup.any():
        i = int(np.flatnonzero(dup)[0])
        raise CaseError(path, f"drawpoint '{out['drawpoint'].iloc[i]}' is scheduled twice in one {period}",
                        row=int(out[ROW].iloc[i]), column="drawpoint")
    return out
