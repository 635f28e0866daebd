"""The schedule is history: what a replay of recorded draw must draw, and how short it falls.

A historical schedule is a measurement: the mine drew those tonnes. A replay that cannot draw
a recorded shift (a drawpoint hung up under a cave back that lags, an opening that never
widens) does not merely lose that row's grade and dilution; it contradicts the tonnes. So the
diagnosis and the calibration compare tonnes at every recorded row: the recorded tonnes where
the mine reported them, else the schedule's (`with_scheduled_tonnes`). And a replay is
checked for the tonnes it left undrawn against the grid's own rounding (`shortfall`): the
engine draws whole cells, so a replay that follows its schedule may end owing up to about
one opening cell a drawpoint (`executor.TaskResult.rounding_t`), and no more.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from .ensemble import Ensemble


def with_scheduled_tonnes(recorded: pd.DataFrame, schedule: pd.DataFrame) -> pd.DataFrame:
    """`recorded` with `tonnes` at every row the schedule lists: the recorded tonnes where
    given, else the schedule's for that (shift, drawpoint). Rows the schedule does not list
    keep whatever tonnes they had (NaN if none)."""
    keys = ["shift", "drawpoint"]
    sched = schedule[keys + ["tonnes"]].rename(columns={"tonnes": "_scheduled"})
    out = recorded.merge(sched, on=keys, how="left", validate="many_to_one")
    given = out["tonnes"] if "tonnes" in out else pd.Series(np.nan, index=out.index)
    out["tonnes"] = given.fillna(out["_scheduled"])
    out.index = recorded.index
    return out.drop(columns="_scheduled")


def shortfall(ensemble: Ensemble) -> dict[str, Any]:
    """The tonnes the ensemble's replays were scheduled to draw and did not: per realisation
    the scheduled total less the drawn total (t, over the shifts replayed), their mean
    (`short_t`), as % of the scheduled (`short_pct`), and the grid's rounding (`rounding_t`,
    `executor.TaskResult.rounding_t`)."""
    short, scheduled = [], []
    for r in ensemble.results:
        s = float(r.draw["scheduled_tonnes"].sum())
        scheduled.append(s)
        short.append(s - float(r.draw["tonnes"].sum()))
    total = float(np.mean(scheduled)) if scheduled else 0.0
    mean = float(np.mean(short)) if short else 0.0
    rounding = float(max((r.rounding_t for r in ensemble.results), default=0.0))
    return {"short_t": round(mean, 1), "short_pct": round(100 * mean / total, 2) if total > 0 else 0.0,
            "rounding_t": round(rounding, 1), "scheduled_t": round(total, 1)}


def falls_short(candidate: dict[str, Any], baseline: dict[str, Any]) -> bool:
    """Does a replay leave undrawn more than the baseline did plus the grid's rounding? (The
    baseline may itself fall short, by the case's own shut-off rules or hang-ups: what counts
    against a candidate is what it leaves undrawn beyond that.)"""
    return candidate["short_t"] > max(0.0, baseline["short_t"]) + candidate["rounding_t"]
