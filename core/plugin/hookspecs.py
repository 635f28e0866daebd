"""Every hook a caveflow plugin can implement (pluggy project name: ``caveflow``).

A plugin is a module or object with functions marked `@hookimpl` and named like the specs
below. The built-in rule sets are registered through the same manager as
third-party plugins, which are found through the entry-point group ``caveflow``::

    [project.entry-points.caveflow]
    my_rules = "my_package.rules"

Rule sets (the physics) are offered by `caveflow_rule_sets` and switched on per case in
`case.toml`. The other hooks observe a run (for sinks such as a live viewer or a custom
logger); they are called on every registered plugin, in registration order.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import pluggy

if TYPE_CHECKING:  # pragma: no cover
    from .context import RunContext, RunResult, ShiftTally

PROJECT = "caveflow"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@hookspec
def caveflow_rule_sets() -> list[Any]:
    """Return the rule-set classes this plugin offers (subclasses of `caveflow.core.plugin.rules.RuleSet`).

    Each is checked against the declaration contract (`caveflow.core.plugin.rules.check_rule_set`);
    one that fails is reported and skipped. A name already taken (built-in rules first) is
    reported and the later one skipped.
    """


@hookspec
def caveflow_run_started(run: RunContext) -> None:
    """Called once when a run has laid its grid and set up its rules, before the first shift."""


@hookspec
def caveflow_shift_finished(run: RunContext, tally: ShiftTally) -> None:
    """Called after every shift with that shift's per-drawpoint tally (read-only)."""


@hookspec
def caveflow_run_finished(run: RunContext, result: RunResult) -> None:
    """Called once after the last shift with the finished result, before outputs are written."""
