"""Many runs at once: one interface for ensembles, calibration, sweeps and diagnosis.

A *task* is a `RunTask`: a case (its path and `--set` overrides), a seed and optionally the
first N shifts. `run_task` replays it and returns the compact per-shift table that
comparisons need (`TASK_COLUMNS`) and the dilution-entry events. A task carries everything
that decides its result, and the walk's random streams depend only on the seed (see
`kernel_template`), so a task gives the same numbers on any executor, process or machine.

Executors map `run_task` over a list of tasks and return the results in the tasks' order:

* `SerialExecutor`: in this process (tests, one-off runs);
* `LocalExecutor`: a pool of worker processes on this machine, one per core by default
  (`concurrent.futures`, started with *spawn*: the parent holds threads, which `fork` would
  copy half-way);
* `DaskExecutor`: a Dask distributed cluster (`--scheduler tcp://host:8786`) for users who
  outgrow one machine; every worker needs caveflow installed and the case folder at the same
  path (a shared file system), as for any Dask job that reads files.

`make_executor(scheduler, workers)` picks one the way the command line does.
"""

from __future__ import annotations

import functools
import hashlib
import json
import multiprocessing
import os
import pickle
import shutil
import tempfile
import weakref
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import pandas as pd
import zstandard

from ..errors import SchedulerError

# the per-shift columns a task returns (the contract's draw table, trimmed)
TASK_COLUMNS = ["shift", "drawpoint", "tonnes", "grade", "dilution_pct", "pct_column", "scheduled_tonnes"]

# seeds of realisation r: the case's seed for r = 0 (so one realisation is `caveflow run`),
# then steps of a large odd constant (SplitMix64's increment: consecutive seeds are far apart
# after the kernel's hashing anyway; this keeps them distinct modulo 2^63)
SEED_STEP = 0x9E3779B97F4A7C15


def realisation_seed(case_seed: int, r: int) -> int:
    """The seed of realisation r of a case whose seed is `case_seed`."""
    return int((int(case_seed) + r * SEED_STEP) % (1 << 63))


@dataclass(frozen=True)
class RunTask:
    """One replay: the case at `case_path` with `overrides` (`section.key=value`), `seed`, and
    only the schedule's first `shifts` shifts if given."""

    case_path: str
    seed: int
    overrides: tuple[str, ...] = ()
    shifts: int | None = None
    recovery: bool = False  # also return what the run recovered (`recovery.achieved_recovery`)
    curve: bool = False     # also return its recovery curve (`recovery.mixing_and_recovery`)


@dataclass
class TaskResult:
    """What a task gives back: per drawpoint per shift drawn (`TASK_COLUMNS`), and the
    dilution-entry events (`shift`, `drawpoint`, `value` = % of column). With
    `task.recovery`: `recovery` (`recovery.achieved_recovery`: % of in-situ ore and metal
    recovered, dilution and height at shut-off) and `shutoffs` (the shut-off events); with
    `task.curve`: `curve` (the recovery curve by extracted height)."""

    task: RunTask
    draw: pd.DataFrame
    entries: pd.DataFrame
    wall_s: float = 0.0
    recovery: dict[str, float] | None = None
    shutoffs: pd.DataFrame | None = None
    curve: pd.DataFrame | None = None  # with `task.curve`: the recovery curve (recovery_curve.parquet)
    # the grid's rounding of the draw (t): one opening cell a drawpoint, what a replay that draws
    # its schedule whole may still owe at its end
    rounding_t: float = 0.0


def _load(case_path: str, overrides: tuple[str, ...]):
    """The case with `overrides`, its tables read once per worker for every configuration
    that shares them (`_tables`): a diagnosis replays hundreds of configurations of one case,
    and reading a small sector's tables takes as long as a replay of it. The configuration
    (cheap) is read every time, so an edited case file counts."""
    from ..inputs.case import assemble_case, read_config

    toml_path, config = read_config(case_path, list(overrides))
    return assemble_case(toml_path, config, _tables(toml_path, config))


_TABLES: dict[str, Any] = {}
TABLES_KEPT = 2  # cases whose tables a worker keeps (a mine's block model is large)


def _tables(toml_path, config):
    from ..inputs.case import CaseTables, read_tables

    key = CaseTables.key(toml_path, config)
    if key not in _TABLES:
        while len(_TABLES) >= TABLES_KEPT:
            _TABLES.pop(next(iter(_TABLES)))
        _TABLES[key] = read_tables(toml_path, config)
    return _TABLES[key]


@functools.lru_cache(maxsize=1)
def replay_registry():
    """One plugin registry per worker process: finding the entry points costs a tenth of a
    small sector's replay, and the diagnosis replays hundreds of them. The
    registry holds plugin modules and classes; a run's rule sets are instances of its own."""
    from ..plugin.registry import load_registry

    return load_registry()


_FIRST: list[tuple[pd.DataFrame, int, pd.DataFrame]] = []  # (schedule, n, its first n shifts)


def _first_shifts(schedule: pd.DataFrame, n: int) -> pd.DataFrame:
    """The rows of `schedule`'s first `n` shifts, kept for the last few (schedule, n): the
    schedule is a worker's shared table (`_tables`), and a diagnosis replays its calibration
    shifts hundreds of times (cutting them costs a third of a short replay)."""
    for kept, k, rows in _FIRST:
        if kept is schedule and k == n:
            return rows
    from ..inputs.tables import first_shifts

    rows = first_shifts(schedule, n)
    _FIRST.insert(0, (schedule, n, rows))
    del _FIRST[2 * TABLES_KEPT:]
    return rows


def run_task(task: RunTask) -> TaskResult:
    """Replay `task` (in whatever process this runs in) and return its compact result."""
    import copy

    from ..engine.simulate import simulate

    case = _load(task.case_path, task.overrides)
    if task.shifts is not None:
        case = copy.copy(case)
        case.schedule = _first_shifts(case.schedule, task.shifts)
    result = simulate(case, seed=task.seed, threads=1, registry=replay_registry())
    ev = result.events
    entries = ev.loc[ev["kind"] == "dilution_entry", ["shift", "drawpoint", "value"]].reset_index(drop=True)
    out = TaskResult(task, result.draw[TASK_COLUMNS], entries, result.wall_s,  # draw: a fresh table, RangeIndex
                     rounding_t=float(result.context.footprint.nominal_cell_t.sum()))
    if task.recovery:
        from .recovery import achieved_recovery

        out.recovery = achieved_recovery(result)
        out.shutoffs = ev.loc[ev["kind"] == "shut_off", ["shift", "drawpoint", "value"]].reset_index(drop=True)
    if task.curve:
        from .recovery import mixing_and_recovery

        out.curve = mixing_and_recovery(result)["recovery_curve"]
    return out


CONNECT_TIMEOUT_S = 10


class Executor(Protocol):
    """Runs `fn` over `items`, results in the items' order."""

    name: str

    def map(self, fn: Callable[[Any], Any], items: list[Any]) -> list[Any]: ...

    def close(self) -> None: ...


class SerialExecutor:
    """In this process, one task after another."""

    name = "serial"

    def map(self, fn: Callable[[Any], Any], items: list[Any]) -> list[Any]:
        return [fn(x) for x in items]

    def close(self) -> None:
        pass


class LocalExecutor:
    """Worker processes on this machine (default: one per core)."""

    name = "local"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = max(1, workers or os.cpu_count() or 1)
        self._pool: ProcessPoolExecutor | None = None

    def map(self, fn: Callable[[Any], Any], items: list[Any]) -> list[Any]:
        if len(items) <= 1 or self.workers == 1:
            return [fn(x) for x in items]
        if self._pool is None:
            self._pool = ProcessPoolExecutor(self.workers,
                                             mp_context=multiprocessing.get_context("spawn"))
        return list(self._pool.map(fn, items))

    def close(self) -> None:
        if self._pool is not None:
            # tasks not started are dropped (an interrupted map leaves them queued); the
            # running ones, a replay each, are waited for
            self._pool.shutdown(cancel_futures=True)
            self._pool = None


class DaskExecutor:
    """A Dask distributed cluster: `address` of its scheduler (tcp://host:8786), or a `Client`."""

    name = "dask"

    def __init__(self, address: Any) -> None:
        try:
            from distributed import Client
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise RuntimeError("--scheduler needs Dask distributed: pip install 'caveflow[dask]'") from exc
        self._own = not isinstance(address, Client)
        if self._own:
            try:
                self.client = Client(address, timeout=CONNECT_TIMEOUT_S)
            except (OSError, TimeoutError, ValueError) as exc:
                raise SchedulerError(f"--scheduler {address}: cannot reach a Dask scheduler there "
                                     f"within {CONNECT_TIMEOUT_S} s ({exc})") from exc
        else:
            self.client = address

    def map(self, fn: Callable[[Any], Any], items: list[Any]) -> list[Any]:
        # pure=False: two equal tasks are still two runs (Dask would otherwise run one)
        futures = self.client.map(fn, items, pure=False)
        return self.client.gather(futures)

    def close(self) -> None:
        if self._own:
            self.client.close()


def make_executor(scheduler: str | None = None, workers: int | None = None) -> Executor:
    """Dask if a scheduler address is given, else local processes (`workers`, default all cores)."""
    if scheduler:
        return DaskExecutor(scheduler)
    return LocalExecutor(workers)


JOURNAL = ".caveflow-journal"  # in a command's --out folder


class ReplayMemo:
    """An executor that remembers replays for one later request each: while `keeping`, every
    replay it runs is kept (zstd-compressed, in a temporary folder: at mine scale a replay's
    tables are tens of MB); a replay asked for again is served from what was kept (`served`
    counts them) and then forgotten. The diagnosis's successive halving keeps its first
    rung's replays this way: a candidate's whole fit, whose probes start with the same
    replays, runs only the ones the first rung did not."""

    def __init__(self, inner: Executor) -> None:
        self.inner = inner
        self.name = inner.name
        self.keeping = False
        self.served = 0
        self._kept: dict[str, Path] = {}
        self._folder: Path | None = None

    def map(self, fn: Callable[[Any], Any], items: list[Any]) -> list[Any]:
        if fn is not run_task or not all(isinstance(t, RunTask) for t in items):
            return self.inner.map(fn, items)
        keys = [repr(t) for t in items]
        out: list[Any] = [None] * len(items)
        todo = []
        for i, k in enumerate(keys):
            if k in self._kept:
                path = self._kept.pop(k)
                out[i] = pickle.loads(zstandard.decompress(path.read_bytes()))
                path.unlink()
                self.served += 1
            else:
                todo.append(i)
        if todo:
            for i, result in zip(todo, self.inner.map(fn, [items[i] for i in todo]), strict=True):
                out[i] = result
                if self.keeping:
                    if self._folder is None:
                        self._folder = Path(tempfile.mkdtemp(prefix="caveflow-memo-"))
                        # removed when forgotten, or with the memo, or at exit if a run fails
                        weakref.finalize(self, shutil.rmtree, self._folder, True)
                    path = self._folder / f"{hashlib.sha256(keys[i].encode()).hexdigest()[:32]}.zst"
                    path.write_bytes(zstandard.compress(pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL), 3))
                    self._kept[keys[i]] = path
        return out

    def forget(self) -> None:
        self._kept.clear()
        if self._folder is not None:
            shutil.rmtree(self._folder, ignore_errors=True)
            self._folder = None


class JournalExecutor:
    """An executor that keeps a journal of finished replays (`run_task` over `RunTask`s) in
    `folder`, one compressed file a replay, keyed by the task and its case's files (case.toml's
    text and each table's size and modification time), written as each batch of replays
    finishes. With `resume`, replays the journal holds are taken from it, not run again, so a
    search killed part way and started again reaches the result of an uninterrupted one (the
    replays are deterministic by their seed). Without `resume`, an old journal is cleared.
    Other functions pass through to `inner` unjournalled."""

    def __init__(self, inner: Executor, folder, resume: bool = False) -> None:
        self.inner, self.folder, self.resume = inner, Path(folder), resume
        self.name = inner.name
        self.reused = 0
        if not resume and self.folder.exists():
            shutil.rmtree(self.folder, ignore_errors=True)
        self._case_keys: dict[str, str] = {}

    def _case_key(self, case_path: str) -> str:
        if case_path not in self._case_keys:
            from ..inputs.case import CaseTables, read_config

            toml_path, config = read_config(case_path)
            material = [toml_path.read_text(), CaseTables.key(toml_path, config)]
            self._case_keys[case_path] = hashlib.sha256(json.dumps(material).encode()).hexdigest()
        return self._case_keys[case_path]

    def _key(self, task: RunTask) -> str:
        return hashlib.sha256(f"{self._case_key(task.case_path)}|{task!r}".encode()).hexdigest()[:32]

    def map(self, fn: Callable[[Any], Any], items: list[Any]) -> list[Any]:
        if fn is not run_task or not all(isinstance(t, RunTask) for t in items):
            return self.inner.map(fn, items)
        keys = [self._key(t) for t in items]
        out: list[Any] = [None] * len(items)
        todo = []
        for i, k in enumerate(keys):
            path = self.folder / f"{k}.pkl.zst"
            if self.resume and path.is_file():
                out[i] = pickle.loads(zstandard.decompress(path.read_bytes()))
                self.reused += 1
            else:
                todo.append(i)
        if todo:
            done = self.inner.map(fn, [items[i] for i in todo])
            self.folder.mkdir(parents=True, exist_ok=True)  # only once a replay has finished
            for i, result in zip(todo, done, strict=True):
                out[i] = result
                path = self.folder / f"{keys[i]}.pkl.zst"
                tmp = path.with_suffix(f".{os.getpid()}.tmp")
                tmp.write_bytes(zstandard.compress(pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL), 3))
                os.replace(tmp, path)  # a replay journalled whole or not at all
        return out

    def finish(self) -> None:
        """The command completed: its journal is no longer needed."""
        shutil.rmtree(self.folder, ignore_errors=True)

    def close(self) -> None:
        self.inner.close()
