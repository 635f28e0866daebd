"""Live state of a replay in the Rerun viewer (rerun-sdk 0.41, extra `caveflow[rerun]`).

`RerunSink` is an observer plugin (hooks `caveflow_run_started`, `caveflow_shift_finished`,
`caveflow_run_finished`): the engine knows nothing of it. Every `every` shifts (and at the
last) it logs, on the time lines `shift` (sequence) and `date` (the schedule's, when it has
one):

* ``cave/drawpoints``: the drawpoints as points at their openings, labelled with their ids,
  coloured by status (open, diluting, shut, hung up: an annotation context gives the legend);
* ``cave/moved``: the rock that has moved from its in-situ cell, as a voxel cloud coloured by
  material (dilution materials warm, the others cool), subsampled to at most `max_points`
  (every k-th moved cell in grid order, so a frame is reproducible);
* ``cave/surface``: the free surface, the top of the broken pile, as a mesh on at most
  `surface_side` x `surface_side` columns, each vertex coloured by the material at the top;
* ``series/grade``, ``series/dilution_pct``, ``series/pct_column``: per drawpoint, one line
  each (named by the drawpoint id), the value of its last shift drawn;
* ``events``: every event (dilution entry, shut-off, hang-up, arch broken, ...) as a text
  log at the shift it happened, whether or not that shift is a logged frame (sent in one
  batch with each frame).

The grid is only read, between shifts, on the engine's thread: the sink takes each frame's
arrays and hands them to a writer (`rerun_log`). With `--rerun-save` and `--rerun-connect`
that is a child process which imports the SDK (a second or more of CPU, paid while the case loads),
opens the recording and logs on CPU time the replay leaves idle; `benchmarks/run.py --only
rerun` measures what streaming costs.

`view_run(out_dir, stream)` logs a finished run's outputs (draw and event tables, Parquet or
MCAP) the same way, without the voxel cloud and surface (a run's outputs hold no grid state).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numba
import numpy as np
import pandas as pd

from ..errors import CaseError
from ..model.grid import GRANULAR
from ..plugin.hookspecs import hookimpl
from .rerun_log import (
    METRICS,
    STATUS_COLOURS,
    event_lines,
    log_drawpoints_static,
    log_grid_box,
    require_rerun,
)

ORE_COLOURS = ((70, 130, 200), (60, 170, 170), (120, 110, 210), (90, 160, 110))
DILUTION_COLOURS = ((205, 80, 50), (180, 120, 60), (220, 170, 60), (160, 70, 90))
FRAMES = 400  # default: about this many frames per run, so a multi-year replay stays smooth
MAX_POINTS = 20_000
BUDGET = 0.02  # default: logging takes at most about this share of the engine thread's time
SURFACE_SIDE = 120
PENDING_MAX = 256  # shifts kept between folds of the series' last values


def default_every(n_shifts: int, frames: int = FRAMES) -> int:
    """Shifts between logged frames so a run of `n_shifts` gives about `frames` frames."""
    return max(1, math.ceil(n_shifts / frames))


def material_colours(materials: Sequence[str], dilution: Sequence[str]) -> np.ndarray:
    """(n_materials, 3) uint8: dilution materials warm, the others cool, each distinct."""
    out = np.zeros((len(materials), 3), np.uint8)
    n_dil = n_ore = 0
    for code, name in enumerate(materials):
        if name in dilution:
            out[code] = DILUTION_COLOURS[n_dil % len(DILUTION_COLOURS)]
            n_dil += 1
        else:
            out[code] = ORE_COLOURS[n_ore % len(ORE_COLOURS)]
            n_ore += 1
    return out


@numba.njit(cache=True, nogil=True)
def count_moved(origin):
    """Cells holding rock that is not in its own in-situ cell (origin >= 0 and != the cell)."""
    flat = origin.reshape(-1)
    n = 0
    for f in range(flat.shape[0]):
        o = flat[f]
        if o >= 0 and o != f:
            n += 1
    return n


@numba.njit(cache=True, nogil=True)
def moved_sample(origin, material, stride, origin_m, cell_m, xyz, mat):
    """Every `stride`-th moved cell in grid order: its centroid (m) into `xyz` (float32, k x 3)
    and the material code of its rock into `mat`; returns how many were written (<= k).
    `origin_m`, `cell_m`: the grid's first centroid and cell sizes."""
    flat = origin.reshape(-1)
    _, ny, nz = origin.shape
    seen = 0
    m = 0
    for f in range(flat.shape[0]):
        o = flat[f]
        if o >= 0 and o != f:
            if seen % stride == 0 and m < xyz.shape[0]:
                i = f // (ny * nz)
                j = (f // nz) % ny
                k = f % nz
                xyz[m, 0] = origin_m[0] + cell_m[0] * i
                xyz[m, 1] = origin_m[1] + cell_m[1] * j
                xyz[m, 2] = origin_m[2] + cell_m[2] * k
                mat[m] = material[o]
                m += 1
            seen += 1
    return m


@numba.njit(cache=True, nogil=True)
def surface_tops(state, origin, ii, jj):
    """Pile height (cells: 1 + index of the highest granular cell, 0 if none) and the in-situ
    origin of that top cell (-1 if none) of the columns (ii[a], jj[b])."""
    nz = state.shape[2]
    h = np.zeros((ii.shape[0], jj.shape[0]), np.int64)
    top = np.full((ii.shape[0], jj.shape[0]), -1, np.int64)
    for a in range(ii.shape[0]):
        for b in range(jj.shape[0]):
            for k in range(nz - 1, -1, -1):
                if state[ii[a], jj[b], k] == GRANULAR:
                    h[a, b] = k + 1
                    top[a, b] = origin[ii[a], jj[b], k]
                    break
    return h, top


def _dates(schedule: pd.DataFrame) -> dict[int, Any]:
    """Shift -> datetime64[ns] of the `date` time line: each shift's first date given (none
    without a `date` column; a shift whose date does not parse is left off)."""
    if "date" not in schedule:
        return {}
    # the first dated row of each shift (cheaper than a groupby over every row)
    firsts = schedule.loc[schedule["date"].notna(), ["shift", "date"]].drop_duplicates("shift")
    when = pd.to_datetime(firsts["date"], errors="coerce").to_numpy("datetime64[ns]")
    ok = ~np.isnat(when)
    return dict(zip(firsts["shift"].to_numpy()[ok].tolist(), when[ok], strict=True))


class RerunSink:
    """Observer plugin streaming a run through a `writer` (see the module docstring): a
    `rerun_log.FrameWriter` on a recording stream of this process, or a
    `rerun_log.ProcessWriter` whose child process logs. The sink only takes each frame's
    arrays from the grid, between shifts, on the engine's thread.

    Frames: with `every`, exactly every `every` shifts, plus the first and the last (what a
    test or a movie wants). By default (`every=None`) at most one frame each
    `default_every` shifts (about `FRAMES` a run), and only once the run has spent
    `1 / budget` times the last frame's cost since it: logging then takes at most about
    `budget` of the engine thread's time whatever the case's size (a small case replays
    thousands of shifts a second, and a frame costs milliseconds). Which shifts become frames
    then depends on the machine's speed; the run's results never do.
    `max_points`: the voxel cloud's bound; `surface_side`: most surface vertices per axis."""

    def __init__(self, writer, *, every: int | None = None, max_points: int = MAX_POINTS,
                 surface_side: int = SURFACE_SIDE, budget: float = BUDGET) -> None:
        if every is not None and every < 1:
            raise ValueError("every must be >= 1")
        self.writer = writer
        self.every = every
        self.max_points = int(max_points)
        self.surface_side = int(surface_side)
        self.budget = float(budget)
        self.frames: list[int] = []  # shifts logged as frames
        self.seconds = 0.0           # engine-thread time spent logging
        self.closed = False

    # -- hooks ------------------------------------------------------------------------------
    @hookimpl
    def caveflow_run_started(self, run) -> None:
        t0 = time.perf_counter()
        case, grid, fp = run.case, run.grid, run.footprint
        geom = grid.geometry
        shifts = case.schedule["shift"].to_numpy()
        self.last_shift = int(shifts.max()) if len(shifts) else 0
        self.step = self.every or default_every(int(len(np.unique(shifts))))
        self.ids = list(fp.ids)
        self.n_events = 0
        self.since = 0
        self.next_at = 0.0
        self.colours = material_colours(grid.materials, run.config["dilution_materials"])
        self.xyz = np.empty((self.max_points, 3), np.float32)
        self.mat = np.empty(self.max_points, np.uint8)
        self.geom_origin = np.array(geom.origin, np.float64)
        self.geom_cell = np.array(geom.cell_size, np.float64)
        dps = case.drawpoints.set_index("id").loc[fp.ids]
        dp_xyz = np.stack([dps["x"], dps["y"], dps["z"]], 1).astype(np.float32)
        self.last = {m: np.full(fp.n, np.nan) for m in METRICS}
        self.pending: list[tuple[np.ndarray, ...]] = []
        nx, ny, _ = geom.shape
        self.si = np.unique(np.linspace(0, nx - 1, min(nx, self.surface_side)).round().astype(np.int64))
        self.sj = np.unique(np.linspace(0, ny - 1, min(ny, self.surface_side)).round().astype(np.int64))
        sx = np.repeat(geom.origin[0] + geom.cell_size[0] * self.si, len(self.sj)).astype(np.float32)
        sy = np.tile(geom.origin[1] + geom.cell_size[1] * self.sj, len(self.si)).astype(np.float32)
        lower = [geom.lower_edge(a) for a in range(3)]
        size = np.subtract([geom.upper_edge(a) for a in range(3)], lower).tolist()
        radii = np.maximum(fp.width / 2, 0.5 * min(geom.cell_size[:2])).astype(np.float32)
        self.writer.start(case.name, self.ids, _dates(case.schedule), lower, size, dp_xyz, radii,
                          0.5 * min(geom.cell_size), (len(self.si), len(self.sj)), sx, sy)
        self.seconds += time.perf_counter() - t0
        self._frame(run, int(shifts.min()) if len(shifts) else 0, np.zeros(fp.n, np.int64))

    @hookimpl
    def caveflow_shift_finished(self, run, tally) -> None:
        t0 = time.perf_counter()
        # the tally's arrays are the shift's own: kept, and folded into the last values at
        # the next frame in one vectorised pass (per shift this costs an append)
        self.pending.append((tally.tonnes, *(getattr(tally, m) for m in METRICS)))
        if len(self.pending) >= PENDING_MAX:
            self._fold()
        self.since += 1
        self.seconds += time.perf_counter() - t0
        due = self.since >= self.step and (self.every is not None or t0 >= self.next_at)
        if due or tally.shift == self.last_shift:
            self.since = 0
            self._frame(run, tally.shift, tally.status)

    @hookimpl
    def caveflow_run_finished(self, run, result) -> None:
        t0 = time.perf_counter()
        self._events(run)
        self.writer.flush()
        self.seconds += time.perf_counter() - t0
        # in run.json's timing_s: engine-thread time spent logging
        result.timing["rerun_logging"] = self.seconds

    def _fold(self) -> None:
        """Bring `last` (each drawpoint's value at its last shift drawn) up to date with the
        shifts kept since the previous fold."""
        if not self.pending:
            return
        drew = np.stack([p[0] for p in self.pending]) > 0
        k = drew.shape[0]
        for n, metric in enumerate(METRICS, 1):
            v = np.stack([p[n] for p in self.pending])
            ok = np.isfinite(v) & (drew | (metric == "pct_column"))
            seen = ok.any(axis=0)
            row = k - 1 - np.argmax(ok[::-1], axis=0)
            cols = np.flatnonzero(seen)
            self.last[metric][cols] = v[row[cols], cols]
        self.pending.clear()

    def finish(self) -> None:
        """The run is over: a child logging process may end the recording now, while its
        owner writes the outputs; `close` then waits for it."""
        if not self.closed:
            self.writer.finish()

    def close(self) -> None:
        """Finish the recording (an .rrd file gets its footer; a child process is waited
        for): the owner of the sink calls this once the run is over, or has failed."""
        if not self.closed:
            self.closed = True
            self.writer.close()

    # -- taking frames ----------------------------------------------------------------------
    def _events(self, run) -> None:
        """Hand the events since the last call to the writer, in one batch, as they are: the
        writer takes them apart and formats their lines (in the child process, not on the
        engine's thread: formatting tens of thousands of hang-ups costs far more than
        pickling them as tuples for the child)."""
        new = run.events[self.n_events:]
        self.n_events = len(run.events)
        if new:
            self.writer.events(new)

    def _frame(self, run, shift: int, status: np.ndarray) -> None:
        """The frame at `shift`: copies of the drawpoints' status and series, the voxel
        cloud's sample and the surface (nothing of the grid itself is kept)."""
        t0 = time.perf_counter()
        grid = run.grid
        geom = grid.geometry
        self.frames.append(int(shift))
        self._events(run)
        self._fold()
        stride = max(1, math.ceil(count_moved(grid.origin) / self.max_points))
        m = moved_sample(grid.origin, grid.insitu_material, stride, self.geom_origin, self.geom_cell,
                         self.xyz, self.mat)
        h, top = surface_tops(grid.state, grid.origin, self.si, self.sj)
        zs = (geom.lower_edge(2) + geom.cell_size[2] * h.ravel()).astype(np.float32)
        top = top.ravel()
        surface_colour = self.colours[grid.insitu_material[np.maximum(top, 0)]]
        surface_colour[top < 0] = 90
        self.writer.frame(int(shift), np.array(status, np.uint16),
                          {metric: v.copy() for metric, v in self.last.items()},
                          self.xyz[:m].copy(), self.colours[self.mat[:m]], zs, surface_colour)
        cost = time.perf_counter() - t0
        self.seconds += cost
        if len(self.frames) > 1:  # the first frame loads the compiled helpers: not a frame's cost
            self.next_at = time.perf_counter() + cost / self.budget


def _read_table(out: Path, name: str) -> pd.DataFrame | None:
    p = out / f"{name}.parquet"
    return pd.read_parquet(p) if p.is_file() else None


def _mcap_tables(path: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The draw records and events of a run's `events.mcap` (see outputs.write_mcap)."""
    import json

    from mcap.reader import make_reader

    draw, events = [], []
    with open(path, "rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages():
            body = json.loads(message.data)
            if channel.topic == "/draw":
                draw.extend(body["records"])
            elif channel.topic.startswith("/events/"):
                events.append(body)
    return pd.DataFrame(draw), pd.DataFrame(events)


class RunTables(NamedTuple):
    """A finished run's outputs as `view` needs them."""

    folder: Path
    draw: pd.DataFrame
    events: pd.DataFrame
    drawpoints: pd.DataFrame
    record: dict


def run_tables(out_dir: str | Path) -> RunTables:
    """(draw, events, drawpoints, run record) of a finished run's output folder. The draw and
    event tables come from the Parquet files, else from `events.mcap`; drawpoint positions from
    `drawpoints.parquet`, else from the case named in `run.json`."""
    import json

    from ..inputs.case import load_case

    out = Path(out_dir)
    if not out.is_dir():
        raise CaseError(out, "no such run folder (expected the --out folder of `caveflow run`)")
    record_path = out / "run.json"
    record = json.loads(record_path.read_text()) if record_path.is_file() else {}
    draw, events = _read_table(out, "draw"), _read_table(out, "events")
    if draw is None or events is None:
        mcap = out / "events.mcap"
        if not mcap.is_file():
            raise CaseError(out, "neither draw.parquet and events.parquet nor events.mcap: not a run's outputs")
        m_draw, m_events = _mcap_tables(mcap)
        draw = m_draw if draw is None else draw
        events = m_events if events is None else events
    for col in ("shift", "drawpoint"):
        if col not in draw:
            raise CaseError(out / "draw.parquet", f"no column '{col}'", column=col)
    dps = _read_table(out, "drawpoints")
    if dps is None:
        case_path = record.get("case")
        if not case_path or not Path(case_path).exists():
            raise CaseError(out, "no drawpoints.parquet, and the case named in run.json "
                            f"({case_path or 'none'}) is not here: cannot place the drawpoints")
        dps = load_case(case_path).drawpoints
    return RunTables(out, draw, events, dps, record)


def view_run(tables: RunTables, stream) -> dict[str, int]:
    """Log a finished run's outputs (`run_tables`) to `stream`, columns at once
    (`send_columns`). Returns the counts logged: shifts, drawpoints, events."""
    rr = require_rerun()
    draw, events, dps, record = tables.draw, tables.events, tables.drawpoints, tables.record
    ids = list(dict.fromkeys(dps["id"].astype(str)))
    dps = dps.assign(id=dps["id"].astype(str)).set_index("id").loc[ids]
    draw = draw.assign(drawpoint=draw["drawpoint"].astype(str))
    unknown = sorted(set(draw["drawpoint"]) - set(ids))
    if unknown:
        raise CaseError(tables.folder / "draw.parquet", f"drawpoints not in the drawpoint table: {unknown[:5]}",
                        column="drawpoint")
    shifts = np.sort(draw["shift"].unique()).astype(np.int64)
    pos = {d: i for i, d in enumerate(ids)}
    col = draw["drawpoint"].map(pos).to_numpy()
    row = np.searchsorted(shifts, draw["shift"].to_numpy())
    times = [rr.TimeColumn("shift", sequence=shifts)]
    if "date" in draw and draw["date"].notna().any():
        d = pd.to_datetime(draw.groupby("shift")["date"].first().reindex(shifts), errors="coerce")
        if d.notna().all():
            times.append(rr.TimeColumn("date", timestamp=d.to_numpy().astype("datetime64[ns]")))

    def held(values: np.ndarray) -> np.ndarray:
        """(shifts, drawpoints): each drawpoint's value at its rows, held until its next."""
        m = np.full((len(shifts), len(ids)), np.nan)
        m[row, col] = values
        return pd.DataFrame(m).ffill().to_numpy()

    st = stream
    st.log("cave", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    grid = record.get("grid") or {}
    if {"origin_m", "cell_size_m", "shape"} <= set(grid):  # the block model's extent, from run.json
        log_grid_box(rr, st, np.subtract(grid["origin_m"], np.multiply(grid["cell_size_m"], 0.5)),
                      np.multiply(grid["cell_size_m"], grid["shape"]), str((record.get("config") or {}).get("name", "")))
    width = dps["width"].to_numpy(np.float32) / 2 if "width" in dps else np.full(len(ids), 1.0, np.float32)
    log_drawpoints_static(rr, st, dps[["x", "y", "z"]].to_numpy(np.float32), ids, width)
    codes = {s: i for i, s in enumerate(STATUS_COLOURS)}
    status = held(draw["status"].map(codes).to_numpy(float) if "status" in draw else np.zeros(len(draw)))
    status = np.nan_to_num(status).astype(np.uint16)  # open until first drawn
    st.send_columns("cave/drawpoints", indexes=times,
                    columns=rr.Points3D.columns(class_ids=status.ravel()).partition([len(ids)] * len(shifts)))
    for metric in METRICS:
        if metric not in draw:
            continue
        values = draw[metric].to_numpy(float)
        if metric != "pct_column" and "tonnes" in draw:
            values = np.where(draw["tonnes"].to_numpy(float) > 0, values, np.nan)
        m = held(values)
        st.log(f"series/{metric}", rr.SeriesLines(names=ids, widths=1.0), static=True)
        st.send_columns(f"series/{metric}", indexes=times,
                        columns=rr.Scalars.columns(scalars=m.ravel()).partition([len(ids)] * len(shifts)))
    n_events = 0
    if len(events):
        ev = events.sort_values("shift", kind="stable")
        details = ev["detail"] if "detail" in ev else [""] * len(ev)
        text, level = event_lines(ev["drawpoint"], ev["kind"], ev["value"], details)
        ev_times = [rr.TimeColumn("shift", sequence=ev["shift"].to_numpy(np.int64))]
        st.send_columns("events", indexes=ev_times, columns=rr.TextLog.columns(text=text, level=level))
        n_events = len(ev)
    n_states = _log_saved_states(rr, st, tables)
    st.flush()
    return {"shifts": len(shifts), "drawpoints": len(ids), "events": n_events, "states": n_states}


def _log_saved_states(rr, st, tables: RunTables, max_points: int = 200_000) -> int:
    """The run's saved states (`run --save-state`, `state_shift_N.parquet`) as ``cave/state``
    at shift N: every cell whose rock has moved, at its centre, coloured by material
    (dilution warm, ore cool), every k-th of them beyond `max_points`."""
    states = sorted(tables.folder.glob("state_shift_*.parquet"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    if not states:
        return 0
    dilution = list((tables.record.get("config") or {}).get("dilution_materials") or [])
    for path in states:
        s = pd.read_parquet(path)
        moved = s[(s["material"] != "air") & s["origin_z"].notna() & ((s["origin_z"] - s["z"]).abs() > 1e-9)]
        moved = moved.iloc[:: max(1, int(np.ceil(len(moved) / max_points)))]
        names = sorted(moved["material"].unique())
        colours = material_colours(names, dilution)
        codes = moved["material"].map({n: i for i, n in enumerate(names)}).to_numpy(np.int64)
        st.set_time("shift", sequence=int(path.stem.rsplit("_", 1)[1]))
        st.log("cave/state", rr.Points3D(moved[["x", "y", "z"]].to_numpy(np.float32),
                                         colors=colours[codes] if len(codes) else np.zeros((0, 3), np.uint8)))
    return len(states)
