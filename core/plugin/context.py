"""What a rule set or an observer sees of a run: `RunContext` (the run in progress),
`ShiftTally` (one shift's figures) and `RunResult` (the finished run).

The engine fills them; rules read the case, the grid and the footprint, write grid fields
they declare (`RuleSet.writes`), and act on the walk only through `RunContext`'s methods:
`request_wakes` after changing cells, `void_counts_to_keep` for a rule that keeps FlowSim's
arching counts right itself, and `add_event` for events of their own.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from ..inputs.case import Case
from ..model.grid import GridState
from .rules import RuleSet

if TYPE_CHECKING:  # pragma: no cover - the engine builds the footprint
    from ..engine.footprint import Footprint


@dataclass
class WalkLink:
    """The engine's side of what rules may ask of the void walk between shifts (filled and
    read by the engine; rules reach it through `RunContext`'s methods only)."""

    # 1 for every column (flat index i * ny + j) whose pile top the walk may have moved since
    # the rules last acted; cleared after the shift's rules
    touched_columns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint8))
    # FlowSim's arching counts (model.void_counts' layout) when the counted arching rule is on
    void_counts: np.ndarray | None = None
    # every rule that writes `state` keeps `void_counts` right itself (RuleSet.keeps_void_counts);
    # otherwise the engine finds the changed cells each shift
    rules_keep_counts: bool = False
    # voids can stall in the mass (arching, or gate rules in the walk)
    voids_stall: bool = False
    # cells rules changed this shift (flat index * 2, + 1 for a cell now rock), to wake the
    # stalled voids round them
    pending_wakes: list[np.ndarray] = field(default_factory=list)


@dataclass
class RunContext:
    """What rules and observers see of a run in progress.

    Arrays per drawpoint are index-aligned with `footprint.ids`; tonnes are t, lengths m."""

    case: Case
    config: dict[str, Any]
    grid: GridState
    footprint: Footprint
    seed: int
    rules: list[RuleSet]
    dilution_codes: np.ndarray
    shift: int = -1
    # cumulative tonnes drawn per drawpoint (t) up to the shift in progress
    cum_tonnes: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # events of the run so far: (shift, drawpoint index, kind, value, detail); rules add
    # their own kinds with `add_event`
    events: list[tuple[int, int, str, float, str]] = field(default_factory=list)
    _walk: WalkLink = field(default_factory=WalkLink, repr=False)  # the engine's, see WalkLink

    @property
    def touched_columns(self) -> np.ndarray:
        """1 for each column (flat index i * ny + j) whose pile top (highest granular cell)
        the walk may have moved since the rules last acted (read-only for rules)."""
        return self._walk.touched_columns

    @property
    def voids_stall(self) -> bool:
        """True when voids can stall in the mass (arching, or gate rules in the walk): a rule
        that changes cells between shifts must then `request_wakes` for them."""
        return self._walk.voids_stall

    def void_counts_to_keep(self) -> np.ndarray | None:
        """The arching counts a rule declaring `keeps_void_counts` must update as it turns
        cells into voids or rock (`model.void_counts.add_to_void_counts`), or None when the
        engine re-counts the changed cells itself (then the rule must leave counts alone)."""
        return self._walk.void_counts if self._walk.rules_keep_counts else None

    def request_wakes(self, changed: np.ndarray) -> None:
        """A rule changed these cells (flat index * 2 + 1 if now rock, + 0 if now air/void):
        after the shift's rules, the walk climbs the stalled voids round them that may now
        move, as it does after its own moves."""
        if self._walk.voids_stall and len(changed):
            self._walk.pending_wakes.append(np.array(changed, np.int64))

    def add_event(self, drawpoint: int, kind: str, value: float, detail: str) -> None:
        """Log an event of the shift in progress at drawpoint index `drawpoint`."""
        self.events.append((self.shift, int(drawpoint), kind, float(value), detail))

    def rule(self, name: str) -> RuleSet | None:
        """The run's rule set called `name`, if it is on."""
        return next((r for r in self.rules if r.name == name), None)

    def dilution_by_code(self) -> np.ndarray:
        """True for each material code (`grid.materials` order) that counts as dilution."""
        out = np.zeros(len(self.grid.materials), bool)
        out[self.dilution_codes] = True
        return out


@dataclass
class ShiftTally:
    """One shift's figures per drawpoint (t, %, status codes), index-aligned with
    `RunContext.footprint.ids`."""

    shift: int
    scheduled: np.ndarray
    tonnes: np.ndarray
    grade: np.ndarray
    dilution_pct: np.ndarray
    cum_tonnes: np.ndarray
    pct_column: np.ndarray
    status: np.ndarray


@dataclass
class RunResult:
    """Everything a run produced; `draw` and `events` follow the contract's tables."""

    draw: pd.DataFrame
    events: pd.DataFrame
    extraction: pd.DataFrame       # one row per drawn cell: shift, drawpoint index, origin
    context: RunContext
    wall_s: float
    void_steps: int
    rules: list[dict[str, Any]] = field(default_factory=list)
    # where the wall time went (s): `setup` (grid, footprint, rules' set-up), `void_walk` (the
    # compiled kernel), `rule:NAME` (each rule's hooks between shifts), `tally` (the rest)
    timing: dict[str, float] = field(default_factory=dict)
    # the compiled void walk: its module, and the entry points this process compiled rather
    # than loaded from numba's cache (empty when every one loaded)
    kernel: dict[str, Any] = field(default_factory=dict)
