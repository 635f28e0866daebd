"""Checkpoints of a replay at shift boundaries, and resuming from them.

A checkpoint is one file, `<folder>/run.ckpt`, written to a temporary file beside it and
renamed over it, so the file on disk is always a whole checkpoint (the last one taken):

* a first line of JSON, the header: the format, the caveflow version, the identity of the
  replay (the case's files and configuration after `--set`, the schedule replayed, the seed,
  the rule sets with their origins and parameters) and the shift it was taken after;
* then the replay's state, pickled and compressed with zstd: the run context (grid,
  footprint, cumulative tonnes, events), the rule sets, the engine's loop state (tonnes owed,
  draws per drawpoint, status, the shut-off windows, the tallies so far) and the walk's void
  counts and wake queue.

The rule sets are pickled in one graph with the context, so a rule's references into the
grid or the footprint are references again after a resume, and its own state (counters,
random generators, arrays) comes back with it. A rule set holding something pickle cannot
take (an open file, a socket) implements `__getstate__` / `__setstate__`: that is the hook
by which a plugin saves and restores its state. The case, its configuration and tables, and
the in-situ arrays read from its block model are not written: they are named (pickle's
persistent ids) and taken from the resumed replay's own reading of the case, which the
header has shown to be the same case.

The random streams need no state of their own: the walk's are keyed by (seed, drawpoint,
draws so far), the shift order's by (seed, shift) and the rule wakes' by (seed, shift).

A checkpoint is a pickle: loading one runs what it names. Resume only checkpoints you made.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import zstandard

from ..errors import CaseError

# 2: the walk's arching counts are masks of the voids round each cell (model.void_counts), not counts
FORMAT = 2
MAGIC = "caveflow-checkpoint"
FILE = "run.ckpt"
FOLDER = ".caveflow-checkpoint"  # in the run's --out


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("caveflow")
    except PackageNotFoundError:
        return "0+unknown"


def replay_identity(case: Any, seed: int, rules_info: list[dict[str, Any]]) -> dict[str, str]:
    """What a checkpoint must match to be resumed, each as a short hash (by what it names,
    so a refusal can say which differs): the case's files (case.toml's text and each table's
    size and modification time), its configuration as resolved (after `--set`), the schedule
    replayed (after `--shifts`), the seed, and the rule sets."""
    from ..inputs.case import CaseTables

    def h(text: str) -> str:
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    files = [case.path.read_text() if case.path.is_file() else "", CaseTables.key(case.path, case.config)]
    schedule = pd.util.hash_pandas_object(case.schedule[["shift", "drawpoint", "tonnes"]], index=False)
    return {
        "case files": h(json.dumps(files)),
        "configuration": h(json.dumps(case.config, sort_keys=True, default=str)),
        "schedule": h(hashlib.sha256(schedule.to_numpy().tobytes()).hexdigest()),
        "seed": str(int(seed)),
        "rule sets": h(json.dumps(rules_info, sort_keys=True, default=str)),
    }


@dataclass
class Restored:
    """A checkpoint read back: the shift index to continue from and the pickled objects."""

    next_index: int
    shift: int
    state: dict[str, Any]


class Checkpoints:
    """Where a replay writes its checkpoints (`folder`), how often (`every` shifts; 0: never,
    or on resume as often as the interrupted run did) and whether it resumes from the one
    there (`resume`: with none there, the replay starts from the first shift)."""

    def __init__(self, folder: str | Path, every: int = 0, resume: bool = False,
                 keep: dict[str, Any] | None = None) -> None:
        if every < 0:
            raise ValueError(f"checkpoint interval {every}: expected a whole number of shifts >= 0")
        self.folder = Path(folder)
        self.every = int(every)
        self.resume = resume and self.folder.joinpath(FILE).is_file()
        # objects outside the replay whose state goes with it (an observer saving the cave's
        # state at chosen shifts): their attributes are written and, on resume, restored
        self.keep = dict(keep or {})
        self.path = self.folder / FILE
        self.written = 0  # checkpoints this replay wrote
        self.resumed_after: int | None = None  # the shift the replay resumed after, if it did

    def due(self, index: int, n_shifts: int) -> bool:
        """After the shift at `index` (0-based, of `n_shifts`): take a checkpoint? Never after
        the last one: the outputs follow at once."""
        return self.every > 0 and (index + 1) % self.every == 0 and index + 1 < n_shifts

    def write(self, identity: dict[str, str], next_index: int, shift: int, state: dict[str, Any],
              named: dict[int, str]) -> None:
        """Write a checkpoint taken after `shift` (the loop continues at `next_index`); objects
        whose id is in `named` are written as their name (module docstring)."""
        header = {"format": FORMAT, "magic": MAGIC, "caveflow": _version(), "identity": identity,
                  "next_index": int(next_index), "shift": int(shift), "every": self.every}
        state = state | {"kept": {name: vars(obj) for name, obj in self.keep.items()}}
        self.folder.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f"{FILE}.{os.getpid()}.tmp")
        try:
            with open(tmp, "wb") as f:
                f.write((json.dumps(header) + "\n").encode())
                with zstandard.ZstdCompressor(level=3, threads=-1).stream_writer(f, closefd=False) as z:
                    _Pickler(z, named).dump(state)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except pickle.PicklingError as exc:
            tmp.unlink(missing_ok=True)
            raise CaseError(self.path, f"cannot checkpoint this run: {exc}. A rule set holding what pickle "
                            "cannot save implements __getstate__ and __setstate__") from None
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise CaseError(self.path, f"cannot write a checkpoint here: {exc.strerror or exc}") from None
        self.written += 1

    def read(self, identity: dict[str, str], named: dict[str, Any]) -> Restored:
        """The checkpoint in the folder, checked against this replay's `identity`; names in
        `named` resolve to this replay's objects. A missing, foreign or damaged checkpoint is
        refused (CaseError, exit 2), naming what differs."""
        with open(self.path, "rb") as f:
            first = f.readline()
            try:
                header = json.loads(first)
                assert header.get("magic") == MAGIC
            except (ValueError, AssertionError, AttributeError):
                raise CaseError(self.path, "not a caveflow checkpoint") from None
            if header.get("format") != FORMAT or header.get("caveflow") != _version():
                raise CaseError(self.path, f"checkpoint written by caveflow {header.get('caveflow')} (format "
                                f"{header.get('format')}); this is caveflow {_version()} (format {FORMAT}): "
                                "a checkpoint resumes only in the version that wrote it")
            theirs = header.get("identity", {})
            differ = [k for k in identity if theirs.get(k) != identity[k]]
            if differ:
                raise CaseError(self.path, "checkpoint of another replay: its " + ", ".join(differ) +
                                (" differ" if len(differ) > 1 else " differs") + " from this run's")
            try:
                with zstandard.ZstdDecompressor().stream_reader(f) as z:
                    state = _Unpickler(io.BufferedReader(z), named).load()
            except (zstandard.ZstdError, EOFError, pickle.UnpicklingError, KeyError) as exc:
                raise CaseError(self.path, f"damaged checkpoint ({exc}); remove it to start again") from None
        for name, attributes in state.pop("kept", {}).items():
            if name in self.keep:
                vars(self.keep[name]).update(attributes)
        self.every = self.every or int(header.get("every", 0))
        self.resumed_after = int(header["shift"])
        return Restored(int(header["next_index"]), int(header["shift"]), state)

    def finish(self) -> None:
        """The replay's outputs are written: its checkpoint, and any part-written one of a
        run killed while writing it, are no longer needed."""
        shutil.rmtree(self.folder, ignore_errors=True)


class _Pickler(pickle.Pickler):
    def __init__(self, file, named: dict[int, str]) -> None:
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self.named = named

    def persistent_id(self, obj: Any) -> str | None:
        return self.named.get(id(obj))


class _Unpickler(pickle.Unpickler):
    def __init__(self, file, named: dict[str, Any]) -> None:
        super().__init__(file)
        self.named = named

    def persistent_load(self, pid: str) -> Any:
        return self.named[pid]
