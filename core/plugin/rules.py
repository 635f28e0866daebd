"""What a flow rule set is: its declared parameters, the grid fields it touches, where it acts.

A rule set is a class derived from `RuleSet`. It declares, as class data, its `name`, a
one-line `summary`, the `source` of its physics, its `parameters` (units, bounds, default,
a doc line, and whether calibration and diagnosis may fit it), the grid fields it `reads`
and `writes` (names from `grid.FIELDS`), and optionally a `kernel_gate`: the import path
("package.module:function") of a numba function compiled into the void walk, and `gate_releasable`: whether blasting a hang-up may override that gate.

Rules act at five points: `setup` (once, after the grid is laid), `before_shift`,
`after_shift` (whole-array work between shifts, e.g. surface flow), `report_draw` (what a
shift's draw reports at the drawpoints, before dilution entry and shut-off are decided from
it) and inside the kernel via the gate, which decides whether a void may climb:

    @numba.njit(cache=True)
    def gate(state, origin, i, j, k, params) -> bool

`params` holds the rule's parameter values in declared order (float64).

Settings that are not numbers are declared as `options` (`Option`: a name, a default, a doc
line and a parser that turns the TOML value into what the rule uses, raising ValueError with
a plain message when it cannot). Rules that act on part of the footprint declare the
`scope` option (`caveflow.core.plugin.scope`): all drawpoints, a list of them, or a region in plan.
`check_rule_set`
lists what is wrong with a declaration; the registry skips rule sets that fail it, and the
contract test runs it over every registered rule set.
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numba
import numpy as np

from ..model.grid import FIELDS

if TYPE_CHECKING:  # pragma: no cover
    from .context import RunContext


@dataclass(frozen=True)
class Parameter:
    """A declared parameter of a rule set.

    `lower` and `upper` bound the values a user or a fit may give; `fittable` says whether
    calibration and diagnosis may vary it; `integer` parameters take whole values.
    """

    name: str
    units: str
    default: float
    lower: float
    upper: float
    doc: str
    fittable: bool = False
    integer: bool = False

    def check(self, value: Any) -> float:
        """Return `value` as float if it is a number within bounds, else raise ValueError."""
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{self.name} must be a number ({self.units}), got {value!r}")
        v = float(value)
        if not np.isfinite(v) or v < self.lower or v > self.upper:
            raise ValueError(f"{self.name} = {value} is outside [{self.lower}, {self.upper}] {self.units}")
        if self.integer and v != round(v):
            raise ValueError(f"{self.name} must be a whole number, got {value}")
        return v


@dataclass(frozen=True)
class Option:
    """A declared non-numeric setting of a rule set (a scope, a material list, a side).

    `parse` turns the value given in case.toml (or `default` when none is) into what the rule
    uses, and raises ValueError with a plain message when the value is not acceptable.
    """

    name: str
    default: Any
    doc: str
    parse: Callable[[Any], Any] = field(default=lambda v: v)


@dataclass(frozen=True)
class DiagnosisHints:
    """How `caveflow diagnose` treats a rule set, declared once as `RuleSet.diagnosis`.

    * `parameters`: the ones it fits, each with the (lower, upper) range to search. None:
      every fittable parameter within its declared bounds. Keep it to one or two: each fit
      costs ensembles.
    * `options`: discrete alternatives of options tried before the fit (e.g. which side of
      the footprint a boundary is on).
    * `scoped`: is the rule's `scope` also tried on parts of the footprint (the drawpoints
      located out of bounds, the neighbourhoods of the worst)? None: yes if it has a scope
      option; False for a mechanism that acts across the whole footprint by nature.
    * `step`: the fit's first step (CMA-ES's sigma) in units of each parameter's range, from
      the best of the probes: broad (0.3) where the objective is flat and rough between them,
      local where it falls in a narrow valley (two parameters that together set when
      dilution arrives).
    * `log_scale`: parameters searched on the logarithm of their value (probes, steps and the
      fitted surface in log units): a range spanning orders of magnitude whose effect goes as
      its inverse (a rate whose effect comes after 1/rate tonnes). Their ranges must be positive.
    * `effort`: the fit's evaluations, and its polish's, as a multiple of the diagnosis's
      `max_evaluations`: more for a rule whose objective is rough at the scale of its whole
      effect, so that a few evaluations would miss much better points.
    * `baseline`: the rule belongs to the base model (FlowSim's arching and surface flow): the
      diagnosis refits its fittable parameters with the flow exponent and never names it as a
      left-out mechanism.
    """

    parameters: Mapping[str, tuple[float, float]] | None = None
    options: Mapping[str, tuple[Any, ...]] = field(default_factory=dict)
    scoped: bool | None = None
    step: float = 0.3
    log_scale: tuple[str, ...] = ()
    effort: int = 1
    baseline: bool = False

    def ranges(self, parameters: tuple[Parameter, ...]) -> dict[str, tuple[float, float]]:
        """The fitted parameters' search ranges (every fittable one within its bounds by default)."""
        if self.parameters:
            return dict(self.parameters)
        return {p.name: (p.lower, p.upper) for p in parameters if p.fittable}


# attributes a rule set once declared one by one; `check_rule_set` refuses them, naming the
# `DiagnosisHints` fields that hold the same settings
_LOOSE_HINTS = ("diagnosis_parameters", "diagnosis_options", "diagnosis_scoped", "diagnosis_step",
                "diagnosis_log_scale", "diagnosis_effort")


class RuleSet:
    """Base class of flow rule sets; see the module docstring for the declaration."""

    name: ClassVar[str] = ""
    summary: ClassVar[str] = ""
    source: ClassVar[str] = ""
    parameters: ClassVar[tuple[Parameter, ...]] = ()
    options: ClassVar[tuple[Option, ...]] = ()
    reads: ClassVar[tuple[str, ...]] = ()
    writes: ClassVar[tuple[str, ...]] = ()
    kernel_gate: ClassVar[str | None] = None
    # the name of an integer parameter that is FlowSim's arching threshold (eq. 5): the walk
    # then applies the rule itself from void counts it keeps as voids move (much faster than a
    # gate that counts the 3 x 3 x 2 block at every step); see model.void_counts
    kernel_void_threshold: ClassVar[str | None] = None
    # may a forced release at a hung-up opening (secondary blasting) ignore this gate?
    # True for an arch, False for a physical barrier such as an unbroken cave back
    gate_releasable: ClassVar[bool] = True
    # a rule that writes `state` between shifts and can itself keep the walk's void counts
    # right for the cells it changes: when `RunContext.void_counts_to_keep()` gives the counts
    # it must update them (model.void_counts) as it writes; then
    # the grid is not compared with a copy every shift to find what changed
    keeps_void_counts: ClassVar[bool] = False
    enabled_by_default: ClassVar[bool] = False
    # the left-out mechanism this rule set is a form of, when the diagnosis names it (e.g. fine
    # dilution moving through the grid and fine dilution reporting at the drawpoint are both
    # fines migration); empty: the rule set's own name
    mechanism: ClassVar[str] = ""
    # how `caveflow diagnose` fits this rule as a candidate left-out mechanism
    diagnosis: ClassVar[DiagnosisHints] = DiagnosisHints()

    def __init__(self, values: Mapping[str, Any] | None = None) -> None:
        values = dict(values or {})
        known = {p.name for p in self.parameters} | {o.name for o in self.options}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown parameter(s) {unknown} for rule '{self.name}'; "
                             f"it takes {sorted(known) or 'none'}")
        self.values: dict[str, float] = {p.name: p.check(values.get(p.name, p.default))
                                         for p in self.parameters}
        self.settings: dict[str, Any] = {}
        for o in self.options:
            try:
                self.settings[o.name] = o.parse(values.get(o.name, o.default))
            except ValueError as exc:
                raise ValueError(f"{o.name}: {exc}") from exc
        # the options as given (TOML values), for run.json and case fragments
        self.option_values = {o.name: values.get(o.name, o.default) for o in self.options}

    @classmethod
    def mechanism_name(cls) -> str:
        """The mechanism the diagnosis names when it selects this rule set."""
        return cls.mechanism or cls.name

    def __getitem__(self, name: str) -> Any:
        """A parameter's value, or an option's parsed setting."""
        if name in self.values:
            return self.values[name]
        return self.settings[name]

    def replay_key(self, case, n_shifts: int | None) -> Hashable | None:
        """What this rule with these settings does to a replay of `case`'s first `n_shifts`
        shifts (all of them for None), as a key: settings with equal keys replay alike, bit
        for bit (every draw, so grades, dilution and tonnes), and `caveflow diagnose`
        replays one of them for all. None: the rule changes nothing in those shifts (the
        replay is the case's without it). The default is the settings as given. A rule whose
        effect the grid resolves coarser than its settings (a reach taken in whole columns)
        overrides it; a key that merges settings which replay differently makes the
        diagnosis wrong, so when in doubt keep the default."""
        return (self.name, json.dumps({"values": self.values, "options": self.option_values}, sort_keys=True,
                                      default=repr))

    def kernel_params(self) -> np.ndarray:
        """Parameter values in declared order, as passed to the kernel gate."""
        return np.array([self.values[p.name] for p in self.parameters], dtype=np.float64)

    def grid_padding(self, case) -> Any:
        """Cells this rule adds beyond `case`'s block model, as a `block_model.Padding` or a
        tuple of them, laid in order (an exhausted sector the user's model leaves out), or None
        (the default). Asked before the grid is laid; the run's grid and case then hold the
        padded model."""
        return None

    @classmethod
    def diagnosis_alternatives(cls, tried: list[tuple[dict[str, Any], float]]) -> list[dict[str, Any]]:
        """More alternatives for `caveflow diagnose` to try, given those of
        `DiagnosisHints.options` (and scopes) tried at the probes: (settings, the least
        calibration deviance at their probes), best first. They are tried at the same probes,
        fitted right after the best alternative (before the next best), and count among the
        alternatives the evidence pays for.
        For a setting worth trying only where the first tries point to it (a corner where
        the two best sides meet). Default: none."""
        return []

    @classmethod
    def fit_range(cls, case, parameter: Parameter) -> tuple[float, float] | None:
        """The range calibration searches for fittable `parameter` on `case` (default: its
        declared bounds), or None when the case cannot tell its values apart (e.g. an angle
        the grid's cells do not resolve): then it is not fitted."""
        return (parameter.lower, parameter.upper)

    @classmethod
    def conceal_at_random(cls, case, rng) -> dict[str, Any] | None:
        """Settings (case.toml keys under `rules.NAME`) that switch this rule on in `case`
        (its drawpoints table, geometry and block model) so that it leaves a visible but not
        gross trace, drawn at random from `rng` (a numpy Generator): how
        `caveflow synth` and the blind trials conceal it. None (the default): the rule is
        not offered for concealment."""
        return None

    @classmethod
    def acts_on(cls, case, settings: Mapping[str, Any]) -> list[str]:
        """The ids of the drawpoints this rule acts on directly in `case` with `settings`:
        the scope's when it is a list of ids, else every drawpoint. Override for a rule that
        acts on a part of the footprint by other settings (a side, a region)."""
        scope = settings.get("scope", "all")
        if isinstance(scope, list | tuple):
            return [str(s) for s in scope]
        return [str(i) for i in case.drawpoints["id"]]

    def setup(self, run: RunContext) -> None:
        """Called once after the grid is laid and before the first shift."""

    def before_shift(self, run: RunContext, shift: int) -> None:
        """Called before the draw of each shift."""

    def after_shift(self, run: RunContext, shift: int) -> None:
        """Called after the draw of each shift (whole-array rules act here)."""

    def report_draw(self, run: RunContext, shift: int, tonnes: np.ndarray, metal: np.ndarray,
                    dilution_t: np.ndarray, pct_column: np.ndarray) -> None:
        """Called after a shift's draw is tallied and before dilution entry and shut-off are
        decided from it: per drawpoint the tonnes drawn (t), metal (t x grade) and dilution
        tonnes (t), and % of ore column drawn. A rule may alter `metal` and `dilution_t` in
        place (material reported at the drawpoint that did not come from the grid); the
        tonnes stay the grid's."""


def resolve_gate(path: str) -> Any:
    """Import "package.module:function" and return the function."""
    module_name, _, func = path.partition(":")
    if not module_name or not func:
        raise ValueError(f"kernel_gate '{path}' must look like 'package.module:function'")
    return getattr(importlib.import_module(module_name), func)


@dataclass
class RuleCheck:
    """The problems found in one rule set's declaration (empty when it is sound)."""

    name: str
    problems: list[str] = field(default_factory=list)


def check_rule_set(cls: Any) -> RuleCheck:
    """Check a rule-set class against the declaration contract of this module."""
    check = RuleCheck(getattr(cls, "name", repr(cls)) or repr(cls))
    p = check.problems
    if not (isinstance(cls, type) and issubclass(cls, RuleSet)):
        p.append("is not a subclass of caveflow.core.plugin.rules.RuleSet")
        return check
    if not cls.name or not cls.name.isidentifier():
        p.append(f"name {cls.name!r} must be a non-empty identifier")
    if not cls.summary.strip():
        p.append("has no summary line")
    if not cls.source.strip():
        p.append("does not state the source of its physics")
    if not (cls.__doc__ or "").strip():
        p.append("has no docstring")
    if not isinstance(cls.mechanism, str) or (cls.mechanism and not cls.mechanism.isidentifier()):
        p.append(f"mechanism {cls.mechanism!r} must be empty (the rule's own name) or an identifier")
    seen = set()
    for par in cls.parameters:
        if not isinstance(par, Parameter):
            p.append(f"parameter {par!r} is not a Parameter")
            continue
        if par.name in seen:
            p.append(f"parameter {par.name} is declared twice")
        seen.add(par.name)
        if not par.units.strip() or not par.doc.strip():
            p.append(f"parameter {par.name} lacks units or a doc line")
        if not par.lower <= par.default <= par.upper:
            p.append(f"parameter {par.name}: default {par.default} outside [{par.lower}, {par.upper}]")
        if par.name == "enabled":
            p.append("'enabled' is reserved for switching the rule on and off")
    for opt in cls.options:
        if not isinstance(opt, Option):
            p.append(f"option {opt!r} is not an Option")
            continue
        if opt.name in seen or opt.name == "enabled":
            p.append(f"option {opt.name} clashes with a parameter or 'enabled'")
        seen.add(opt.name)
        if not opt.doc.strip():
            p.append(f"option {opt.name} lacks a doc line")
        try:
            opt.parse(opt.default)
        except Exception as exc:  # noqa: BLE001 - a default that does not parse is a declaration bug
            p.append(f"option {opt.name}: default {opt.default!r} does not parse: {exc}")
    loose = [a for a in _LOOSE_HINTS if hasattr(cls, a)]
    if loose:
        p.append(f"{', '.join(loose)}: declare them as diagnosis = DiagnosisHints(...) "
                 "(the fields drop the 'diagnosis_' prefix)")
    hints = cls.diagnosis
    if not isinstance(hints, DiagnosisHints):
        p.append(f"diagnosis {hints!r} is not a DiagnosisHints")
        hints = DiagnosisHints()
    step = hints.step
    if isinstance(step, bool) or not isinstance(step, (int, float)) or not 0 < step <= 1:
        p.append(f"diagnosis step {step!r} must be a number in (0, 1]: a share of each parameter's range")
    effort = hints.effort
    if isinstance(effort, bool) or not isinstance(effort, int) or effort < 1:
        p.append(f"diagnosis effort {effort!r} must be a whole number of 1 or more: a multiple of the fit's evaluations")
    declared = {q.name for q in cls.parameters}
    ranges = hints.ranges(cls.parameters)
    for name in ranges:
        if name not in declared:
            p.append(f"diagnosis parameters name {name!r}, which the rule does not declare")
    for name in hints.log_scale:
        if name not in ranges:
            p.append(f"diagnosis log_scale names {name!r}, which the diagnosis does not fit")
        elif not ranges[name][0] > 0:
            p.append(f"diagnosis log_scale: {name}'s range {ranges[name]} must be positive to search its logarithm")
    settable = {o.name for o in cls.options} | declared
    for name in hints.options:
        if name not in settable:
            p.append(f"diagnosis options name {name!r}, which the rule does not declare")
    for f in (*cls.reads, *cls.writes):
        if f not in FIELDS:
            p.append(f"reads or writes unknown grid field '{f}' (known: {sorted(FIELDS)})")
    if cls.kernel_void_threshold is not None:
        par = next((q for q in cls.parameters if q.name == cls.kernel_void_threshold), None)
        if par is None or not par.integer or par.lower < 1 or par.upper > 18:
            p.append(f"kernel_void_threshold {cls.kernel_void_threshold!r} must name an integer "
                     "parameter within [1, 18] (voids of a 3 x 3 x 2 block)")
    if cls.kernel_gate is not None:
        try:
            gate = resolve_gate(cls.kernel_gate)
        except Exception as exc:  # noqa: BLE001 - any import failure is a declaration problem
            p.append(f"kernel_gate {cls.kernel_gate!r} cannot be imported: {exc}")
        else:
            if not hasattr(gate, "py_func") and not (numba.config.DISABLE_JIT and callable(gate)):
                p.append(f"kernel_gate {cls.kernel_gate!r} is not a numba-compiled function")
    return check
