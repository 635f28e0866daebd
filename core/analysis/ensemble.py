"""Monte Carlo ensembles: K independent realisations of a case, their mean and band.

The walk is random (FlowSim, "Mathematical background"), so one run is one realisation; a
comparison with a mine's recordings uses the ensemble mean and judges a difference against
the ensemble's spread, never one lucky seed. Realisation r uses `executor.realisation_seed`
(r = 0 is the case's own seed); the same seeds are used for every candidate of a calibration
(common random numbers), so candidates differ by their parameters, not by their luck.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from .executor import Executor, RunTask, SerialExecutor, TaskResult, realisation_seed, run_task

BAND = (10, 90)  # percentiles of the ensemble band


@dataclass
class Ensemble:
    """K realisations of one configuration (`overrides`) of a case."""

    case_path: str
    overrides: tuple[str, ...]
    results: list[TaskResult]

    @property
    def k(self) -> int:
        return len(self.results)

    def long(self) -> pd.DataFrame:
        """Every realisation's per-shift table, with a `realisation` column."""
        return pd.concat([r.draw.assign(realisation=i) for i, r in enumerate(self.results)], ignore_index=True)

    def summary(self) -> pd.DataFrame:
        """Per (shift, drawpoint): mean grade, dilution % and % of column over the realisations
        that drew that shift, the band (`BAND` percentiles) and how many drew it (`n_real`)."""
        df = self.long()
        g = df.groupby(["shift", "drawpoint"], sort=True)
        out = g.agg(tonnes=("tonnes", "mean"), grade=("grade", "mean"), dilution_pct=("dilution_pct", "mean"),
                    pct_column=("pct_column", "mean"), n_real=("realisation", "size"))
        lo, hi = BAND
        for col in ("grade", "dilution_pct"):
            q = g[col].quantile([lo / 100, hi / 100]).unstack()
            out[f"{col}_p{lo}"] = q[lo / 100]
            out[f"{col}_p{hi}"] = q[hi / 100]
        return out.reset_index()

    def entries(self) -> pd.DataFrame:
        """Dilution entry per realisation and drawpoint: `realisation`, `drawpoint`, `shift`,
        `ped_pct` (% of column at entry)."""
        rows = [r.entries.assign(realisation=i) for i, r in enumerate(self.results)]
        df = pd.concat(rows, ignore_index=True) if rows else pd.DataFrame()
        return df.rename(columns={"value": "ped_pct"})


def realisation_tasks(case_path: str, case_seed: int, k: int, overrides: tuple[str, ...] = (),
                      shifts: int | None = None) -> list[RunTask]:
    return [RunTask(str(case_path), realisation_seed(case_seed, r), tuple(overrides), shifts) for r in range(k)]


def run_ensemble(case_path: str, case_seed: int, k: int, executor: Executor | None = None,
                 overrides: tuple[str, ...] = (), shifts: int | None = None) -> Ensemble:
    """K realisations of the case (with `overrides`) through `executor` (default: serial)."""
    return run_ensembles(case_path, case_seed, k, [tuple(overrides)], executor, shifts)[0]


def run_ensembles(case_path: str, case_seed: int, k: int, configurations: list[tuple[str, ...]],
                  executor: Executor | None = None, shifts: int | None = None) -> list[Ensemble]:
    """One ensemble per configuration, all tasks sent to the executor at once (so a pool or a
    cluster stays busy), each configuration with the same K seeds (common random numbers)."""
    if k < 1:
        raise ValueError(f"realisations: {k}; expected 1 or more")
    executor = executor or SerialExecutor()
    tasks = [t for conf in configurations for t in realisation_tasks(case_path, case_seed, k, conf, shifts)]
    results = executor.map(run_task, tasks)
    return [Ensemble(str(case_path), tuple(conf), results[c * k:(c + 1) * k]) for c, conf in enumerate(configurations)]


def ensemble_spread(summary: pd.DataFrame, column: str) -> float:
    """Typical half-width of the ensemble band of `column` (median over rows): the Monte Carlo
    scale against which a model-data difference is judged."""
    lo, hi = BAND
    w = (summary[f"{column}_p{hi}"] - summary[f"{column}_p{lo}"]) / 2
    w = w.to_numpy(float)
    w = w[np.isfinite(w)]
    return float(np.median(w)) if len(w) else float("nan")
