"""Calibration: fit the base model's parameters to a mine's recordings, judged on shifts it
did not see.

* What is fitted (`fittable_parameters`): the flow exponent n (`flow.n`, FlowSim eqs. 2-4), the
  broken density (`grid.default_density`, the swell of the caved rock: it sets the tonnes a
  cell holds), and every parameter a rule set in use declares `fittable` (FlowSim's
  arching threshold, the repose angle of surface flow, and plugins' own), over the range
  the rule says the case can tell apart (`RuleSet.fit_range`: by default its declared
  bounds). `--params` picks some of them.
* Split (`split_recorded`), by default in time: the recorded shifts up to the `fit_fraction`
  quantile are the calibration period, the later ones are held out; or (`hold_out="drawpoint"`)
  each drawpoint's own later shifts are held out. Candidates are replayed only up to the last
  shift of a calibration row.
* The objective (`compare.misfit`): grade RMSE and dilution RMSE over the calibration
  shifts, each divided by the measured values' standard deviation, and tonnes RMSE over the
  mean tonnes (the recorded tonnes, else the schedule's: `drawn`, so a replay that stops
  drawing pays for every row it leaves undrawn), of the ensemble mean of K realisations. Every candidate uses the same K seeds (common random numbers), so two
  candidates differ by their parameters, not by their luck, and the noise of the objective
  is a smooth function of the parameters rather than a fresh draw per evaluation.
* The search: CMA-ES (`cma`, Hansen's maintained implementation), on parameters scaled to
  [0, 1] within their bounds, a population at a time through the executor (local processes
  or Dask); integer parameters are rounded, and equal candidates are replayed once. One
  parameter alone is searched on nested grids of 8 points (each round within a grid step of
  the best), also a round at a time. The diagnosis polishes a fit of two or more
  parameters with a compass search (`compass_search`) after CMA-ES; asked to (`reselect`),
  it then keeps the best of its few best evaluations re-evaluated on fresh realisations
  (`reselect_elite`).
* Reported: the parameters before and after, and the error before and after on the
  calibration shifts and on the held-out shifts (full replays of the base and the fitted
  model). The fitted values are written as a `case.toml` fragment.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from ..inputs.case import Case
from .compare import _rmse, align, measured_scales, misfit
from .drawn import with_scheduled_tonnes
from .ensemble import Ensemble, run_ensembles
from .executor import Executor, SerialExecutor

if TYPE_CHECKING:
    from .alike import AlikeReplays


@dataclass(frozen=True)
class FitParameter:
    key: str           # the case.toml key, e.g. rules.arching.threshold
    lower: float
    upper: float
    value: float       # the case's value
    integer: bool = False
    log: bool = False  # searched on the logarithm of the value (`DiagnosisHints.log_scale`)

    def from_unit(self, u: float) -> float:
        u = float(np.clip(u, 0.0, 1.0))
        if self.log:
            v = float(np.exp(np.log(self.lower) + u * (np.log(self.upper) - np.log(self.lower))))
        else:
            v = self.lower + u * (self.upper - self.lower)
        return float(round(v)) if self.integer else round(v, 4)

    def to_unit(self, v: float) -> float:
        if self.log:
            return float((np.log(v) - np.log(self.lower)) / (np.log(self.upper) - np.log(self.lower)))
        return (v - self.lower) / (self.upper - self.lower)


def fittable_parameters(case: Case, registry, wanted: list[str] | None = None) -> list[FitParameter]:
    """The parameters calibration may vary for `case` (see the module docstring)."""
    from ..engine.simulate import instantiate_rules

    n = float(case.config["flow"]["n"])
    rho = float(case.config["grid"]["default_density"])
    out = [FitParameter("flow.n", 1.0, 4.0, n), FitParameter("grid.default_density", round(0.8 * rho, 3),
                                                             round(1.2 * rho, 3), rho)]
    for rule in instantiate_rules(case, registry):
        for p in type(rule).parameters:
            if p.fittable:
                span = type(rule).fit_range(case, p)
                if span is None:
                    continue  # the case cannot tell its values apart: nothing to fit
                lo, hi = span
                out.append(FitParameter(f"rules.{rule.name}.{p.name}", lo, hi, float(rule.values[p.name]),
                                        p.integer))
    if wanted:
        known = {p.key: p for p in out}
        short = {p.key.split(".")[-1]: p for p in out}
        chosen = []
        for w in wanted:
            p = known.get(w) or short.get(w)
            if p is None:
                raise ValueError(f"cannot fit '{w}': fittable here are {', '.join(known)}")
            chosen.append(p)
        return chosen
    return [p for p in out if p.key != "grid.default_density"]  # density only when asked: it is usually measured


def overrides_for(params: list[FitParameter], values: list[float]) -> tuple[str, ...]:
    return tuple(f"{p.key}={int(v) if p.integer else v}" for p, v in zip(params, values, strict=True))


def split_shifts(recorded: pd.DataFrame, fit_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """(calibration shifts, held-out shifts) of the recordings, split in time."""
    shifts = np.sort(recorded["shift"].unique())
    if len(shifts) < 4:
        raise ValueError(f"{len(shifts)} recorded shifts: too few to hold some out")
    cut = shifts[min(len(shifts) - 2, max(1, int(round(fit_fraction * len(shifts))) - 1))]
    return shifts[shifts <= cut], shifts[shifts > cut]


HOLD_OUT = ("time", "drawpoint")  # how `split_recorded` holds recorded rows out


@dataclass(frozen=True)
class Split:
    """Which recorded rows calibrate and which are held out: a row of drawpoint d at shift s
    is held out when s > cut(d) (`split_recorded`). `by`: "time" (one cut for every drawpoint)
    or "drawpoint" (each drawpoint's own); `cuts`: the cut of each recorded drawpoint, the
    last shift of its calibration rows; `fit_fraction`: the share of recorded shifts that
    calibrate (of all of them in time, of each drawpoint's by drawpoint)."""

    by: str
    cuts: dict[str, int]
    fit_fraction: float
    first_held: int | None = None  # with a split in time, the first held-out shift

    def held(self, rows: pd.DataFrame) -> np.ndarray:
        """Boolean, per row of `rows` (columns shift, drawpoint): held out?"""
        cut = rows["drawpoint"].astype(str).map(self.cuts)
        # a drawpoint the split never saw (no recorded row) has nothing to hold out
        return (rows["shift"].to_numpy() > cut.fillna(np.inf).to_numpy(float))

    def calibration(self, rows: pd.DataFrame) -> pd.DataFrame:
        return rows[~self.held(rows)]

    def held_out(self, rows: pd.DataFrame) -> pd.DataFrame:
        return rows[self.held(rows)]

    @property
    def fit_until(self) -> int:
        """The last shift of any calibration row: calibration replays need go no further."""
        return max(self.cuts.values())

    def text(self) -> str:
        """The held-out shifts, in words."""
        share = f"{100 * (1 - self.fit_fraction):.0f} %"
        if self.by == "time":
            return f"the shifts after {self.fit_until} (the last {share} of the recorded shifts)"
        return f"each drawpoint's last {share} of its recorded shifts"


def split_recorded(recorded: pd.DataFrame, fit_fraction: float, by: str = "time") -> Split:
    """Split the recorded rows into calibration and held-out rows (`Split`).

    `by="time"`: the recorded shifts up to the `fit_fraction` quantile calibrate, the later
    ones are held out (`split_shifts`): a forecast, as a mine judges a model on the months
    after it was fitted. On a sector whose drawpoints close before the record ends, the late
    shifts hold few drawpoints and few rows.
    `by="drawpoint"`: each drawpoint's recorded shifts up to its own `fit_fraction` quantile
    calibrate and its later ones are held out, so every drawpoint recorded on 3 or more
    shifts is judged on the upper part of its column, the part a planner forecasts (a
    drawpoint recorded on fewer shifts only calibrates). Calibration replays then run
    almost to the record's end."""
    if by not in HOLD_OUT:
        raise ValueError(f"hold-out {by!r}: expected one of {', '.join(HOLD_OUT)}")
    if not 0 < fit_fraction < 1:
        raise ValueError(f"fit fraction {fit_fraction}: expected a number between 0 and 1")
    ids = recorded["drawpoint"].astype(str)
    if by == "time":
        fit, held = split_shifts(recorded, fit_fraction)
        return Split("time", {d: int(fit[-1]) for d in ids.unique()}, fit_fraction, int(held[0]))
    cuts = {}
    for d, s in recorded["shift"].groupby(ids):
        s = np.sort(s.unique())
        cuts[d] = int(s[-1] if len(s) < 3 else s[min(len(s) - 2, max(0, int(round(fit_fraction * len(s))) - 1))])
    split = Split("drawpoint", cuts, fit_fraction)
    if not split.held(recorded).any():
        raise ValueError("no drawpoint is recorded on 3 or more shifts: too few to hold some out")
    return split


@dataclass
class Calibration:
    parameters: list[FitParameter]
    fitted: list[float]
    calibration: dict[str, dict[str, float]]   # before/after: misfit, grade_rmse, dilution_rmse
    holdout: dict[str, dict[str, float]]
    evaluations: int
    split: Split                               # which recorded rows calibrated, which were held out
    history: list[dict[str, Any]] = field(default_factory=list)

    def fragment(self) -> str:
        """The case.toml lines that set the fitted values."""
        sections: dict[str, list[str]] = {}
        for p, v in zip(self.parameters, self.fitted, strict=True):
            section, key = p.key.rsplit(".", 1)
            sections.setdefault(section, []).append(f"{key} = {int(v) if p.integer else v}")
        lines = ["# fitted by caveflow calibrate (held-out error in calibration.json)"]
        for s, kv in sections.items():
            lines += ["", f"[{s}]"] + kv
        return "\n".join(lines) + "\n"


def errors_of(ensemble: Ensemble, rows: pd.DataFrame, scales: dict[str, float]) -> dict[str, float]:
    """The misfit and the RMSEs of `ensemble` on the recorded `rows` (`compare.misfit`)."""
    aligned, _ = align(ensemble.summary(), rows)
    out = {"misfit": misfit(aligned, scales)}
    for name, sim, meas in (("grade_rmse", "grade_simulated", "grade_measured"),
                            ("dilution_rmse", "dilution_simulated", "dilution_measured"),
                            ("tonnes_rmse", "tonnes_simulated", "tonnes_measured")):
        if meas in aligned:
            v = _rmse(aligned[sim], aligned[meas])
            out[name] = v if np.isfinite(v) else None  # JSON has no NaN
    out["rows"] = int(len(aligned))
    return out


def halton(dims: int, count: int) -> np.ndarray:
    """The first `count` points of the Halton sequence in `dims` dimensions (bases 2, 3, 5,
    ...; scipy's, unscrambled, from its second point): a deterministic spread over the unit
    cube, (count, dims). In one dimension 1/2, 1/4, 3/4, 1/8, ..."""
    from scipy.stats import qmc

    h = qmc.Halton(d=dims, scramble=False)
    h.fast_forward(1)  # the first point is the corner 0
    return h.random(count)


def search(case_path: str, seed: int, realisations: int, executor: Executor, params: list[FitParameter],
           objective, *, n_shifts: int | None = None, base_overrides: tuple[str, ...] = (),
           max_evaluations: int = 60, popsize: int | None = None, start: list[float] | None = None,
           sigma: float = 0.3, smooth: bool = False, polish_evaluations: int = 0, polish_min_gain: float = 0.0,
           reselect: int = 0, reselect_realisations: int = 0, alike: AlikeReplays | None = None,
           log=None) -> tuple[list[float], float, list[dict[str, Any]]]:
    """Minimise `objective(ensemble)` over `params` (see the module docstring for the
    search), each candidate an ensemble of `realisations` replays of the first `n_shifts`
    shifts with the same seeds; returns (best values, best objective, history). The start
    (default: the parameters' values) is evaluated first. `sigma`: CMA-ES's first step, in
    units of each parameter's range (the diagnosis passes each rule's hinted `step`).
    With `smooth`, the values returned are the minimum of a quadratic fitted to the
    evaluations (`surface_minimum`), replayed once more for their objective, where the
    quadratic fits well enough and that replay is no worse than the least evaluation, or is
    better than it on fresh realisations (`reselect_elite`; `reselect_realisations`, else
    twice `realisations`). With `polish_evaluations` (two or more parameters), the
    values found are then polished by a compass search (`compass_search`) of that many
    more evaluations, a move kept only where it lowers the objective by more than
    `polish_min_gain`. With `reselect` (2 or more) and `reselect_realisations`, the values
    returned are chosen among the `reselect` best configurations evaluated (and the values
    found) by their objective on that many fresh realisations (`reselect_elite`); the
    objective returned is still the one on the search's own realisations. With `alike` (the
    same case, seed, shifts, executor and objective), a configuration that replays as one
    evaluated before is not replayed again (`alike.AlikeReplays`): the same search, the
    history's `realisations` 0 for it."""
    import cma

    cache: dict[tuple[str, ...], float] = {}
    history: list[dict[str, Any]] = []
    start = [p.value for p in params] if start is None else start

    def evaluate(candidates: list[list[float]]) -> list[float]:
        confs = [tuple(base_overrides) + overrides_for(params, c) for c in candidates]
        todo = list(dict.fromkeys(c for c in confs if c not in cache))
        if todo:
            if alike is not None:
                done = alike.evaluate(todo, realisations)
            else:
                ensembles = run_ensembles(case_path, seed, realisations, list(todo), executor, n_shifts)
                done = [(float(objective(ens)), True) for ens in ensembles]
            for conf, (value, replayed) in zip(todo, done, strict=True):
                cache[conf] = value
                history.append({"overrides": list(conf[len(base_overrides):]), "objective": value,
                                "realisations": realisations if replayed else 0})
                if log:
                    log(f"  {' '.join(conf[len(base_overrides):])}: {value:.4f}"
                        + ("" if replayed else " (replays as one before)"))
        return [cache[c] for c in confs]

    evaluate([start])
    if len(params) == 1:
        # one parameter: nested grids (cma 4.6 fails on one bounded dimension, and a grid
        # is as good here): 8 points over the range, then 8 within a step of the best, ...
        (p,) = params
        lo, hi = 0.0, 1.0
        while len(cache) < max_evaluations:
            us = np.linspace(lo, hi, 8)
            fs = evaluate([[p.from_unit(u)] for u in us])
            best = int(np.argmin(fs))
            step = (hi - lo) / 7
            lo, hi = max(0.0, us[best] - step), min(1.0, us[best] + step)
            if step * (p.upper - p.lower) < (1.0 if p.integer else 1e-3 * (p.upper - p.lower)):
                break
    elif params:
        x0 = [p.to_unit(v) for p, v in zip(params, start, strict=True)]
        opts = {"bounds": [0.0, 1.0], "seed": 12345, "verbose": -9, "maxfevals": max_evaluations,
                "tolfun": 1e-4, "tolx": 1e-3}
        if popsize:
            opts["popsize"] = popsize
        es = cma.CMAEvolutionStrategy(x0, sigma, opts)
        while not es.stop() and len(cache) < max_evaluations:
            xs = es.ask()
            values = [[p.from_unit(u) for p, u in zip(params, x, strict=True)] for x in xs]
            es.tell(xs, evaluate(values))

    def values_of(conf: tuple[str, ...]) -> list[float]:
        return [float(kv.split("=", 1)[1]) for kv in conf[len(base_overrides):]]

    best_conf = min(cache, key=cache.get)
    found, f_found = values_of(best_conf), cache[best_conf]
    if smooth and params:
        xs = [[p.to_unit(v) for p, v in zip(params, values_of(conf), strict=True)] for conf in cache]
        surface = surface_minimum(np.array(xs), np.array(list(cache.values())))
        if surface is not None:
            u, spread = surface
            values = [p.from_unit(x) for p, x in zip(params, u, strict=True)]
            (f,) = evaluate([values])
            least = cache[best_conf]
            # the surface's minimum, with its own replay's objective: not the least of many
            # noisy evaluations, which is biased low (the winner's curse). Where its replay is
            # worse than the least, the two are told apart on fresh realisations, as long as
            # it is within twice the surface's scatter (beyond, the objective is not a bowl
            # there: a step, a cliff, and the least is kept). On a cliff the scatter itself
            # is large, so the scatter alone must not decide.
            surface_conf = tuple(base_overrides) + overrides_for(params, values)
            if f <= least or surface_conf == best_conf:
                found, f_found = values, f
                if log:
                    log(f"  the fitted surface's minimum: {f:.4f} (least evaluated {least:.4f})")
            elif f <= least + 2 * spread:
                judges = reselect_realisations or 2 * realisations
                fresh = reselect_elite(case_path, seed, judges, executor, [surface_conf, best_conf], objective,
                                       n_shifts, log=log)
                history += [{"overrides": list(c[len(base_overrides):]), "objective": g, "realisations": judges,
                             "reselect": True} for c, g in zip((surface_conf, best_conf), fresh, strict=True)]
                if fresh[0] <= fresh[1]:
                    found, f_found = values, f
                if log:
                    log(f"  the fitted surface's minimum {f:.4f} against the least evaluated {least:.4f}: "
                        f"{'the surface' if fresh[0] <= fresh[1] else 'the least'} kept on {judges} fresh realisations")
            elif log:
                log(f"  the fitted surface's minimum replayed at {f:.4f}, worse than the least evaluated "
                    f"{least:.4f} by more than twice its scatter ({spread:.4f}): kept the least")
        elif log:
            log("  no quadratic surface fits the evaluations (R^2 < 0.5): kept the least evaluated")
    if polish_evaluations > 0 and len(params) > 1:
        found, f_found = compass_search(params, evaluate, found, f_found, budget=polish_evaluations,
                                        step=sigma / 2, min_gain=polish_min_gain, log=log)
    if reselect > 1 and reselect_realisations > 0 and len(cache) > 1:
        # every value `found` can hold was evaluated, so its configuration is a cache key
        found_conf = tuple(base_overrides) + overrides_for(params, found)
        # one configuration per objective value: values that give the same objective on K
        # replays give the same replays (a width cap between two rings of cells, an integer
        # rounded alike), and re-evaluating one of them is enough
        elite: list[tuple[str, ...]] = []
        for conf in [found_conf] + sorted(cache, key=cache.get):
            if all(abs(cache[conf] - cache[e]) > 1e-9 for e in elite):
                elite.append(conf)
                if len(elite) == reselect:
                    break
        fresh = reselect_elite(case_path, seed, reselect_realisations, executor, elite, objective, n_shifts, log=log)
        history += [{"overrides": list(c[len(base_overrides):]), "objective": f, "realisations": reselect_realisations,
                     "reselect": True} for c, f in zip(elite, fresh, strict=True)]
        pick = elite[int(np.argmin(fresh))]
        found, f_found = values_of(pick), cache[pick]
    return found, f_found, history


# the fresh realisations of `reselect_elite` start from the case seed plus this: a set
# disjoint from the search's own (case seed + 0) and from the confusion benchmark's
# independent judge (+ 1, `proving.EVAL_SEED_OFFSET`)
RESELECT_SEED_OFFSET = 2


def reselect_elite(case_path: str, seed: int, realisations: int, executor: Executor, elite: list[tuple[str, ...]],
                   objective, n_shifts: int | None, *, log=None) -> list[float]:
    """The `objective` of each configuration of `elite` (override tuples) on `realisations`
    replays with seeds the search never used (from the case seed plus
    `RESELECT_SEED_OFFSET`): `search` keeps the least (the first, its incumbent, on a tie).

    A search on K realisations with common random numbers minimises one fixed, rough function
    of the parameters: a walk rerouted by a small change of a parameter is a new draw of its
    noise, and the least of many evaluations is biased low by that noise (the winner's curse;
    re-evaluating the best candidates on fresh samples is the standard remedy in noisy
    optimisation, e.g. Jin & Branke 2005, IEEE Trans. Evol. Comput. 9(3)). For a weak effect
    the noise is as large as the differences the fit looks for: worn-brow rates over a
    factor of three can score in no order on the fit's few realisations while fresh ones
    tell the true rate from the fitted (docs/notes/diagnosis.md)."""
    fresh = [float(objective(e)) for e in
             run_ensembles(case_path, seed + RESELECT_SEED_OFFSET, realisations, elite, executor, n_shifts)]
    if log:
        log(f"  re-selected on {realisations} fresh realisations: "
            + ", ".join(f"{f:.1f}" for f in fresh) + f" -> #{int(np.argmin(fresh)) + 1} of {len(elite)}")
    return fresh


def compass_search(params: list[FitParameter], evaluate, start: list[float], f_start: float, *, budget: int,
                   step: float, min_gain: float = 0.0, log=None) -> tuple[list[float], float]:
    """Polish `start` by a compass search (Kolda, Lewis & Torczon 2003, SIAM Review 45(3);
    Hooke & Jeeves 1961): the 2d points a `step` (in units of each parameter's range) either
    side of the current one along each axis are replayed together; the best is taken if it
    gains more than `min_gain`, else the step is halved; until `budget` new evaluations are
    spent or the step is under 0.01.

    CMA-ES's first steps are a share of each range, and its 12 or so evaluations rarely land
    in a narrow valley: cave direction's deviance falls in one of rate and back height,
    rising steeply a step of 0.15 away from the best probe. With common
    random numbers the objective is one fixed function of the parameters, so a descent along
    the axes is sound there; `evaluate` (the search's, with its cache) returns one objective
    per list of values."""
    x = np.array([p.to_unit(v) for p, v in zip(params, start, strict=True)])
    fx, spent = float(f_start), 0
    while spent + 2 * len(params) <= budget and step >= 0.01:
        moves = []
        for i in range(len(params)):
            for sign in (1.0, -1.0):
                y = x.copy()
                y[i] = min(1.0, max(0.0, y[i] + sign * step))
                if not np.array_equal(y, x):
                    moves.append(y)
        fs = evaluate([[p.from_unit(u) for p, u in zip(params, y, strict=True)] for y in moves])
        spent += len(moves)
        best = int(np.argmin(fs))
        if fx - fs[best] > min_gain:
            x, fx = moves[best], float(fs[best])
            if log:
                log(f"  compass step {step:.3f}: {fx:.4f}")
        else:
            step /= 2
    return [p.from_unit(u) for p, u in zip(params, x, strict=True)], fx


def surface_minimum(x: np.ndarray, f: np.ndarray, *, min_r2: float = 0.5) -> tuple[np.ndarray, float] | None:
    """The minimum over the unit box of a quadratic fitted by least squares to the evaluations
    nearest the least one (x in unit coordinates, (n, d); f their objective), and the
    standard deviation of the fit's residuals; None when there are fewer than two points
    more than coefficients or the quadratic explains less than `min_r2` of their variance.

    The objective of a stochastic replay is rough: with common random numbers a small change
    of a parameter still reroutes the walk, and the objective moves by up to a third of a
    mechanism's effect between neighbouring values (brow wear: 212-240 at rates 0.05 m/kt
    apart, 282 without it). The least of the evaluations then picks noise; a fitted surface
    averages it (a response surface, Box & Wilson 1951)."""
    n, d = x.shape
    n_coef = 1 + d + d * (d + 1) // 2
    if n < n_coef + 2:
        return None
    # the points nearest the least evaluation (a quadratic is a local model; a nested grid or
    # an evolution strategy's cloud puts most of its points there anyway)
    near = np.argsort(np.linalg.norm(x - x[np.argmin(f)], axis=1), kind="stable")[:max(n_coef + 2, 3 * n_coef)]
    x, f = x[near], f[near]

    def design(z: np.ndarray) -> np.ndarray:
        cols = [np.ones(len(z))] + [z[:, i] for i in range(d)]
        cols += [z[:, i] * z[:, j] for i in range(d) for j in range(i, d)]
        return np.stack(cols, axis=1)

    a, y = design(x), f
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    resid = y - a @ coef
    if np.var(y) <= 0 or 1 - np.var(resid) / np.var(y) < min_r2:
        return None
    # the minimum over the box, searched on a dense spread of points (a quadratic with box
    # bounds may have its minimum on a face or, not convex, at a corner)
    probe = np.vstack([halton(d, 4000), x])
    return probe[int(np.argmin(design(probe) @ coef))], float(np.std(resid))


def calibrate(case: Case, recorded: pd.DataFrame, params: list[FitParameter], *, realisations: int = 4,
              seed: int | None = None, executor: Executor | None = None, fit_fraction: float = 0.7,
              max_evaluations: int = 60, popsize: int | None = None, base_overrides: tuple[str, ...] = (),
              hold_out: str = "time", log=None) -> Calibration:
    """Fit `params` to `recorded` (see the module docstring); `hold_out`: how rows are held
    out (`split_recorded`)."""
    executor = executor or SerialExecutor()
    seed = int(case.config["seed"] if seed is None else seed)
    recorded = with_scheduled_tonnes(recorded, case.schedule)  # the schedule is history (`drawn`)
    split = split_recorded(recorded, fit_fraction, hold_out)
    rec_cal, rec_held = split.calibration(recorded), split.held_out(recorded)
    sched_shifts = np.sort(case.schedule["shift"].unique())
    n_fit_shifts = int(np.searchsorted(sched_shifts, split.fit_until, side="right"))
    scales = measured_scales(rec_cal)
    path = str(case.path)

    def objective(ens: Ensemble) -> float:
        return errors_of(ens, rec_cal, scales)["misfit"]

    fitted, _, history = search(path, seed, realisations, executor, params, objective, n_shifts=n_fit_shifts,
                                base_overrides=base_overrides, max_evaluations=max_evaluations, popsize=popsize,
                                log=log)
    for h in history:
        h["misfit"] = h.pop("objective")
    best_conf = tuple(base_overrides) + overrides_for(params, fitted)
    base_conf = tuple(base_overrides) + overrides_for(params, [p.value for p in params])
    base_full, fit_full = run_ensembles(path, seed, realisations, [base_conf, best_conf], executor)
    return Calibration(
        params, fitted,
        calibration={"before": errors_of(base_full, rec_cal, scales), "after": errors_of(fit_full, rec_cal, scales)},
        holdout={"before": errors_of(base_full, rec_held, scales), "after": errors_of(fit_full, rec_held, scales)},
        evaluations=len(history), history=history, split=split)
