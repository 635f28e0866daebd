"""The Python API that `import caveflow` offers (see `caveflow/__init__.py`): the commands'
work as functions of a `Case` and DataFrames, for notebooks and scripts. Results hold
DataFrames in the contract's columns, without caveflow's internal bookkeeping columns.
"""

from __future__ import annotations

from typing import Any

import pandas as pd

from .analysis.compare import Comparison
from .diagnosis.diagnose import Diagnosis
from .inputs.case import Case
from .inputs.tables import ROW
from .plugin.context import RunResult


def simulate(case: Case, *, seed: int | None = None, shifts: int | None = None, progress: bool = False,
             registry=None) -> RunResult:
    """Replay `case` (seed: the case's by default) for its first `shifts` shifts (all by
    default); `result.draw`, `result.events` are the contract's tables."""
    import dataclasses

    from .engine.simulate import simulate as replay
    from .inputs.tables import first_shifts

    if shifts is not None:
        case = dataclasses.replace(case, schedule=first_shifts(case.schedule, shifts))
    return replay(case, seed=seed, progress=progress, registry=registry)


def compare(case: Case, recorded: pd.DataFrame | None = None, *, realisations: int = 8, seed: int | None = None,
            workers: int | None = None) -> Comparison:
    """Measured against simulated on an ensemble of `realisations` (the `compare` command's
    work): `recorded` by default the case's recordings."""
    from .analysis.compare import compare_case
    from .analysis.ensemble import run_ensemble
    from .analysis.executor import make_executor

    recorded = _recorded(case, recorded)
    executor = make_executor(None, workers)
    try:
        ens = run_ensemble(str(case.path), case.config["seed"] if seed is None else seed, realisations, executor)
    finally:
        executor.close()
    return compare_case(ens, recorded, case)


def diagnose(case: Case, recorded: pd.DataFrame | None = None, *, workers: int | None = None,
             **options: Any) -> Diagnosis:
    """The `diagnose` command's work (`diagnosis.diagnose.diagnose`'s keywords pass through,
    e.g. realisations=, max_evaluations=): where the model and the recordings disagree, which
    left-out mechanism explains it, judged on held-out shifts."""
    from .analysis.executor import make_executor
    from .diagnosis.diagnose import diagnose as diagnosis

    recorded = _recorded(case, recorded)
    executor = make_executor(None, workers)
    try:
        return diagnosis(case, recorded, executor=executor, **options)
    finally:
        executor.close()


def _recorded(case: Case, recorded: pd.DataFrame | None) -> pd.DataFrame:
    rec = case.recorded if recorded is None else recorded
    if rec is None:
        raise ValueError(f"{case.path}: no recordings: pass recorded= or name them in the case's [tables]")
    return rec.drop(columns=[ROW], errors="ignore")
