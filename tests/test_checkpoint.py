"""Checkpoint and resume of a replay (engine.checkpoint): a run stopped after a checkpoint and
resumed gives the uninterrupted run's result to the bit, with every built-in rule set's own
state; the command killed with SIGKILL at random points (between checkpoints, while one is
written, while the outputs are moved in) and resumed writes the same bytes; a checkpoint of
another case, seed or version is refused."""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from caveflow.core.engine import checkpoint as ck
from caveflow.core.engine.checkpoint import FOLDER, Checkpoints
from caveflow.core.engine.simulate import simulate
from caveflow.core.errors import CaseError
from caveflow.core.inputs.case import load_case
from conftest import SHIPPED, run_cli, write_case

# run.json records how the run went, not what it computed: these keys differ between any two runs
HOW_IT_WENT = ("command", "wall_time_s", "timing_s", "kernel", "checkpoints")


class _Stopped(BaseException):
    """Stands for a kill: raised once a number of checkpoints are on disk."""


def _stop_after(monkeypatch, n: int) -> None:
    write = Checkpoints.write

    def stopping(self, *args, **kwargs):
        write(self, *args, **kwargs)
        if self.written >= n:
            raise _Stopped

    monkeypatch.setattr(Checkpoints, "write", stopping)


def _same(a, b) -> None:
    pd.testing.assert_frame_equal(a.draw, b.draw, check_exact=True)
    pd.testing.assert_frame_equal(a.events, b.events, check_exact=True)
    pd.testing.assert_frame_equal(a.extraction, b.extraction, check_exact=True)
    assert a.void_steps == b.void_steps
    assert np.array_equal(a.context.grid.state, b.context.grid.state)
    assert np.array_equal(a.context.grid.origin, b.context.grid.origin)


RULES = {
    "arching and surface flow": [],
    "brow wear": ["rules.brow_wear.enabled=true", "rules.brow_wear.rate_m_per_kt=20"],
    "cave direction": ["rules.cave_direction.enabled=true", "rules.cave_direction.back_height_m=3",
                       "rules.cave_direction.rate_m_per_shift=0.05"],
    "fines migration": ["rules.fines_migration.enabled=true", "rules.fines_migration.percolation=0.6"],
    "lateral dilution outside the model": ["rules.lateral_dilution.enabled=true", 'rules.lateral_dilution.side="west"',
                                           "rules.lateral_dilution.reach_m=2.5",
                                           'rules.lateral_dilution.sector="outside"'],
    "no arching": ["rules.arching.enabled=false", "rules.surface_flow.enabled=false"],
}


@pytest.mark.parametrize("name", list(RULES))
def test_a_resumed_replay_is_the_uninterrupted_one_to_the_bit(tmp_path, monkeypatch, name):
    folder = write_case(tmp_path / "case", shifts=90, drawpoints=((1.5, 4.0), (6.0, 4.0), (10.0, 4.0)),
                        tonnes=[3.0, 5.0, 2.0])
    whole = simulate(load_case(folder, RULES[name]), seed=3)
    with monkeypatch.context() as m:
        _stop_after(m, 2)
        with pytest.raises(_Stopped):
            simulate(load_case(folder, RULES[name]), seed=3, checkpoints=Checkpoints(tmp_path / "ck", every=17))
    again = Checkpoints(tmp_path / "ck", resume=True)
    assert again.resume and again.every == 0
    resumed = simulate(load_case(folder, RULES[name]), seed=3, checkpoints=again)
    assert again.resumed_after == 33 and again.every == 17  # the interval is the interrupted run's
    _same(whole, resumed)


def _interrupted(tmp_path, monkeypatch):
    """A 40-shift case whose seed-3 run stopped after its first checkpoint (every 10 shifts,
    into tmp_path / "ck"); returns the case folder."""
    folder = write_case(tmp_path / "case", shifts=40)
    with monkeypatch.context() as m:
        _stop_after(m, 1)
        with pytest.raises(_Stopped):
            simulate(load_case(folder), seed=3, checkpoints=Checkpoints(tmp_path / "ck", every=10))
    return folder


def test_a_checkpoint_of_another_replay_is_refused_naming_what_differs(tmp_path, monkeypatch):
    folder = _interrupted(tmp_path, monkeypatch)
    with pytest.raises(CaseError, match="its seed differs"):
        simulate(load_case(folder), seed=4, checkpoints=Checkpoints(tmp_path / "ck", resume=True))
    with pytest.raises(CaseError, match="configuration differs"):
        simulate(load_case(folder, ["flow.n=2.5"]), seed=3, checkpoints=Checkpoints(tmp_path / "ck", resume=True))
    with pytest.raises(CaseError, match="schedule differs"):
        case = load_case(folder)
        case.schedule = case.schedule[case.schedule["shift"] < 30]
        simulate(case, seed=3, checkpoints=Checkpoints(tmp_path / "ck", resume=True))
    monkeypatch.setattr(ck, "_version", lambda: "9.9.9")
    with pytest.raises(CaseError, match="written by caveflow .* this is caveflow 9.9.9"):
        simulate(load_case(folder), seed=3, checkpoints=Checkpoints(tmp_path / "ck", resume=True))


def test_a_damaged_checkpoint_is_refused(tmp_path, monkeypatch):
    folder = _interrupted(tmp_path, monkeypatch)
    path = tmp_path / "ck" / ck.FILE
    path.write_bytes(path.read_bytes()[:-200])
    with pytest.raises(CaseError, match="damaged checkpoint"):
        simulate(load_case(folder), seed=3, checkpoints=Checkpoints(tmp_path / "ck", resume=True))
    path.write_bytes(b"hello\n")
    with pytest.raises(CaseError, match="not a caveflow checkpoint"):
        simulate(load_case(folder), seed=3, checkpoints=Checkpoints(tmp_path / "ck", resume=True))


# --- the command, killed with SIGKILL ----------------------------------------------------------

SHIFTS = "240"
EVERY = "30"

# a `caveflow run` that kills itself at a chosen point: after its n-th checkpoint, half way
# through writing its n-th checkpoint, or after moving n output files into --out
KILLER = """
import os, signal, sys
import caveflow.core.engine.checkpoint as ck
import caveflow.core.reporting.outputs as outputs
where, n = sys.argv[1], int(sys.argv[2])
def die():
    os.kill(os.getpid(), signal.SIGKILL)
if where == "after_checkpoint":
    write = ck.Checkpoints.write
    def after(self, *a, **k):
        write(self, *a, **k)
        if self.written >= n:
            die()
    ck.Checkpoints.write = after
elif where == "in_checkpoint":
    class Pickler(ck._Pickler):
        calls = 0
        def dump(self, obj):
            Pickler.calls += 1
            if Pickler.calls >= n:
                super().dump({"part": obj["loop"]})  # some bytes of the state, then the kill
                die()
            super().dump(obj)
    ck._Pickler = Pickler
elif where == "in_outputs":
    replace, moved = os.replace, [0]
    def replacing(a, b):
        replace(a, b)
        if os.path.dirname(os.fspath(b)).endswith("out"):
            moved[0] += 1
            if moved[0] >= n:
                die()
    outputs.os.replace = replacing
from caveflow.core.cli import main
sys.exit(main(sys.argv[3:]))
"""


def _run_args(out: Path, *more: str) -> list[str]:
    return ["run", str(SHIPPED), "--out", str(out), "--shifts", SHIFTS, "--quiet", *more]


def _killed(tmp_path: Path, where: str, n: int, out: Path) -> None:
    script = tmp_path / "killer.py"
    script.write_text(KILLER)
    done = subprocess.run([sys.executable, str(script), where, str(n), *_run_args(out, "--checkpoint-every", EVERY)],
                          capture_output=True, text=True)
    assert done.returncode == -signal.SIGKILL, done.stderr


def _files(out: Path) -> dict[str, bytes]:
    return {f.name: f.read_bytes() for f in sorted(out.iterdir()) if f.is_file()}


def _what_it_computed(run_json: bytes) -> dict:
    rec = json.loads(run_json)
    for key in HOW_IT_WENT:
        rec.pop(key, None)
    return rec


def _assert_same_outputs(out: Path, reference: Path) -> None:
    got, want = _files(out), _files(reference)
    assert sorted(got) == sorted(want)
    for name in want:
        if name == "run.json":
            assert _what_it_computed(got[name]) == _what_it_computed(want[name])
        else:
            assert got[name] == want[name], f"{name} differs after resume"
    assert not (out / FOLDER).exists(), "the checkpoint outlived the outputs"
    assert not list(out.parent.glob(f".{out.name}.*")), "a killed run's work folder was left"


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "out"
    done = run_cli(*_run_args(out))
    assert done.returncode == 0, done.stderr
    return out


@pytest.mark.long(40)
@pytest.mark.parametrize("where,n", [("after_checkpoint", 3), ("in_checkpoint", 1), ("in_checkpoint", 3),
                                     ("in_outputs", 4)])
def test_a_run_killed_and_resumed_writes_the_uninterrupted_bytes(tmp_path, uninterrupted, where, n):
    out = tmp_path / "out"
    _killed(tmp_path, where, n, out)
    if where == "in_outputs":
        assert not (out / "run.json").exists()  # moved in last: a half-moved --out has none
    done = run_cli(*_run_args(out, "--resume"))
    assert done.returncode == 0, done.stderr
    rec = json.loads((out / "run.json").read_text())["checkpoints"]
    resumed_from = {"after_checkpoint": 3, "in_checkpoint": n - 1, "in_outputs": 7}[where]
    if resumed_from:
        assert rec["resumed_after_shift"] == resumed_from * int(EVERY) - 1, rec
    else:
        assert "resumed_after_shift" not in rec and "no checkpoint" in done.stderr
    _assert_same_outputs(out, uninterrupted)


@pytest.mark.long(20)
def test_a_run_killed_at_random_times_and_resumed_writes_the_uninterrupted_bytes(tmp_path, uninterrupted):
    """SIGKILL from outside at random moments (seeded, as fractions of the uninterrupted
    command's wall time: in start-up, the replay, its checkpoints or the outputs) of a run
    checkpointing every 10 shifts, started again with --resume after each of three kills,
    then left to finish."""
    exe = Path(sys.executable).parent / "caveflow"
    t0 = time.perf_counter()
    done = subprocess.run([str(exe), *_run_args(tmp_path / "timed")], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    assert done.returncode == 0, done.stderr
    rng = random.Random(36)
    out = tmp_path / "out"
    args = [str(exe), *_run_args(out, "--checkpoint-every", "10", "--resume")]
    for attempt in range(4):
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            proc.wait(timeout=None if attempt == 3 else rng.uniform(0.3, 1.0) * wall)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
        proc.wait()
        err = proc.stderr.read()
        if proc.returncode != -signal.SIGKILL:
            assert proc.returncode == 0, err
            break
    _assert_same_outputs(out, uninterrupted)


def test_bad_checkpoint_options_exit_2(tmp_path):
    done = run_cli("run", str(SHIPPED), "--out", str(tmp_path / "o"), "--checkpoint-every", "0")
    assert done.returncode == 2 and "--checkpoint-every 0" in done.stderr
    done = run_cli("run", str(SHIPPED), "--out", str(tmp_path / "o"), "--resume", "--rerun-save", "x.rrd")
    assert done.returncode == 2 and "cannot be resumed" in done.stderr


def test_saved_states_of_shifts_before_the_checkpoint_come_back_on_resume(tmp_path, monkeypatch):
    """--save-state keeps the cave's state at chosen shifts in an observer outside the replay:
    the checkpoint carries it, so a state saved before the kill is in the resumed run's outputs."""
    from caveflow.core.cli import main

    case = write_case(tmp_path / "case", shifts=80)
    args = ["run", str(case), "--quiet", "--save-state", "20,70"]
    assert main([*args, "--out", str(tmp_path / "whole")]) == 0
    with monkeypatch.context() as m:
        _stop_after(m, 2)
        with pytest.raises(_Stopped):
            main([*args, "--out", str(tmp_path / "resumed"), "--checkpoint-every", "25"])
    assert main([*args, "--out", str(tmp_path / "resumed"), "--resume"]) == 0
    for name in ("state_shift_20.parquet", "state_shift_70.parquet", "draw.parquet"):
        assert (tmp_path / "resumed" / name).read_bytes() == (tmp_path / "whole" / name).read_bytes()
