"""Finding plugins and their rule sets: one pluggy manager for built-in and third-party code.

`load_registry()` registers the built-in rule modules, then every entry point of the group
``caveflow``. A plugin that fails to import, whose hook raises, or whose rule sets break the
declaration contract is reported (a warning and a line in `Registry.problems`) and skipped;
it never stops a run that does not need it. Names are unique: built-ins come first, and a
later rule set with a taken name is reported and skipped.
"""

from __future__ import annotations

import importlib
import os
import warnings
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any

import pluggy

from . import hookspecs
from .rules import RuleSet, check_rule_set

ENTRY_POINT_GROUP = "caveflow"
BUILTIN_MODULES = (
    "caveflow.plugins.arching",
    "caveflow.plugins.surface_flow",
    "caveflow.plugins.brow_wear",
    "caveflow.plugins.cave_direction",
    "caveflow.plugins.fines_migration",
    "caveflow.plugins.lateral_dilution",
    "caveflow.plugins.fines_entry",
    "caveflow.plugins.foreign_truths",  # truths for proving the diagnosis; declare nothing fittable
)


class PluginWarning(UserWarning):
    """A plugin could not be loaded or one of its rule sets was skipped."""


@dataclass
class Registry:
    """The plugin manager and the rule sets it offers, with where each came from."""

    manager: pluggy.PluginManager
    rule_sets: dict[str, type[RuleSet]] = field(default_factory=dict)
    origins: dict[str, str] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    def report(self, message: str) -> None:
        self.problems.append(message)
        warnings.warn(message, PluginWarning, stacklevel=3)

    def collect_rule_sets(self) -> None:
        """Ask every plugin for its rule sets, one plugin at a time, so one bad plugin is skipped."""
        self.rule_sets.clear()
        self.origins.clear()
        for impl in self.manager.hook.caveflow_rule_sets.get_hookimpls():  # registration order
            plugin = impl.plugin_name
            try:
                offered = list(impl.function() or [])
            except Exception as exc:  # noqa: BLE001 - a broken plugin must not stop the host
                self.report(f"plugin '{plugin}': caveflow_rule_sets() raised {exc!r}; skipped")
                continue
            for cls in offered:
                check = check_rule_set(cls)
                if check.problems:
                    self.report(f"plugin '{plugin}': rule set {check.name!r} skipped: "
                                + "; ".join(check.problems))
                    continue
                if cls.name in self.rule_sets:
                    self.report(f"plugin '{plugin}': rule set name '{cls.name}' is already taken by "
                                f"'{self.origins[cls.name]}'; skipped")
                    continue
                self.rule_sets[cls.name] = cls
                self.origins[cls.name] = plugin

    def register(self, plugin: Any, name: str | None = None) -> None:
        """Register a plugin object or module (tests use this inline) and refresh the rule sets."""
        self.manager.register(plugin, name=name)
        self.collect_rule_sets()

    def unregister(self, name: str) -> None:
        self.manager.unregister(name=name)
        self.collect_rule_sets()


NO_PLUGINS_ENV = "CAVEFLOW_NO_PLUGINS"  # set (to anything but "" or "0"): built-in rules only


def load_registry(*, entry_point_plugins: bool | None = None) -> Registry:
    """A registry with the built-in rule sets and, unless disabled, third-party entry points:
    by default they are loaded unless `$CAVEFLOW_NO_PLUGINS` is set (`caveflow --no-plugins`
    sets it, so worker processes inherit it), for a run third-party code cannot touch."""
    if entry_point_plugins is None:
        entry_point_plugins = os.environ.get(NO_PLUGINS_ENV, "") in ("", "0")
    pm = pluggy.PluginManager(hookspecs.PROJECT)
    pm.add_hookspecs(hookspecs)
    registry = Registry(pm)
    for module_name in BUILTIN_MODULES:
        pm.register(importlib.import_module(module_name), name=module_name)
    if entry_point_plugins:
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            if pm.get_plugin(ep.name) is not None or pm.is_blocked(ep.name):
                continue
            try:
                plugin = ep.load()
                pm.register(plugin, name=ep.name)
            except Exception as exc:  # noqa: BLE001 - a broken plugin must not stop the host
                dist = getattr(ep, "dist", None)
                where = f" (from {dist.name} {dist.version})" if dist is not None else ""
                registry.report(f"plugin '{ep.name}'{where} failed to load: {exc!r}; skipped")
    registry.collect_rule_sets()
    return registry
