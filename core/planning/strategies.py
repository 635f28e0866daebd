"""`caveflow strategies`: shut-off and draw strategies side by side, with common random numbers.

A study file (TOML) lists strategies; each is a shut-off rule and a draw rule applied to the
case's own schedule::

    reference = "cutoff 0.6"        # the strategy the others are compared with (default: the first)
    realisations = 8                # K per strategy (default 8)

    [economics]                     # for every strategy's value, and the economic shut-off
    metal_price = 8000              # $ per t of metal
    metallurgical_recovery = 0.85   # share of the drawn metal the plant recovers
    cost_per_t = 20                 # $ per t drawn (mining, haulage, processing)
    metal_per_grade_unit = 0.01     # t of metal per t of rock per grade unit (0.01 for % Cu)

    [[strategy]]
    name = "cutoff 0.6"
    shut_off = { cutoff_grade = 0.6, window_shifts = 9 }

    [[strategy]]
    name = "even draw, 40 % dilution"
    shut_off = { dilution_limit_pct = 40, window_shifts = 9 }
    draw = { mode = "even", height_tolerance_m = 2 }

A strategy's `shut_off` replaces the case's shut-off rules (keys it leaves out are off, or the
case's values for `window_shifts` and `min_pct_column`); `draw` is a mode name or a
`[draw_control]` table (see `draw_control`). Keys are those of case.toml.

Every strategy runs the same K seeds (common random numbers): realisation r of one strategy
and of another see the same random streams, so their difference is the strategies', not
luck's. The paired difference to the reference has a Student-t 95 % interval over the K
pairs; its variance is reported beside var(a) + var(b), the variance the difference would
have with independent seeds.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..analysis.executor import (
    Executor,
    RunTask,
    SerialExecutor,
    TaskResult,
    realisation_seed,
    run_task,
)
from ..engine.draw_control import MODES
from ..engine.shutoff import shift_value
from ..errors import CaseError
from ..inputs.case import DEFAULTS, load_case

SHUT_OFF_RULES = ("cutoff_grade", "dilution_limit_pct", "max_pct_column", "economic")
SHUT_OFF_KEYS = set(DEFAULTS["shut_off"])
DRAW_KEYS = set(DEFAULTS["draw_control"])
ECONOMIC_KEYS = set(DEFAULTS["economics"])
# per realisation: name, unit, what it is
METRICS = {
    "tonnes_t": ("t", "tonnes drawn"),
    "metal_t": ("t", "metal drawn (before the plant's recovery)"),
    "grade": ("grade units", "mean grade drawn"),
    "dilution_pct": ("%", "dilution: dilution tonnes over tonnes drawn"),
    "metal_recovery_pct": ("%", "in-situ metal of the drawpoints' columns drawn"),
    "ore_recovery_pct": ("%", "in-situ ore tonnes of the drawpoints' columns drawn"),
    "dilution_at_shutoff_pct": ("%", "mean dilution at shut-off, over the rule's window of shifts of draw"),
    "life_shifts": ("shifts", "mean drawpoint life: first to last shift drawn"),
    "drawpoints_shut": ("", "drawpoints shut by the rule"),
    "value_musd": ("M$", "value: recovered metal at the price less the cost of every tonne drawn"),
}


@dataclass
class Strategy:
    """One strategy: its name, its case overrides and a one-line description of its rules."""

    name: str
    overrides: tuple[str, ...]  # `section.key=value` for load_case
    description: str


@dataclass
class Study:
    """A strategies file read against a case."""

    strategies: list[Strategy]
    reference: str
    realisations: int
    economics: dict[str, float]
    path: Path  # the strategies file


def _value(v: Any) -> str:
    """A TOML value as an override's right-hand side."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace('"', '\\"') + '"'
    return repr(v)


def read_study(path: str | Path, case_config: dict) -> Study:
    """The study file at `path` against the case's resolved configuration."""
    path = Path(path)
    if not path.is_file():
        raise CaseError(path, "no such strategies file (expected a TOML file with [[strategy]] tables)")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise CaseError(path, f"not valid TOML: {exc}") from exc
    unknown = set(raw) - {"reference", "realisations", "economics", "strategy"}
    if unknown:
        raise CaseError(path, f"unknown key(s) {sorted(unknown)}; known: economics, realisations, reference, "
                        "strategy", column=sorted(unknown)[0])
    items = raw.get("strategy")
    if not isinstance(items, list) or not items:
        raise CaseError(path, "no strategies: add [[strategy]] tables, each with a name and a shut_off rule",
                        column="strategy")
    economics = dict(case_config["economics"])
    given = raw.get("economics", {})
    if not isinstance(given, dict) or set(given) - ECONOMIC_KEYS:
        raise CaseError(path, f"[economics] keys must be among {sorted(ECONOMIC_KEYS)}", column="economics")
    economics.update(given)
    econ_overrides = tuple(f"economics.{k}={_value(v)}" for k, v in sorted(economics.items()))
    strategies: list[Strategy] = []
    for n, item in enumerate(items, 1):
        where = f"strategy {n}"
        if not isinstance(item, dict) or not isinstance(item.get("name"), str) or not item["name"].strip():
            raise CaseError(path, f"{where}: needs a name", column=f"strategy[{n}].name")
        name = item["name"].strip()
        if name in {s.name for s in strategies}:
            raise CaseError(path, f"{where}: the name '{name}' is used twice", column=f"strategy[{n}].name")
        extra = set(item) - {"name", "shut_off", "draw"}
        if extra:
            raise CaseError(path, f"{where} ('{name}'): unknown key(s) {sorted(extra)}; known: name, shut_off, draw",
                            column=f"strategy[{n}].{sorted(extra)[0]}")
        shut = item.get("shut_off", {})
        if not isinstance(shut, dict) or set(shut) - SHUT_OFF_KEYS:
            raise CaseError(path, f"{where} ('{name}'): shut_off keys must be among {sorted(SHUT_OFF_KEYS)}",
                            column=f"strategy[{n}].shut_off")
        draw = item.get("draw", {"mode": "scheduled"})
        if isinstance(draw, str):
            draw = {"mode": draw}
        if not isinstance(draw, dict) or set(draw) - DRAW_KEYS:
            raise CaseError(path, f"{where} ('{name}'): draw must be a mode name or a table with keys among "
                            f"{sorted(DRAW_KEYS)}", column=f"strategy[{n}].draw")
        if draw.get("mode", "scheduled") not in MODES:
            raise CaseError(path, f"{where} ('{name}'): draw mode {draw['mode']!r}; expected one of {list(MODES)}",
                            column=f"strategy[{n}].draw")
        rules = {k: shut.get(k, False if k == "economic" else None) for k in SHUT_OFF_RULES}
        over = [f"shut_off.{k}={'none' if v is None else _value(v)}" for k, v in rules.items()]
        over += [f"shut_off.{k}={_value(v)}" for k, v in shut.items() if k not in SHUT_OFF_RULES]
        draw = {"mode": "scheduled", **draw}
        over += [f"draw_control.{k}={_value(v)}" for k, v in draw.items()]
        described = ", ".join(f"{k} {_value(v)}" for k, v in shut.items()) or "no shut-off"
        strategies.append(Strategy(name, tuple(over) + econ_overrides, f"{described}; draw {draw['mode']}"))
    reference = raw.get("reference", strategies[0].name)
    if reference not in {s.name for s in strategies}:
        raise CaseError(path, f"reference '{reference}' is not one of the strategies' names", column="reference")
    k = raw.get("realisations", 8)
    if isinstance(k, bool) or not isinstance(k, int) or k < 2:
        raise CaseError(path, f"realisations = {k!r}: expected a whole number >= 2 (intervals need pairs)",
                        column="realisations")
    return Study(strategies, reference, k, economics, path)


def realisation_metrics(result: TaskResult, economics: dict) -> dict[str, float]:
    """One realisation's figures (`METRICS`) from its per-shift table and recovery."""
    d = result.draw
    t = d["tonnes"].to_numpy(float)
    g = np.nan_to_num(d["grade"].to_numpy(float))
    dil = np.nan_to_num(d["dilution_pct"].to_numpy(float))
    tonnes = float(t.sum())
    metal_units = float(t @ g)
    drawn = d[d["tonnes"] > 0]
    life = drawn.groupby("drawpoint")["shift"].agg(lambda s: s.max() - s.min() + 1)
    rec = result.recovery or {}
    return {
        "tonnes_t": tonnes,
        "metal_t": metal_units * economics["metal_per_grade_unit"],
        "grade": metal_units / tonnes if tonnes > 0 else math.nan,
        "dilution_pct": float(t @ dil) / tonnes if tonnes > 0 else math.nan,
        "metal_recovery_pct": rec.get("metal_recovery_pct", math.nan),
        "ore_recovery_pct": rec.get("ore_recovery_pct", math.nan),
        "dilution_at_shutoff_pct": rec.get("dilution_at_shutoff_pct", math.nan),
        "life_shifts": float(life.mean()) if len(life) else math.nan,
        "drawpoints_shut": float(rec.get("drawpoints_shut", 0)),
        "value_musd": float(shift_value(t, t * g, economics).sum()) / 1e6,
    }


def t95(dof: int) -> float:
    """Two-sided 95 % Student-t quantile for `dof` degrees of freedom."""
    from scipy.stats import t

    return float(t.ppf(0.975, dof))


def study_tasks(case_path: str, case_seed: int, study: Study, independent: bool = False) -> list[RunTask]:
    """K tasks per strategy, in strategy order. Common random numbers: realisation r has the
    same seed in every strategy; `independent` gives each strategy seeds of its own (to
    measure what common random numbers save)."""
    tasks = []
    for n, s in enumerate(study.strategies):
        base = case_seed + (n * 7_919 if independent else 0)
        tasks += [RunTask(case_path, realisation_seed(base, r), s.overrides, recovery=True)
                  for r in range(study.realisations)]
    return tasks


def run_study(case_path: str | Path, study: Study, executor: Executor | None = None,
              independent: bool = False, seed: int | None = None) -> pd.DataFrame:
    """Per strategy and realisation, the figures of `METRICS` (one row each). `seed`: of the
    first realisation (default: the case's)."""
    for n, s in enumerate(study.strategies, 1):  # every strategy's case must load before any run starts
        try:
            case = load_case(case_path, list(s.overrides))
        except CaseError as exc:
            raise CaseError(study.path, f"strategy {n} ('{s.name}'): {exc.message}",
                            column=f"strategy[{n}]: {exc.column}" if exc.column else f"strategy[{n}]") from exc
    executor = executor or SerialExecutor()
    seed = int(case.config["seed"] if seed is None else seed)
    tasks = study_tasks(str(case_path), seed, study, independent)
    results = executor.map(run_task, tasks)
    rows = []
    for n, res in enumerate(results):
        s = study.strategies[n // study.realisations]
        rows.append({"strategy": s.name, "realisation": n % study.realisations, "seed": res.task.seed,
                     **realisation_metrics(res, study.economics)})
    return pd.DataFrame(rows)


def summarise(runs: pd.DataFrame, study: Study) -> pd.DataFrame:
    """Per strategy and metric: mean, 10th and 90th percentiles over the realisations, and
    the paired difference to the reference with its 95 % interval; `var_paired` is the
    variance of the paired differences, `var_independent` var(a) + var(b)."""
    ref = runs[runs["strategy"] == study.reference].set_index("realisation")
    out = []
    k = study.realisations
    for s in study.strategies:
        mine = runs[runs["strategy"] == s.name].set_index("realisation")
        for metric in METRICS:
            a, b = mine[metric], ref[metric].reindex(mine.index)
            diff = (a - b).to_numpy(float)
            ok = np.isfinite(diff)
            mean_d = float(diff[ok].mean()) if ok.any() else math.nan
            var_p = float(np.var(diff[ok], ddof=1)) if ok.sum() > 1 else math.nan
            var_i = float(a.var(ddof=1) + b.var(ddof=1)) if k > 1 else math.nan
            half = t95(int(ok.sum()) - 1) * math.sqrt(var_p / ok.sum()) if ok.sum() > 1 else math.nan
            out.append({"strategy": s.name, "description": s.description, "metric": metric,
                        "unit": METRICS[metric][0], "mean": float(a.mean()), "p10": float(a.quantile(0.1)),
                        "p90": float(a.quantile(0.9)), "diff_to_reference": mean_d,
                        "ci95_low": mean_d - half, "ci95_high": mean_d + half,
                        "significant": bool(s.name != study.reference and np.isfinite(half)
                                            and (mean_d - half > 0 or mean_d + half < 0)),
                        "var_paired": var_p, "var_independent": var_i})
    return pd.DataFrame(out)


def wide(summary: pd.DataFrame, metrics: list[str]) -> pd.DataFrame:
    """One row per strategy: the mean of each metric, with the difference to the reference
    and its 95 % interval for the value and the metal recovery."""
    rows = []
    for name, g in summary.groupby("strategy", sort=False):
        g = g.set_index("metric")
        row: dict[str, Any] = {"strategy": name}
        for m in metrics:
            row[m] = g.loc[m, "mean"]
        for m in ("value_musd", "metal_recovery_pct"):
            row[f"d_{m}"] = g.loc[m, "diff_to_reference"]
            row[f"d_{m}_ci95"] = 0.5 * (g.loc[m, "ci95_high"] - g.loc[m, "ci95_low"])
        rows.append(row)
    return pd.DataFrame(rows)
