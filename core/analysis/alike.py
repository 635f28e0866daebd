"""Configurations that replay alike: one replay for all of them.

A diagnosis evaluates hundreds of configurations of one case, and some replay exactly alike:
lateral dilution's reaches that take in the same columns, brow-wear rates that widen no
opening in the shifts replayed (`RuleSet.replay_key`). `ReplayKey` maps a configuration (its
overrides of the case) to a key equal for configurations that replay alike, bit for bit;
`AlikeReplays` keeps an objective's value for each key and number of realisations, so each
is replayed once. The values are those the replays would give: a search that uses it takes
the same path and reaches the same result, on fewer replays.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Hashable
from typing import Any

from ..inputs.case import Case, CaseTables, read_config
from .ensemble import run_ensembles
from .executor import Executor


class ReplayKey:
    """`key(overrides)`: the case's configuration with `overrides`, all but its rules as given,
    and each rule it switches on as that rule's `replay_key` for the first `n_shifts`
    shifts (the rules that change nothing left out). Where the overrides change what the
    tables are read from, or the configuration cannot be read, the overrides themselves
    (nothing is merged: the replay says what is wrong)."""

    def __init__(self, case: Case, registry, n_shifts: int | None) -> None:
        self.case, self.registry, self.n_shifts = case, registry, n_shifts
        self.tables = CaseTables.key(case.path, case.config)

    def __call__(self, overrides: tuple[str, ...]) -> Hashable:
        from ..engine.simulate import instantiate_rules

        try:
            path, config = read_config(self.case.path, list(overrides))
            if CaseTables.key(path, config) != self.tables:
                return ("as given", overrides)
            case = dataclasses.replace(self.case, config=config)
            rules = tuple(k for r in instantiate_rules(case, self.registry)
                          if (k := r.replay_key(case, self.n_shifts)) is not None)
        except ValueError:  # a case error: the replay reports it
            return ("as given", overrides)
        rest = {k: v for k, v in config.items() if k != "rules"}
        return (json.dumps(rest, sort_keys=True, default=repr), rules)


class AlikeReplays:
    """`objective` of the ensembles of configurations of the case at `case_path` (the first
    `n_shifts` shifts, the case's `seed`), one replay of K realisations per `key` and K: a
    configuration whose key was replayed on K before takes that value."""

    def __init__(self, case_path: str, seed: int, executor: Executor, n_shifts: int | None,
                 objective: Callable[[Any], float], key: Callable[[tuple[str, ...]], Hashable]) -> None:
        self.case_path, self.seed, self.executor, self.n_shifts = case_path, seed, executor, n_shifts
        self.objective, self.key = objective, key
        self.values: dict[tuple[Hashable, int], float] = {}
        self.alike = 0  # configurations served without a replay

    def evaluate(self, configurations: list[tuple[str, ...]], k: int) -> list[tuple[float, bool]]:
        """(value, whether it was replayed here) per configuration, in order; configurations
        with one key in one call are replayed once."""
        keys = [(self.key(tuple(c)), k) for c in configurations]
        todo = {}
        for conf, key in zip(configurations, keys, strict=True):
            if key not in self.values and key not in todo:
                todo[key] = tuple(conf)
        if todo:
            ensembles = run_ensembles(self.case_path, self.seed, k, list(todo.values()), self.executor, self.n_shifts)
            for key, ens in zip(todo, ensembles, strict=True):
                self.values[key] = float(self.objective(ens))
        out, first = [], set(todo)
        for key in keys:
            replayed = key in first
            first.discard(key)
            out.append((self.values[key], replayed))
        self.alike += sum(1 for _, replayed in out if not replayed)
        return out
