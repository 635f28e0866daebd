"""Diagnose: where the model and the mine disagree, which left-out mechanism explains it, and
how much better the model gets with it, judged on shifts it did not fit.

The steps (`diagnose`), each on ensembles of K realisations with the same seeds (common
random numbers, so configurations differ by their physics, not their luck):

1. **Split** the recorded rows (`calibrate.split_recorded`): by default in time, the first
   `fit_fraction` of the recorded shifts calibrate and the rest are held out; with
   `hold_out="drawpoint"`, each drawpoint's first `fit_fraction` of its recorded shifts
   calibrate and its later ones are held out.
2. **Baseline first**: the case as given, then its base parameters (flow.n and the
   fittable parameters of the rules it uses, over the ranges each rule says the case can
   tell apart, `RuleSet.fit_range`) refitted on the calibration shifts. The refit competes as an
   explanation of its own, *miscalibration*, with the evidence rule below: if it explains
   more than the best mechanism (and passes the held-out check below), the finding is
   miscalibration, with the new values, and the verdict `none`. The mechanisms are fitted
   on the case as given, so a refit cannot absorb part of their effect first.
3. **Locate** (`locate.locate`) on the baseline: drawpoints, periods, footprint-wide bias,
   spatial clustering and covariates of the binned, scaled residuals (`residuals`).
4. **Attribute**: every registered rule set that the case leaves off, that declares
   parameters to fit and that is not part of the base model (`DiagnosisHints`) is a
   candidate (a user's plugin competes like the built-in ones).
   Its discrete alternatives (`DiagnosisHints.options`, and for a scoped rule the
   located drawpoints and the neighbourhoods, of 4 and of 5 drawpoints (`SCOPE_SIZES`), of
   the drawpoints furthest out of bounds) are
   tried at the same few points spread over its parameters' ranges (`halton`: three for one
   parameter, two a parameter for more). The best `FIT_TOP` alternatives at those points are
   each fitted and the better fit kept (with `reselect`, the better on 2K fresh
   realisations): a scope list is first refined one drawpoint at a time (one added from its
   ring or one taken out, while that lowers the deviance by more than `SCOPE_MIN_GAIN`: the
   drawpoints out of bounds are a mechanism's core, its edge often is not), then its
   hinted parameters are fitted (`calibrate.search` from the best probe, its first step
   the rule's hinted `step`, `max_evaluations` times its `effort`, ending at
   the minimum of a quadratic fitted to the evaluations where one fits, polished by a
   compass search of as many evaluations, and with `reselect`
   re-selected among the best evaluations by their deviance on 2K fresh realisations), and
   the scope refined again at the fitted values (`refine_scope`), all to minimise the
   deviance D of the calibration bins: their chi-square on the baseline's scale (its spread
   and the recordings' noise, so every configuration is judged on one scale; on its own
   spread, K = 4 is too few to trust bins where the realisations agree). Its evidence is the
   log-likelihood gained over the baseline less a BIC penalty, (D_base - D) / 2 - k ln(N) / 2,
   with k the parameters fitted plus one for a discrete choice and N the calibration bins,
   less ln A for the choice among A alternatives (the scope moves tried count among them).
   By successive halving, every candidate is first tried at its points on half the
   realisations, and only the best form of each of the better half of the mechanisms is
   fitted whole (`_halve_over_mechanisms`); the others keep their best point unless step 5
   needs them fitted.
5. **Select**: the candidate of highest evidence, if that exceeds `EVIDENCE_MIN` and it
   passes the held-out checks (`_rejection`) on full replays of `HOLDOUT_REALISATIONS`
   realisations (the fit's K and more: the check is a decision, and on K = 4 a weak
   effect's held-out gain is Monte Carlo noise): its replays draw the schedule (what the
   mine drew) up to the grid's rounding (`drawn`); the held-out bins' deviance (on the
   baseline's scale, as in 4) falls by more than `HOLDOUT_MIN`; and neither the grade nor
   the dilution RMSE of the held-out shifts, the figures the summary shows, rises beyond its
   Monte Carlo spread (`rmse_check`). Candidates within `CONFOUND_MARGIN` of the best are
   reported as confounded with it: the data cannot tell them apart. Each leader's held-out
   power (`Deviance.held_out_power`: how often its own realisations, each taken as the
   mine, would pass the deviance check) says whether the held-out shifts could test it at
   all; the warnings and the summary say which (below `POWER_MIN`: they could not). If no
   candidate passes:
   `unexplained` where a mismatch was located and it persists, with its sign, in the
   calibration and in the held-out shifts' bins of its drawpoints (`_persisting`: where,
   when, what was tried and why each was rejected, in the report's `unexplained`), a
   mismatch no rule tried explains; else `none` (the residual is noise, or, where a candidate
   explained the calibration shifts of a mismatch that did not persist, an effect that ended:
   the summary says which).
6. **Show the fit**: the replays of step 5 of the baseline and the selected model; grade
   and dilution RMSE on the calibration and the held-out shifts, and the residual map
   before and after.
7. **Say what the fit did not fix** (`identifiability.unfixed`): the selected model replayed
   with each fitted parameter at the ends of its range; where the replays stay the same to
   the bit (a width cap that no opening reaches, or that lies between two rings of cells), the
   stretch that replays alike is found by halving, and the warnings, the summary and the
   fragment give it instead of quoting the value alone as fitted.

Every recorded row counts: tonnes are compared at every recorded row, the recorded ones or
else the schedule's (`drawn.with_scheduled_tonnes`), so a configuration that stops drawing
cannot lower its deviance by losing the rows it cannot explain.

Outputs (`write_diagnosis`): `diagnosis.json` (the contract's keys and more, docs/diagnosis.md), a
case fragment `diagnosis_case.toml` that switches the mechanism on with its fitted values,
`residuals.parquet`, and `report.html`.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from ..analysis.alike import AlikeReplays, ReplayKey
from ..analysis.calibrate import (
    FitParameter,
    Split,
    errors_of,
    fittable_parameters,
    halton,
    overrides_for,
    reselect_elite,
    search,
    split_recorded,
)
from ..analysis.compare import measured_scales
from ..analysis.drawn import falls_short, shortfall, with_scheduled_tonnes
from ..analysis.ensemble import Ensemble, run_ensembles
from ..analysis.executor import Executor, ReplayMemo, SerialExecutor
from ..analysis.identifiability import describe, parameters_text, unfixed
from ..analysis.residuals import Deviance, bin_residuals
from ..analysis.rmse_check import WORSE_SE, rmse_change
from ..inputs.case import Case
from ..plugin.scope import drawpoint_distances, drawpoint_spacing
from ..plugin.scope import nearest_drawpoints as nearest
from .locate import locate

EVIDENCE_MIN = 10.0    # log-evidence a candidate needs over the baseline (Kass & Raftery: > 5 is very strong)
CONFOUND_MARGIN = 3.0  # candidates this close in log-evidence to the best are not told apart
# the held-out check: a candidate must lower the held-out bins' deviance by more than this
# (twice the log-likelihood ratio; 6 is "strong" on Kass & Raftery's scale)
HOLDOUT_MIN = 6.0
# a leader whose held-out power (`Deviance.held_out_power`) is below this is one the held-out
# shifts could not test: were it right, the check would fail it more often than pass it
POWER_MIN = 0.5
# a scoped candidate's best scope is refined by single moves (one drawpoint added from its
# ring of neighbours, or one taken out) while a move lowers the calibration deviance by
# more than SCOPE_MIN_GAIN, at most SCOPE_ROUNDS times: the drawpoints located out of
# bounds are a mechanism's core, its edge often is not. The gain asked is the held-out
# check's margin: a move is the best of ten or more, each a new draw of the walk's noise
# at that drawpoint, so a smaller gain lets noise take in drawpoints the mechanism spares.
SCOPE_ROUNDS = 4
SCOPE_MIN_GAIN = 6.0
# the neighbourhoods a scoped candidate is first tried on, around each drawpoint furthest out
# of bounds: the drawpoint and its 3 nearest, and its 4 nearest (a mechanism on five
# drawpoints in a corner is not reached from four by the refinement's few moves)
SCOPE_SIZES = (4, 5)
FIT_TOP = 2  # alternatives fitted per candidate (the best at the probes)
# realisations of the held-out check's replays, and of the before and after shown (step 5)
HOLDOUT_REALISATIONS = 12
# a fit's values: the minimum of a quadratic fitted to its evaluations, not the least of
# them (calibrate.surface_minimum: the objective is rough)
SMOOTH = True
# then a compass search of as many evaluations again as the fit's (`calibrate.compass_search`),
# a move kept where it gains more than 1 unit of log-likelihood: CMA-ES's few evaluations
# may never leave the best probe in a narrow valley of two parameters (a cave back's rate
# and height), which the compass's axis moves follow
POLISH_MIN_GAIN = 2.0
# `diagnose(reselect=N)`, N of 2 or more, re-selects a fit's values among its N best
# evaluations (the fit's own among them) by their deviance on twice K fresh realisations
# (`calibrate.reselect_elite`), and the better of the FIT_TOP fits the same way. Off by
# default: over the brow-wear blind trials it mended as many fits as it broke, at a sixth
# more replays (docs/notes/diagnosis.md)
RESELECT = 0


@dataclass
class Candidate:
    rule: str                          # the rule set fitted
    options: dict[str, Any]
    parameters: dict[str, float]
    overrides: tuple[str, ...]
    chi2: float
    k: int
    evidence: float = 0.0
    holdout_chi2: float | None = None
    holdout_misfit: float | None = None
    drawpoints: list[str] | str = "all"
    evaluations: int = 0
    alternatives: list[dict[str, Any]] = field(default_factory=list)
    # fitted parameters the selected model's replays do not fix (`identifiability.unfixed`)
    unfixed: dict[str, dict[str, Any]] = field(default_factory=dict)
    # the held-out replays' tonnes left undrawn (`drawn.shortfall`) and RMSE against the
    # baseline's (`rmse_check.rmse_change`); why the candidate was not selected, if it was not
    shortfall: dict[str, Any] | None = None
    rmse_holdout: dict[str, dict[str, Any]] | None = None
    rejected: str | None = None
    # how often the held-out check would pass it were it right (`Deviance.held_out_power`)
    holdout_power: float | None = None
    # why the whole fit was not run (step 4's successive halving), if it was not
    pruned: str | None = None
    # the mechanism the rule set is a form of (`RuleSet.mechanism_name`): what a verdict names
    mechanism: str = ""

    def __post_init__(self) -> None:
        self.mechanism = self.mechanism or self.rule

    def label(self) -> str:
        """The mechanism in words, with the form fitted when it is not the mechanism's own rule."""
        name = self.mechanism.replace("_", " ")
        return name if self.rule == self.mechanism else f"{name} (as {self.rule.replace('_', ' ')})"

    def power(self) -> float | None:
        """The held-out power as reported (None where the check did not replay it)."""
        p = self.holdout_power
        return None if p is None or not np.isfinite(p) else round(p, 3)

    def row(self) -> dict[str, Any]:
        return {"mechanism": self.mechanism, "rule": self.rule, "drawpoints": self.drawpoints, "parameters": self.parameters,
                "options": self.options, "evidence": round(self.evidence, 2), "deviance_calibration": round(self.chi2, 2),
                "fitted_parameters": self.k, "deviance_holdout": None if self.holdout_chi2 is None else
                round(self.holdout_chi2, 2), "misfit_holdout": None if self.holdout_misfit is None else
                round(self.holdout_misfit, 4), "evaluations": self.evaluations,
                "alternatives": self.alternatives, "unfixed": self.unfixed, "shortfall": self.shortfall,
                "rmse_holdout": self.rmse_holdout, "rejected": self.rejected,
                "holdout_power": self.power(),
                "pruned": self.pruned}


@dataclass
class Diagnosis:
    verdict: str
    report: dict[str, Any]            # diagnosis.json
    fragment: str                     # case.toml lines
    residuals: pd.DataFrame           # binned residuals, baseline and selected
    baseline: Ensemble
    selected: Ensemble | None
    recorded: pd.DataFrame
    drawpoints: pd.DataFrame
    split: Split                      # which recorded rows calibrated and which were held out


def candidate_rules(case: Case, registry) -> list[type]:
    """Rule sets that may be the left-out mechanism: registered, off in this case, not the
    baseline's own, with parameters to fit."""
    from ..engine.simulate import instantiate_rules

    on = {r.name for r in instantiate_rules(case, registry)}
    return [cls for name, cls in registry.rule_sets.items() if name not in on and is_candidate(cls)]


def is_candidate(cls) -> bool:
    """May rule set `cls` be named as a left-out mechanism? Not if it belongs to the base
    model (`DiagnosisHints.baseline`), and only if it has parameters to fit."""
    return not cls.diagnosis.baseline and bool(cls.diagnosis.ranges(cls.parameters))


def fit_parameters(cls, case: Case | None = None) -> list[FitParameter]:
    """The parameters the diagnosis fits for rule set `cls`, with their search ranges (on a
    log scale where the rule says so); each `value` is the middle of its range, on that scale.
    With `case`, each range is cut to what the rule says the case can tell apart
    (`RuleSet.fit_range`, e.g. levels within the grid); a parameter it cannot is not fitted."""
    declared = {p.name: p for p in cls.parameters}
    ranges = cls.diagnosis.ranges(cls.parameters)
    out = []
    for name, (lo, hi) in ranges.items():
        p = declared[name]
        if case is not None:
            span = cls.fit_range(case, p)
            if span is None:
                continue
            lo, hi = max(lo, span[0]), min(hi, span[1])
            if not lo < hi:
                continue
        log = name in cls.diagnosis.log_scale
        # the start, and where the alternatives are compared: a visible effect
        mid = float(np.sqrt(lo * hi)) if log else (lo + hi) / 2
        out.append(FitParameter(f"rules.{cls.name}.{name}", lo, hi, float(round(mid) if p.integer else mid), p.integer,
                                log))
    return out


def scope_alternatives(scores: pd.DataFrame, drawpoints: pd.DataFrame, located: list[str],
                       seeds: int = 3, sizes: tuple[int, ...] = SCOPE_SIZES) -> list[list[str]]:
    """Parts of the footprint a scoped mechanism is tried on: the located drawpoints, and the
    neighbourhoods (the drawpoint and its `size` - 1 nearest, for each of `sizes`) of the
    `seeds` drawpoints furthest out of bounds (grade and dilution Z combined); each once."""
    ids = [str(i) for i in drawpoints["id"]]
    comb = scores.assign(z2=scores["Z"] ** 2).groupby("drawpoint")["z2"].sum().reindex(ids).fillna(0.0)
    out = [sorted(located)] if located and len(located) < len(ids) else []
    out += [nearest(drawpoints, ids.index(dp), size) for dp in comb.sort_values(ascending=False).index[:seeds]
            for size in sizes]
    unique = []
    for s in out:
        if s not in unique:
            unique.append(s)
    return unique


def probes(params: list[FitParameter]) -> list[list[float]]:
    """The values at which a set of parameters is first tried (each alternative of a
    candidate, and the base parameters' refit): a Halton spread over their ranges, three
    points for one parameter, two per parameter for more."""
    return [[p.from_unit(u) for p, u in zip(params, x, strict=True)]
            for x in halton(len(params), max(3, 2 * len(params)))]


def scope_moves(scope: list[str], drawpoints: pd.DataFrame) -> list[list[str]]:
    """The scopes one move from `scope`: each drawpoint of its ring (within 1.5 drawpoint
    spacings of a member, the spacing being the median nearest-neighbour distance) added, and
    each member taken out (while one is left)."""
    ids = [str(i) for i in drawpoints["id"]]
    d = drawpoint_distances(drawpoints)
    spacing = drawpoint_spacing(drawpoints)
    members = [ids.index(m) for m in scope if m in ids]
    if not members:
        return []
    ring = [i for i in range(len(ids)) if i not in members and d[i, members].min() <= 1.5 * spacing]
    moves = [sorted(scope + [ids[i]]) for i in ring]
    if len(scope) > 1:
        moves += [sorted(m for m in scope if m != out) for out in scope]
    return moves


def refine_scope(mechanism: str, chosen: dict[str, Any], chi: float, values: tuple[str, ...],
                 drawpoints: pd.DataFrame, deviances: Callable[[list[tuple[str, ...]]], tuple[list[float], int]],
                 say: Callable[[str], None]) -> tuple[dict[str, Any], float, int, int]:
    """Refine `chosen`'s scope list by single moves (`scope_moves`), its parameters held at
    the overrides `values`, while the best move lowers the calibration deviance `chi` by more
    than `SCOPE_MIN_GAIN`, at most `SCOPE_ROUNDS` times. `deviances(configurations)` gives
    their calibration deviances and the replays it ran. Returns the options, their deviance,
    the moves tried (they count among the choices the evidence pays for) and the replays
    run. Options without a scope list come back as they are."""
    tried = runs = 0
    for _ in range(SCOPE_ROUNDS if isinstance(chosen.get("scope"), list) else 0):
        moves = scope_moves(chosen["scope"], drawpoints)
        if not moves:
            break
        confs = [_option_overrides(mechanism, {**chosen, "scope": m}) + values for m in moves]
        chis, n = deviances(confs)
        tried, runs = tried + len(moves), runs + n
        if min(chis) >= chi - SCOPE_MIN_GAIN:
            break
        i = int(np.argmin(chis))
        chosen, chi = {**chosen, "scope": moves[i]}, float(chis[i])
        say(f"candidate {mechanism}: scope refined to {', '.join(moves[i])} (deviance {chi:.1f})")
    return chosen, chi, tried, runs


def alternatives(cls, scopes: list[list[str]]) -> list[dict[str, Any]]:
    """The discrete settings tried for `cls`: its diagnosis options, crossed with the scope
    (all drawpoints, or one of `scopes`) when it is scoped (`DiagnosisHints.scoped`)."""
    hints = cls.diagnosis
    axes = {name: list(values) for name, values in hints.options.items()}
    has_scope = any(o.name == "scope" for o in cls.options)
    scoped = has_scope if hints.scoped is None else (hints.scoped and has_scope)
    if scoped and scopes:
        axes["scope"] = ["all"] + [list(s) for s in scopes]
    if not axes:
        return [{}]
    names = list(axes)
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*axes.values())]


def _option_overrides(mechanism: str, options: dict[str, Any]) -> tuple[str, ...]:
    return (f"rules.{mechanism}.enabled=true",) + tuple(f"rules.{mechanism}.{k}={json.dumps(v)}"
                                                       for k, v in options.items())


def _persisting(mismatches: list[dict[str, Any]], cal_bins: pd.DataFrame, held_bins: pd.DataFrame,
                alpha: float = 0.01) -> list[dict[str, Any]]:
    """The located mismatches that show, with their sign, both in the calibration bins and in
    the held-out bins of their drawpoints: Z = sum of z / sqrt(bins) beyond the one-sided
    bound of `alpha` shared among the mismatches, in each period. Each is returned with its
    two Z (`z_calibration`, `z_holdout`)."""
    from scipy import stats

    bound = float(stats.norm.isf(alpha / max(1, len(mismatches))))
    out = []
    for m in mismatches:
        metric = m["metric"].removesuffix("_residual")
        sign = 1.0 if m["value"] > 0 else -1.0
        zs = []
        for bins in (cal_bins, held_bins):
            b = bins[bins["metric"] == metric]
            if m["drawpoints"] != "all":
                b = b[b["drawpoint"].isin(m["drawpoints"])]
            zs.append(float(sign * b["z"].sum() / np.sqrt(len(b))) if len(b) else 0.0)
        if min(zs) > bound:
            out.append({**m, "z_calibration": round(zs[0], 2), "z_holdout": round(zs[1], 2)})
    return out


def _rejection(short: dict[str, Any], base_short: dict[str, Any], held: dict[str, float], held_base: dict[str, float],
               rmse: dict[str, dict[str, Any]]) -> str | None:
    """Why a fitted model fails the held-out checks (None if it passes). `held`, `held_base`:
    the held-out bins' deviance by metric (`Deviance.by_metric`) of the model and of the
    baseline. It fails if its replays leave more of the schedule undrawn than the baseline's
    beyond the grid's rounding (`drawn`) while the tonnes the mine recorded (the schedule's,
    where it recorded none) contradict that (their held-out deviance rises by more than
    HOLDOUT_MIN): a mine whose drawpoints hung up shows it in its tonnes, and then a model
    that hangs up there is right; if it does not lower the held-out deviance by more than
    HOLDOUT_MIN; or if a held-out RMSE rises beyond its Monte Carlo spread (`rmse_check`)."""
    tonnes_rise = held.get("tonnes", 0.0) - held_base.get("tonnes", 0.0)
    if falls_short(short, base_short) and tonnes_rise > HOLDOUT_MIN:
        return (f"its replays leave {short['short_t']:,.0f} t ({short['short_pct']:.1f} %) of the schedule undrawn, "
                f"against {max(0.0, base_short['short_t']):,.0f} t for the baseline and the grid's rounding of "
                f"{short['rounding_t']:,.0f} t, and the recorded tonnes contradict it (their held-out deviance "
                f"{held_base.get('tonnes', 0.0):.1f} -> {held.get('tonnes', 0.0):.1f}): a replay that cannot draw what "
                "the mine drew")
    total, total_base = sum(held.values()), sum(held_base.values())
    if total_base - total <= HOLDOUT_MIN:
        return (f"did not lower the held-out deviance by more than {HOLDOUT_MIN:g} ({total:.1f} vs "
                f"{total_base:.1f})")
    worse = [f"{m} RMSE {v['before']:g} -> {v['after']:g} (s.e. {v['se']:g})" for m, v in rmse.items() if v["worse"]]
    if worse:
        return (f"made the held-out {' and '.join(worse)} worse by more than {WORSE_SE:g} standard errors of "
                "their Monte Carlo spread")
    return None


def _power_text(c: Candidate) -> str:
    """What a leader's held-out power says of its held-out check, as a clause."""
    power = c.power()
    if power is None:
        return ""
    if power < POWER_MIN:
        return f" (held-out power {power:.2f}: the held-out shifts hold too little of its effect to test it)"
    return f" (held-out power {power:.2f}: the held-out shifts could test it)"


def _halve_over_mechanisms(ranked: list[tuple[str, str]]) -> set[str]:
    """Successive halving's first cut, over mechanisms: of the rule sets `ranked` best first
    as (rule, mechanism), the best form of each of the better half of the mechanisms (half
    rounded up) is kept to be fitted whole. The diagnosis names a mechanism, so its forms
    compete for one place: counting each form as an arm of its own would fit a second form of
    a mechanism already kept before a mechanism not yet tried."""
    n_keep = math.ceil(len({m for _, m in ranked}) / 2)
    kept: dict[str, str] = {}
    for rule, mechanism in ranked:
        if len(kept) < n_keep and mechanism not in kept:
            kept[mechanism] = rule
    return set(kept.values())


def _bic(chi2_base: float, chi2: float, k: int, n: int) -> float:
    return (chi2_base - chi2) / 2 - k * math.log(max(n, 2)) / 2


def _candidate_evidence(chi2_base: float, chi2: float, n_params: int, n_choices: int, n: int) -> tuple[float, int]:
    """A candidate's evidence and its k: its parameters plus one for a discrete choice, and a
    choice among A alternatives (the scope moves tried among them) costing ln A more (a
    uniform prior over them)."""
    k = n_params + (1 if n_choices > 1 else 0)
    return _bic(chi2_base, chi2, k, n) - math.log(n_choices), k


def _explained(before: pd.DataFrame, after: pd.DataFrame, ids: list[str]) -> list[str] | str:
    """Drawpoints whose chi-square the mechanism lowers by 4 or more (two standard errors);
    "all" when that is most of them."""
    b = before.groupby("drawpoint")["chi2"].sum()
    a = after.groupby("drawpoint")["chi2"].sum().reindex(b.index)
    better = [d for d in ids if d in b.index and b[d] - a[d] >= 4.0]
    return "all" if len(better) >= 0.75 * len(ids) else better


def _errors(ens: Ensemble, rows: pd.DataFrame, scales: dict[str, float]) -> dict[str, Any]:
    e = errors_of(ens, rows, scales)
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in e.items()}


def _narrative(verdict: str, loc: dict[str, Any], sel: Candidate | None, fit: dict[str, Any],
               miscal: dict[str, Any] | None, confounded: list[str], unexplained: dict[str, Any] | None = None,
               spent: Candidate | None = None, first_held: int | None = None) -> str:
    """The plain-language paragraph of the report. `spent`: with verdict `none`, the candidate
    of highest evidence when a mismatch was located but did not persist into the held-out
    shifts (from shift `first_held` on; None: each drawpoint's last shifts were held out) and
    that candidate explained the calibration shifts (evidence above EVIDENCE_MIN): then the
    report does not say that nothing explains more than noise, but what was seen, and that
    the later shifts cannot confirm it."""
    parts = []
    dil = [m for m in loc["mismatches"] if m["metric"] == "dilution_residual"]
    grd = [m for m in loc["mismatches"] if m["metric"] == "grade_residual"]
    ton = [m for m in loc["mismatches"] if m["metric"] == "tonnes_residual"]
    for m in dil + grd + ton:
        what = {"dilution_residual": "dilution", "grade_residual": "grade"}.get(m["metric"], "tonnes drawn")
        where = "all drawpoints" if m["drawpoints"] == "all" else f"drawpoints {_span(m['drawpoints'])}"
        direction = "higher" if m["value"] > 0 else "lower"
        parts.append(f"Measured {what} at {where} ran {direction} than simulated by {abs(m['value']):.2f} on "
                     f"average (shifts {m['shift_from']}-{m['shift_to']}).")
    if not parts:
        parts.append("No drawpoint or period is out of the model's bounds (ensemble spread and measurement "
                     "noise).")
    if miscal:
        parts.append("Refitting the base parameters removes it: this is miscalibration, not missing physics ("
                     + ", ".join(f"{k} = {v}" for k, v in miscal.items()) + ").")
    if verdict == "unexplained":
        tried = ", ".join((t.get("rule") or t["mechanism"]).replace("_", " ") for t in unexplained["tried"]) or "none"
        parts.append(f"No candidate explains it (tried: {tried}; why each was rejected is in diagnosis.json, "
                     "'unexplained'): verdict unexplained. The mismatch is real, beyond the model's spread and the "
                     "measurement noise, and its physics is none of the rules tried.")
    elif verdict == "none":
        if spent is not None:
            when, after = ((f"from shift {first_held}", f"after shift {first_held}") if first_held is not None
                           else ("each drawpoint's last shifts", "after their calibration shifts"))
            power = spent.power()
            named = "so no mechanism is named: verdict none"
            if power is None:
                reading = (f" but the held-out shifts give it nothing to confirm, {named}. Either the mismatch was "
                           "noise, or the held-out shifts hold too little of it to confirm: an effect that ended, "
                           f"or drawpoints that drew little {after}.")
            else:
                odds = f"held-out power {power:.2f}: were it right, they would confirm it on {power:.0%} of its own realisations"
                reading = (f", and the held-out shifts could test it ({odds}) but do not bear it out, {named}. Either "
                           f"the mismatch was noise, or its physics takes a form that {spent.label()} does not follow "
                           "into the later shifts." if power >= POWER_MIN else
                           f" but the held-out shifts hold too little of its effect to test it ({odds}), {named}. "
                           f"Either the mismatch was noise, or an effect that ended, or drawpoints that drew little "
                           f"{after}: shifts recorded from now on can tell.")
            parts.append(f"It does not show again in the held-out shifts ({when}): {spent.label()} explains the "
                         f"calibration shifts (evidence {spent.evidence:.1f}){reading}")
        elif not miscal:
            parts.append("No candidate mechanism explains the residual better than noise does: verdict none.")
    else:
        where = "everywhere" if sel.drawpoints == "all" else f"at {_span(sel.drawpoints)}"
        values = parameters_text(sel.parameters, sel.unfixed, " = ")
        opts = ", ".join(f"{k} = {v}" for k, v in sel.options.items() if k != "scope")
        g, d = fit["holdout"], fit["dilution_rmse"]["holdout"]
        better = all(v["before"] is None or v["after"] is None or v["after"] <= v["before"] for v in (g, d))
        lead = "explains it best" if better else "fits the binned residual best"
        parts.append(f"{sel.label()[0].upper()}{sel.label()[1:]} {lead} ({where}; {values}"
                     f"{'; ' + opts if opts else ''}; evidence {sel.evidence:.1f}). With it the held-out grade RMSE "
                     f"goes from {_num(g['before'], 3)} to {_num(g['after'], 3)} and the dilution RMSE from "
                     f"{_num(d['before'], 1)} to {_num(d['after'], 1)}"
                     + ("." if better else ": not better, though within the Monte Carlo spread of the replays "
                        "(diagnosis.json, rmse_holdout)."))
        if confounded:
            parts.append("Warning: " + ", ".join(c.replace("_", " ") for c in confounded)
                         + " explain(s) the residual almost as well; the data do not tell them apart.")
    return " ".join(parts)


def _num(v: float | None, digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def _span(dps: list[str]) -> str:
    return ", ".join(dps) if len(dps) <= 6 else ", ".join(dps[:5]) + f" and {len(dps) - 5} more"


def _check_replayable(case: Case, registry) -> None:
    """Every rule set the diagnosis replays (the case's own and the candidates) is replayed by
    `executor.run_task`, which loads plugins from the installed entry points
    (`executor.replay_registry`, in this process or a worker's); one registered in this
    process alone would be proposed and then be unknown to the replays."""
    from ..analysis.executor import replay_registry
    from ..engine.simulate import instantiate_rules

    replayed = {r.name for r in instantiate_rules(case, registry)} | {c.name for c in candidate_rules(case, registry)}
    only_here = sorted(replayed - set(replay_registry().rule_sets))
    if only_here:
        raise ValueError(f"rule set(s) {only_here} are registered in this process only; the diagnosis's "
                         "replays load plugins from installed entry points (install the plugin as a "
                         "package, as examples/cave_back_plugin shows)")


def diagnose(case: Case, recorded: pd.DataFrame, *, realisations: int = 4, seed: int | None = None,
             executor: Executor | None = None, fit_fraction: float = 0.7, max_evaluations: int = 12,
             fit_top: int = FIT_TOP, reselect: int = RESELECT, hold_out: str = "time", registry=None,
             log=None) -> Diagnosis:
    """Run the diagnosis of `case` against `recorded` (module docstring). `fit_top`: how many
    of a candidate's alternatives are fitted (the best at the probes; default `FIT_TOP`);
    `reselect`: see `RESELECT`; `hold_out`: "time" or "drawpoint" (`calibrate.split_recorded`)."""
    from ..plugin.registry import load_registry

    t0 = time.perf_counter()
    say = log or (lambda _m: None)
    executor = executor or SerialExecutor()
    registry = registry or load_registry()
    _check_replayable(case, registry)
    seed = int(case.config["seed"] if seed is None else seed)
    path, K = str(case.path), realisations
    dps, sched = case.drawpoints, case.schedule
    ids = [str(i) for i in dps["id"]]
    # every recorded row counts: tonnes where the mine reported none are the schedule's, so a
    # replay that does not draw a recorded shift pays for it (`drawn`)
    recorded = with_scheduled_tonnes(recorded, sched)
    split = split_recorded(recorded, fit_fraction, hold_out)
    sched_shifts = np.sort(sched["shift"].unique())
    n_fit = int(np.searchsorted(sched_shifts, split.fit_until, side="right"))
    rec_cal, rec_held = split.calibration(recorded), split.held_out(recorded)
    scales = measured_scales(rec_cal)
    runs = 0

    # 1-2. the case as given, and its base parameters refitted
    say(f"baseline: the case as given ({K} realisations)")
    (base,) = run_ensembles(path, seed, K, [()], executor)
    runs += K
    base_bins, ref_all = bin_residuals(base, recorded)
    loc = locate(base_bins.bins, dps, sched, seed)
    base_cal, ref_cal = bin_residuals(base, rec_cal)
    chi_base, n_cal = base_cal.chi2(), len(base_cal.bins)
    # the calibration bins' chi-square on the baseline's scale (its spread and the recordings'
    # noise): the deviance of a Gaussian likelihood of fixed variance
    chi2_cal = Deviance(rec_cal, ref_cal, base_cal)
    base_params = fittable_parameters(case, registry)
    say(f"baseline: refitting {', '.join(p.key for p in base_params)} on the calibration shifts ({split.text()} held out)")
    # the refit starts from the best of the case's values and the same spread of probes the
    # candidates get (started from the case's values alone, on recordings made with an arching
    # threshold of 7 for a case that says 4, it explained less than fines migration did)
    base_start = [p.value for p in base_params]
    # the fits' replays (the first n_fit shifts, deviance chi2_cal): a configuration that
    # replays as one replayed before, bit for bit (`RuleSet.replay_key`: a reach that takes
    # the same columns, a wear rate that widens no opening), takes its deviance unreplayed.
    # The successive halving's first rung keeps its replays in `memo` for the whole fits
    memo = ReplayMemo(executor)
    alike = AlikeReplays(path, seed, memo, n_fit, chi2_cal, ReplayKey(case, registry, n_fit))

    def deviances(confs: list[tuple[str, ...]], k: int) -> tuple[list[float], int]:
        """The calibration deviance of each configuration on k realisations, and the replays run."""
        done = alike.evaluate(confs, k)
        return [v for v, _ in done], k * sum(replayed for _, replayed in done)

    if base_params:
        base_probes = probes(base_params)
        chis, n = deviances([overrides_for(base_params, v) for v in base_probes], K)
        runs += n
        if min(chis) < chi_base:
            base_start = base_probes[int(np.argmin(chis))]
    fitted, chi_fit, hist = search(path, seed, K, memo, base_params, chi2_cal, n_shifts=n_fit, start=base_start,
                                   max_evaluations=max_evaluations, smooth=SMOOTH, polish_evaluations=max_evaluations,
                                   polish_min_gain=POLISH_MIN_GAIN, reselect=reselect, reselect_realisations=2 * K,
                                   alike=alike, log=say)
    runs += sum(h["realisations"] for h in hist)
    # miscalibration is an explanation like the mechanisms, on the same footing: its
    # evidence is the refit's gain over the case as given (on which the mechanisms are fitted)
    refit_overrides = overrides_for(base_params, fitted)
    miscal_evidence = _bic(chi_base, chi_fit, len(base_params), n_cal)
    say(f"located: {len(loc['mismatches'])} mismatch(es); drawpoints out of bounds: {loc['flagged'] or 'none'}")

    scopes = scope_alternatives(loc["scores"], dps, loc["flagged"])

    # 4. every candidate: its discrete alternatives, then its parameters, by successive
    # halving with realisations as the budget (Karnin, Koren & Somekh 2013; Li et al. 2018's
    # Hyperband): every candidate's alternatives at the probes on K0 = K / 2 realisations (2 at least)
    # first, then the best form of each of the better half of the mechanisms by that
    # evidence fitted whole on K (`_halve_over_mechanisms`). The first rung's replays are the
    # first K0 of the whole fit's probes (`ReplayMemo`), and the whole fit does not depend on
    # them, so a candidate kept is fitted to the bit as it would be alone; one dropped keeps
    # its best probe, replayed on K, and says so
    def at_probes(cls, params: list[FitParameter], k: int) -> tuple[list[dict], list[list[float]], np.ndarray, int, int]:
        """Each alternative of `cls` at the same few points spread over the parameters' ranges
        (one point may show no effect; a point on one axis can pick the wrong alternative when
        the others are far from the truth: at probe rates all above its own, a cave back that
        caved south fitted best caving east), then those the rule proposes from the first
        (`RuleSet.diagnosis_alternatives`, last in the list), on `k` realisations:
        (alternatives, probes, deviance by alternative and probe, how many the rule proposed,
        replays run)."""
        alts, points = alternatives(cls, scopes), probes(params)
        runs = 0

        def at_points(some: list[dict]) -> np.ndarray:
            nonlocal runs
            chis, n = deviances([_option_overrides(cls.name, a) + overrides_for(params, v) for a in some for v in points], k)
            runs += n
            return np.array(chis).reshape(len(some), len(points))

        by_alt = at_points(alts)
        order = np.argsort(by_alt.min(axis=1), kind="stable")
        more = [a for a in cls.diagnosis_alternatives([(alts[i], float(by_alt[i].min())) for i in order])
                if a not in alts]
        if more:
            by_alt = np.vstack([by_alt, at_points(more)])
            alts = alts + more
        return alts, points, by_alt, len(more), runs

    def fit_candidate(cls, params: list[FitParameter]) -> tuple[Candidate, int]:
        """Step 4 for rule set `cls`: its alternatives at the probes, the best `fit_top`
        fitted; the candidate and the replays asked for."""
        alts, points, by_alt, n_proposed, runs = at_probes(cls, params, K)
        scored = by_alt.min(axis=1)
        n_choices, evals = len(alts), by_alt.size
        fits = []
        # the FIT_TOP best alternatives are each fitted, and the better fit kept: at the
        # probes two alternatives can be close, and the better one after fitting is not
        # always the better one before. Those the rule proposed from the first tries come
        # right after the best: they are the hypothesis the first tries point to (a corner
        # where the two best sides meet), and their probes were spread for the others
        best, first_proposed = int(np.argmin(scored)), len(alts) - n_proposed
        ranked = sorted(range(len(alts)), key=lambda a: (a != best, a < first_proposed, scored[a]))
        for a in ranked[:max(1, fit_top)]:
            start = points[int(np.argmin(by_alt[a]))]
            chosen, chosen_chi = alts[a], float(scored[a])
            # 4b. a scope found from the located drawpoints is refined one drawpoint at a time
            # (the located ones are those out of bounds, the mechanism's edge often is not),
            # at the probe values, then its parameters fitted on that scope
            chosen, chosen_chi, tried, n_runs = refine_scope(cls.name, chosen, chosen_chi, overrides_for(params, start),
                                                             dps, lambda confs: deviances(confs, K), say)
            n_choices, evals, runs = n_choices + tried, evals + tried, runs + n_runs
            say(f"candidate {cls.name}: {len(alts)} alternative(s); fitting {chosen or 'defaults'}: "
                f"{', '.join(p.key.split('.')[-1] for p in params)}")
            budget = max_evaluations * cls.diagnosis.effort
            values, chi, h = search(path, seed, K, memo, params, chi2_cal, n_shifts=n_fit,
                                    base_overrides=_option_overrides(cls.name, chosen),
                                    max_evaluations=budget, start=start, sigma=cls.diagnosis.step,
                                    smooth=SMOOTH, polish_evaluations=budget,
                                    polish_min_gain=POLISH_MIN_GAIN, reselect=reselect,
                                    reselect_realisations=2 * K, alike=alike, log=say)
            runs += sum(e["realisations"] for e in h)
            evals += len(h)
            # 4c. and refined again at the fitted values: the probe's rate and width are not
            # the fit's, and a scope right for one is not for the other
            chosen, chi, tried, n_runs = refine_scope(cls.name, chosen, chi, overrides_for(params, values),
                                                      dps, lambda confs: deviances(confs, K), say)
            n_choices, evals, runs = n_choices + tried, evals + tried, runs + n_runs
            fits.append((chi, chosen, values))
        # the better fit on 2K fresh realisations: on the fit's own K, each fit's deviance is
        # the least of its evaluations and of its scope moves, biased low by their noise
        by_conf = {_option_overrides(cls.name, ch) + overrides_for(params, v): (c, ch, v) for c, ch, v in fits}
        if len(by_conf) > 1 and reselect > 1:
            confs = list(by_conf)
            fresh = reselect_elite(path, seed, 2 * K, memo, confs, chi2_cal, n_fit, log=say)
            runs, evals = runs + 2 * K * len(confs), evals + len(confs)
            chi, chosen, values = by_conf[confs[int(np.argmin(fresh))]]
        else:
            chi, chosen, values = min(fits, key=lambda f: f[0])
        fixed = _option_overrides(cls.name, chosen)
        evidence, k = _candidate_evidence(chi_base, chi, len(params), n_choices, n_cal)
        c = Candidate(cls.name, chosen, {p.key: v for p, v in zip(params, values, strict=True)},
                      fixed + overrides_for(params, values), chi, k, evidence, evaluations=evals,
                      alternatives=[{"options": a, "deviance": round(float(s), 2)} for a, s in zip(alts, scored, strict=True)],
                      mechanism=cls.mechanism_name())
        return c, runs

    # at least two realisations: on one, a probe's deviance is the luck of a single walk, and
    # the mechanism at work can rank below one that is not
    K0 = min(K, max(2, K // 2))
    memo.keeping = True
    (chi_base0,), n = deviances([()], K0)
    runs += n
    first = []  # (rule set, its parameters, evidence at the probes on K0, best alternative, best probe, alternatives)
    for cls in candidate_rules(case, registry):
        params = fit_parameters(cls, case)
        if not params:
            say(f"candidate {cls.name}: nothing this case can fit (RuleSet.fit_range); skipped")
            continue
        alts, points, by_alt, _, n = at_probes(cls, params, K0)
        runs += n
        chis = by_alt.reshape(-1)
        best = int(np.argmin(chis))
        evidence0, _ = _candidate_evidence(chi_base0, float(chis[best]), len(params), len(alts), n_cal)
        first.append((cls, params, evidence0, alts[best // len(points)], points[best % len(points)], len(alts)))
    memo.keeping = False
    ranked = sorted(first, key=lambda t: -t[2])
    kept = _halve_over_mechanisms([(t[0].name, t[0].mechanism_name()) for t in ranked])
    cands: list[Candidate] = []
    pending = {}  # the candidates dropped, best first: fitted whole if step 5 would otherwise name none or one of them
    for cls, params, evidence0, alt, point, n_alts in ranked:
        if cls.name in kept:
            say(f"candidate {cls.name}: among the {len(kept)} best at the probes on {K0} realisation(s) "
                f"(evidence {evidence0:.1f}): fitted whole")
            c, n = fit_candidate(cls, params)
            runs += n
        else:
            conf = _option_overrides(cls.name, alt) + overrides_for(params, point)
            (chi,), n = deviances([conf], K)
            runs += n
            evidence, k = _candidate_evidence(chi_base, chi, len(params), n_alts, n_cal)
            c = Candidate(cls.name, alt, {p.key: v for p, v in zip(params, point, strict=True)}, conf, chi, k,
                          evidence, evaluations=n_alts * len(probes(params)) + 1, mechanism=cls.mechanism_name())
            c.pruned = (f"tried at its probes only (successive halving): its evidence there on {K0} "
                        f"realisation(s), {evidence0:.1f}, was behind the {len(kept)} kept (the best form of "
                        f"each of the better half of the mechanisms)")
            say(f"candidate {cls.name}: {c.pruned}")
            pending[cls.name] = (cls, params)
        cands.append(c)
    cands.sort(key=lambda c: -c.evidence)

    # 5. the held-out check of the leaders, then the verdict: the baseline and each leader
    # replayed in full on KH realisations (the first K are the fit's). The check decides, and
    # on the fit's few a weak effect's held-out gain is within Monte Carlo noise
    KH = max(K, HOLDOUT_REALISATIONS)
    leaders = [c for c in cands if c.evidence > EVIDENCE_MIN]
    base_full, *full = run_ensembles(path, seed, KH, [()] + [c.overrides for c in leaders], executor)
    runs += KH * (1 + len(leaders))
    full_of = {c.rule: e for c, e in zip(leaders, full, strict=True)}
    # split_recorded always holds some recorded rows out, so there are held-out rows to bin
    base_full_bins, ref_full = bin_residuals(base_full, recorded)
    base_held, ref_held = bin_residuals(base_full, rec_held, scale=base_full_bins)
    chi2_held = Deviance(rec_held, ref_held, base_held)
    chi_held_base = base_held.chi2()
    held_misfit_base = errors_of(base_full, rec_held, scales)["misfit"]
    base_short = shortfall(base_full)
    held_by_metric_base = chi2_held.by_metric(base_full)

    def check(c: Candidate) -> None:
        ens = full_of[c.rule]
        held_by_metric = chi2_held.by_metric(ens)
        c.holdout_chi2 = sum(held_by_metric.values())
        c.holdout_misfit = errors_of(ens, rec_held, scales)["misfit"]
        c.shortfall = shortfall(ens)
        c.rmse_holdout = rmse_change(base_full, ens, rec_held)
        c.holdout_power = chi2_held.held_out_power(base_full, ens, HOLDOUT_MIN)
        c.rejected = _rejection(c.shortfall, base_short, held_by_metric, held_by_metric_base, c.rmse_holdout)

    for c in leaders:
        check(c)
    # successive halving's way back: a candidate tried at its probes only is never named as it
    # is. While the best candidate passing the held-out checks is one of those, it is fitted
    # whole and checked again; while none passes, so is the best of those left. The halving
    # saves replays only where a candidate fitted whole explains the mismatch (on noise every
    # candidate is fitted whole)
    while pending:
        top = max((c for c in leaders if c.rejected is None), key=lambda c: c.evidence, default=None)
        if top is not None and top.pruned is None:
            break
        cls, params = pending.pop(top.rule if top is not None else next(iter(pending)))
        say(f"candidate {cls.name}: fitted whole after all, "
            f"{'it passes the held-out checks at its probe' if top is not None else 'no candidate passes them'}")
        c, n = fit_candidate(cls, params)
        runs += n
        cands = [c if d.rule == c.rule else d for d in cands]
        if c.evidence > EVIDENCE_MIN:
            (full_of[c.rule],) = run_ensembles(path, seed, KH, [c.overrides], executor)
            runs += KH
            check(c)
            leaders = [d for d in leaders if d.rule != c.rule] + [c]
    runs -= memo.served
    memo.forget()
    cands.sort(key=lambda c: -c.evidence)
    leaders.sort(key=lambda c: -c.evidence)
    for c in cands:
        if c not in leaders:
            c.rejected = f"evidence {c.evidence:.1f} is not above {EVIDENCE_MIN:g}"
    # the held-out checks (`_rejection`): the replays draw the schedule, the deviance of the
    # held-out bins (chi-square on the baseline's scale) falls by more than HOLDOUT_MIN, and
    # neither RMSE the summary shows gets worse beyond its Monte Carlo spread. The deviance
    # decides, not the RMSE alone: a local effect drowns in every drawpoint's shift-to-shift
    # noise, so even the true model's held-out RMSE can be above the baseline's while its
    # held-out deviance is lower
    passing = [c for c in leaders if c.rejected is None]
    sel = passing[0] if passing else None
    verdict = sel.mechanism if sel else "none"
    # two forms of one mechanism are not a confusion of mechanisms
    confounded = list(dict.fromkeys(c.mechanism for c in passing[1:] if c.mechanism != sel.mechanism
                                    and sel.evidence - c.evidence < CONFOUND_MARGIN)) if sel else []
    warnings = []
    if confounded:
        warnings.append(f"confounded: {', '.join([verdict] + confounded)} explain the residual within "
                        f"{CONFOUND_MARGIN} of each other in log-evidence")
    for c in leaders:
        if c.rejected:
            warnings.append(f"{c.rule} fitted the calibration shifts (evidence {c.evidence:.1f}) but {c.rejected}: "
                            f"rejected{_power_text(c)}")

    # miscalibration wins when the refit of the base parameters explains more than the best
    # mechanism and also passes the held-out checks
    miscal = None
    sel_ens = full_of[sel.rule] if sel else None
    base_overrides: tuple[str, ...] = ()  # the fragment's base parameters: the refit, if it wins
    refit_check: dict[str, Any] | None = None
    if miscal_evidence > EVIDENCE_MIN and (sel is None or miscal_evidence > sel.evidence):
        (refit_ens,) = run_ensembles(path, seed, KH, [refit_overrides], executor)
        runs += KH
        refit_rmse = rmse_change(base_full, refit_ens, rec_held)
        why = _rejection(shortfall(refit_ens), base_short, chi2_held.by_metric(refit_ens), held_by_metric_base,
                         refit_rmse)
        refit_check = {"rmse_holdout": refit_rmse, "rejected": why}
        if why is None:
            miscal = {p.key: v for p, v in zip(base_params, fitted, strict=True)}
            if sel is not None:
                warnings.append(f"{sel.rule} (evidence {sel.evidence:.1f}) explains less than refitting the base "
                                f"parameters (evidence {miscal_evidence:.1f})")
            sel, verdict, confounded, sel_ens = None, "none", [], refit_ens
            base_overrides = refit_overrides
        else:
            warnings.append(f"refitting the base parameters fitted the calibration shifts (evidence "
                            f"{miscal_evidence:.1f}) but {why}: rejected")
    # a mismatch located where no candidate (nor a refit) passes is not noise: say so, with
    # where, when, what was tried and why each failed
    # The mismatch must be there on the calibration shifts and again on the held-out ones:
    # a locating threshold trips now and then on noise alone, and such a trip does not
    # replicate on shifts it was not found on
    unexplained = None
    spent = None  # the best candidate of a mismatch that did not persist (the summary names it)
    if sel is None and miscal is None and loc["mismatches"]:
        persisting = _persisting(loc["mismatches"], base_cal.bins, base_held.bins)
        tried = [{"mechanism": c.mechanism, "rule": c.rule, "evidence": round(c.evidence, 2), "why_rejected": c.rejected,
                  "holdout_power": c.power()} for c in cands]
        if refit_check is not None:
            tried.append({"mechanism": "base parameters refitted", "evidence": round(miscal_evidence, 2),
                          "why_rejected": refit_check["rejected"]})
        if persisting:
            verdict = "unexplained"
            unexplained = {"mismatches": persisting, "tried": tried}
        else:
            warnings.append("the mismatch located does not persist from the calibration shifts to the held-out "
                            "ones (diagnosis.json, mismatches): taken as noise")
            spent = max((c for c in cands if c.evidence > EVIDENCE_MIN), key=lambda c: c.evidence, default=None)
    held_after = chi2_held(sel_ens) if sel_ens is not None else chi_held_base
    if sel is not None:
        # a fitted value the replays do not tell from its neighbours is not a measurement:
        # say so, with the stretch that replays alike (`identifiability`)
        params = fit_parameters(registry.rule_sets[sel.rule], case)
        sel.unfixed, n_runs = unfixed(path, seed, K, executor, _option_overrides(sel.rule, sel.options),
                                      params, [sel.parameters[p.key] for p in params], sel_ens)
        runs += n_runs
        warnings += [describe(key, f) for key, f in sel.unfixed.items()]

    # 6. the fit, before and after, both on the KH realisations of step 5
    after = sel_ens or base_full
    sel_bins = bin_residuals(after, recorded, ref_full, base_full_bins)[0] if sel_ens is not None else base_full_bins
    loc_after = locate(sel_bins.bins, dps, sched, seed)
    if sel:
        loc_before = locate(base_full_bins.bins, dps, sched, seed)
        sel.drawpoints = _explained(loc_before["scores"], loc_after["scores"], ids)
    errs = {name: {"before": _errors(base_full, rows, scales), "after": _errors(after, rows, scales)}
            for name, rows in (("calibration", rec_cal), ("holdout", rec_held))}
    fit = {"metric": "grade_rmse",
           "calibration": {k: errs["calibration"][k].get("grade_rmse") for k in ("before", "after")},
           "holdout": {k: errs["holdout"][k].get("grade_rmse") for k in ("before", "after")},
           "dilution_rmse": {n: {k: errs[n][k].get("dilution_rmse") for k in ("before", "after")} for n in errs},
           "deviance": {"calibration": {"before": round(chi_base, 2),
                                        "after": round(sel.chi2 if sel else (chi_fit if miscal else chi_base), 2)},
                        "holdout": {"before": round(chi_held_base, 2), "after": round(held_after, 2)}}}
    explanations = [dict(c.row(), selected=c is sel) for c in cands]
    report = {
        "verdict": verdict,
        # the rule set fitted for the verdict (a form of the mechanism: `RuleSet.mechanism`)
        "verdict_rule": sel.rule if sel else None,
        "mismatches": loc["mismatches"],
        "explanations": explanations,
        "fit": fit,
        "confounded": confounded,
        "warnings": warnings,
        "baseline": {"recalibrated": miscal is not None, "overrides": list(base_overrides),
                     "refit": {p.key: v for p, v in zip(base_params, fitted, strict=True)},
                     "as_given": {p.key: p.value for p in base_params},
                     "refit_evidence": round(miscal_evidence, 2),
                     "deviance_as_given": round(chi_base, 2), "deviance_refitted": round(chi_fit, 2),
                     "miscalibration": miscal},
        "locate": {k: loc[k] for k in ("thresholds", "footprint", "spatial", "covariates", "flagged")},
        "after": {"mismatches": loc_after["mismatches"], "flagged": loc_after["flagged"]},
        "noise_estimate": base_bins.noise_var,
        "split_shift": split.fit_until, "calibration_bins": n_cal, "realisations": K,
        "hold_out": {"by": split.by, "fit_fraction": fit_fraction, "held_rows": int(len(rec_held)),
                     "held_drawpoints": int(rec_held["drawpoint"].nunique()), "text": split.text()},
        "holdout_realisations": KH,
        "evidence_min": EVIDENCE_MIN, "holdout_deviance_min_gain": HOLDOUT_MIN, "holdout_misfit_baseline": round(held_misfit_base, 4), "replays": runs,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    report["unexplained"] = unexplained
    report["shortfall_baseline"] = base_short
    report["summary"] = _narrative(verdict, loc, sel, fit, miscal, confounded, unexplained, spent,
                                   split.first_held)
    residuals = pd.concat([base_full_bins.bins.assign(model="baseline"), sel_bins.bins.assign(model="selected")]
                          if sel_ens is not None else [base_full_bins.bins.assign(model="baseline")], ignore_index=True)
    return Diagnosis(verdict, report, _fragment(base_overrides, sel), residuals, base_full, sel_ens, recorded, dps, split)


def _fragment(base_overrides: tuple[str, ...], sel: Candidate | None) -> str:
    """case.toml lines: the refitted base parameters and the selected mechanism switched on."""
    sections: dict[str, list[str]] = {}
    for kv in tuple(base_overrides) + (sel.overrides if sel else ()):
        key, value = kv.split("=", 1)
        section, name = key.rsplit(".", 1)
        sections.setdefault(section, []).append(f"{name} = {value}")
    lines = ["# written by caveflow diagnose: the baseline's refitted parameters and the mechanism it found",
             f"# verdict: {sel.label() if sel else 'none'} (evidence and held-out errors in diagnosis.json)"]
    for key, f in (sel.unfixed if sel else {}).items():
        lo, hi = f["same_over"]
        lines.append(f"# {key.split('.')[-1]}: any value from {lo:g} to {hi:g} replays alike; the value below is "
                     "where the fit stopped (diagnosis.json, warnings)")
    for s, kv in sections.items():
        lines += ["", f"[{s}]"] + kv
    return "\n".join(lines) + "\n"

