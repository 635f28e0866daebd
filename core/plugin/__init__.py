"""The plugin boundary: what a rule set declares (`RuleSet`, `Parameter`, `Option`,
`DiagnosisHints`), the hooks (`hookimpl`), the registry that finds built-in and third-party
plugins, scopes, and what a rule sees of a run (`RunContext`, `ShiftTally`, `RunResult`).

A plugin imports what it needs from here (and from `caveflow.core.model` for the grid):

    from caveflow.core.plugin import DiagnosisHints, Parameter, RuleSet, hookimpl

This layer imports only `model` and `inputs`: a plugin never reaches the engine.
"""

from .context import RunContext, RunResult, ShiftTally
from .hookspecs import hookimpl
from .rules import DiagnosisHints, Option, Parameter, RuleSet
from .scope import Scope, nearest_drawpoints, scope_option

__all__ = ["DiagnosisHints", "Option", "Parameter", "RuleSet", "RunContext", "RunResult", "Scope", "ShiftTally",
           "hookimpl", "nearest_drawpoints", "scope_option"]
