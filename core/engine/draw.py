"""The draw of one shift through the compiled walk: void counts, regions and threads.

`ShiftDrawer` owns what the walk keeps between shifts and calls `kernel_template.draw_shift`:

* the void counts of FlowSim's arching rule (`VoidCounts`), kept right when rules change
  the grid between draws;
* regions: on a wide footprint the grid is cut along x into bands (`plan_regions`) whose
  drawpoints are drawn at the same time, one thread each. A band's voids touch only its own
  columns; a walk that would cross is parked and finished after the bands, in a fixed order,
  and drawpoints whose openings lie on a cut are drawn last. What a band draws depends only
  on its own cells, so the result is the same on any number of threads: the number of
  bands is a property of the case (the grid's width), never of the machine;
* the random streams are per draw (kernel_template), so a draw's rock is the same whichever
  thread runs it.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np

from ..model.grid import GridState
from ..model.void_counts import COUNT_DTYPE
from .footprint import Footprint
from .kernel_builder import compile_lock, queue_bits

FAR = 1 << 40
STREAM_RULE_WAKE = 0x5E  # random-stream purpose: voids woken by rules between shifts
# a band is at least this many cells wide along x; grids narrower than two bands draw serially
MIN_BAND_CELLS = 64
_compiled: set[tuple[str, str]] = set()  # (kernel module, entry point) compiled or loaded in this process


def read_only(a: np.ndarray) -> np.ndarray:
    """A read-only view of `a` (no copy). numba compiles a function again for a writable and
    a read-only array of the same type, and the in-situ arrays come either way as the case
    was read (the one mass of a uniform density is a writable copy, a case's shared tables
    are read-only, rules that rewrite them get writable copies): passed read-only always,
    the walk compiles once (each signature costs tens of seconds of a core)."""
    view = a.view()
    view.flags.writeable = False
    return view


class VoidCounts:
    """The void counts the walk's arching rule reads (`kernel_template.void_counts`).

    When rules change the grid between draws, the state the counts were made for is kept,
    and before each draw the 8-cell words that differ are found (numpy, a word at a time) and
    only their cells re-counted. Nothing is kept when arching is off or no rule writes state."""

    def __init__(self, kernel: Any, state: np.ndarray, threshold: int, rules_write_state: bool) -> None:
        self.kernel = kernel
        self.state = state
        self.on = threshold > 0
        self.counts = np.zeros(state.size if self.on else 1, COUNT_DTYPE)
        self.before: np.ndarray | None = None
        if self.on:
            kernel.void_counts(state, self.counts)
            if rules_write_state:
                self.before = state.copy()

    def refresh(self) -> None:
        if self.before is None:
            return
        n8 = self.state.size // 8 * 8
        now = self.state.reshape(-1)
        was = self.before.reshape(-1)
        words = np.flatnonzero(now[:n8].view(np.uint64) != was[:n8].view(np.uint64))
        if n8 < now.size and not np.array_equal(now[n8:], was[n8:]):
            words = np.append(words, n8 // 8)
        if len(words):
            self.kernel.refresh_void_counts(self.state, self.before, self.counts, words)

    def walked(self) -> None:
        """The walk kept the counts right: the grid as it is now is what they count."""
        if self.before is not None:
            np.copyto(self.before, self.state)


@dataclass(frozen=True)
class Region:
    """A band of columns: its voids act in columns lo..hi (i index); `mine` marks its drawpoints."""

    lo: int
    hi: int
    mine: np.ndarray  # uint8 per drawpoint


def plan_regions(nx: int, openings: np.ndarray, ny: int, nz: int, allowed: bool = True) -> tuple[list[Region], Region]:
    """The bands of a grid nx columns wide, and the serial remainder (drawpoints on a cut).

    Bands are cut at multiples of nx / R, R = nx // MIN_BAND_CELLS (at most 8). A band's voids
    touch columns lo - 2 .. hi + 2; one column between neighbouring bands is touched by
    neither (the wake queue's bit set packs 8 cells to a byte, and a byte may straddle two
    columns). One band (R = 1) is the plain serial walk."""
    n_dp = openings.shape[0]
    every = Region(-FAR, FAR, np.ones(n_dp, np.uint8))
    bands = min(8, nx // MIN_BAND_CELLS) if allowed else 1
    if bands < 2:
        return [every], Region(-FAR, FAR, np.zeros(n_dp, np.uint8))
    cols = np.where(openings >= 0, openings // (ny * nz), -1)
    lo_col = np.where(cols >= 0, cols, FAR).min(axis=1)
    hi_col = cols.max(axis=1)
    regions, taken = [], np.zeros(n_dp, bool)
    for lo, hi in band_bounds([round(b * nx / bands) for b in range(bands + 1)]):
        mine = (lo_col >= lo) & (hi_col <= hi)
        taken |= mine
        regions.append(Region(lo, hi, mine.astype(np.uint8)))
    return regions, Region(-FAR, FAR, (~taken).astype(np.uint8))


def band_bounds(cuts: list[int]) -> list[tuple[int, int]]:
    """(lo, hi) of the bands between consecutive `cuts` (the first and last open-ended): a
    band's voids act in lo..hi and touch lo - 2 .. hi + 2, leaving the column before each cut
    to neither band."""
    n = len(cuts) - 1
    return [(-FAR if b == 0 else cuts[b] + 2, FAR if b == n - 1 else cuts[b + 1] - 4) for b in range(n)]


def shifted_bands(nx: int, bands: int) -> list[tuple[int, int]]:
    """Bands cut half a band away from the first cuts: a walk parked at a first cut lies well
    inside one of these, so parked walks are finished in parallel too."""
    return band_bounds([0] + [round((b + 0.5) * nx / bands) for b in range(bands)] + [nx])


class ShiftDrawer:
    """Draws shifts on `grid` with `kernel` (see the module docstring)."""

    def __init__(self, kernel: Any, grid: GridState, fp: Footprint, weights: np.ndarray,
                 rule_params: tuple, arch_threshold: int, seed: np.uint64, *,
                 rules_write_state: bool, has_gates: bool, threads: int | None = None,
                 touched: np.ndarray | None = None, rule_wakes: bool) -> None:
        self.kernel = kernel
        self.grid = grid
        self.fp = fp
        self.weights = weights
        self.rule_params = rule_params
        self.threshold = int(arch_threshold)
        self.seed = seed
        # one mass for every cell (a block model with no density column) is kept as one number
        uniform = grid.insitu_mass.strides[0] == 0
        self.mass = read_only(np.ascontiguousarray(grid.insitu_mass[:1]) if uniform else grid.insitu_mass)
        self.mass_mask = 0 if uniform else -1
        self.queued = queue_bits(grid.geometry.n_cells if has_gates or self.threshold else 1)
        # columns whose pile top the walk may move (RunContext.touched_columns), or none kept
        self.touched = touched if touched is not None else np.zeros(1, np.uint8)
        self.counts = VoidCounts(kernel, grid.state, self.threshold, rules_write_state)
        nx, ny, nz = grid.geometry.shape
        # composed gates may read any cell: they keep the walk on one thread
        self.regions, self.serial = plan_regions(nx, fp.openings, ny, nz, allowed=not has_gates)
        self.shifted = shifted_bands(nx, len(self.regions)) if len(self.regions) > 1 else []
        self.column_cells = ny * nz
        # wall time (s) in the bands, finishing parked walks, and drawing drawpoints on cuts
        self.seconds = {"bands": 0.0, "parked": 0.0, "serial": 0.0, "rule_wakes": 0.0}
        workers = min(len(self.regions), threads or os.cpu_count() or 1)
        self.pool = ThreadPoolExecutor(workers) if len(self.regions) > 1 and workers > 1 else None
        self.band_seconds = np.zeros(len(self.regions))  # each band's wall time last shift (s)
        self._compile(rule_wakes)

    def _compile(self, rule_wakes: bool) -> None:
        """Compile (or load from numba's cache) the kernel's entry points this drawer can call,
        for its argument types, once a process, holding the kernel's compile lock
        (`kernel_builder.compile_lock`), so that processes starting together compile a kernel
        once between them, not once each: `draw_shift`; `resume_parked` when the grid is drawn
        in bands; `wake_changed` when voids can stall and rules change the grid between shifts
        (`rule_wakes`). Another entry point, if ever called, compiles then, without the lock.

        Each is called through the drawer's own call of it, with nothing to do: no drawpoint
        mined and an empty order, no parked walk, no changed cell (scratch arrays but for the
        grid, the counts and the marks, which nothing writes when nothing moves)."""
        n_dp, none = self.fp.n, np.zeros(0, np.int64)
        calls = {"draw_shift": lambda: self._draw_region(
            Region(-FAR, FAR, np.zeros(n_dp, np.uint8)), none, np.zeros(n_dp), np.zeros(n_dp, np.int64),
            np.zeros(n_dp, np.int64), np.zeros(n_dp, np.uint8))}
        if len(self.regions) > 1:
            calls["resume_parked"] = lambda: self._resume((none, none, 0), none, -FAR, FAR)
        if self.stalls and rule_wakes:
            calls["wake_changed"] = lambda: self._wake_changed(none, 0, np.uint64(0))
        name = self.kernel.__name__
        todo = [c for c in calls if (name, c) not in _compiled]
        self.compiled: list[str] = []  # entry points this process compiled (not loaded from numba's cache)
        if not todo:
            return
        with compile_lock(name):
            for c in todo:
                calls[c]()
                stats = getattr(getattr(self.kernel, c), "stats", None)
                if stats is not None and sum(stats.cache_misses.values()):
                    self.compiled.append(c)
        _compiled.update((name, c) for c in todo)

    def _draw_region(self, region: Region, order: np.ndarray, owed: np.ndarray, draw_count: np.ndarray,
                     releases: np.ndarray, blocked: np.ndarray) -> tuple[list, list, int, list]:
        logs_dp, logs_origin, parked, steps = [], [], [], 0
        n_dp = len(owed)
        while True:
            cap = len(order) + 4 * n_dp + 64
            log_dp = np.empty(cap, np.int32)
            log_origin = np.empty(cap, np.int32)
            n, st, full, p_entries, p_meta, p_n = self.kernel.draw_shift(
                self.grid.state, self.grid.origin, self.mass, self.weights, self.fp.openings,
                order, owed, draw_count, self.seed, self.rule_params, self.queued, log_dp, log_origin,
                releases, blocked, self.counts.counts, self.threshold, region.mine, region.lo, region.hi,
                self.mass_mask, self.touched)
            steps += st
            logs_dp.append(log_dp[:n])
            logs_origin.append(log_origin[:n])
            if p_n:
                parked.append((p_entries, p_meta, p_n))
            if not full:
                return logs_dp, logs_origin, steps, parked
            order = np.zeros(0, np.int64)  # the interleaved part is done; finish the top-ups

    def _timed_region(self, b: int, region: Region, *args: Any) -> tuple[list, list, int, list]:
        t0 = time.perf_counter()
        out = self._draw_region(region, *args)
        self.band_seconds[b] = time.perf_counter() - t0
        return out

    def draw(self, order: np.ndarray, owed: np.ndarray, draw_count: np.ndarray, releases: np.ndarray,
             blocked: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Draw a shift's `order` (drawpoint indices) and top-ups; return (dp log, origin log, steps)."""
        self.counts.refresh()
        t0 = time.perf_counter()
        jobs = [(r, order[r.mine[order] == 1] if len(self.regions) > 1 else order) for r in self.regions]
        if self.pool is not None:
            # longest first (by each band's time last shift), so no thread is left with a long
            # band at the end while the other waits; the results are taken in band order
            first = np.argsort(-self.band_seconds, kind="stable")
            futures = {b: self.pool.submit(self._timed_region, b, jobs[b][0], jobs[b][1], owed, draw_count,
                                           releases, blocked) for b in first}
            results = [futures[b].result() for b in range(len(jobs))]
        else:
            results = [self._draw_region(r, o, owed, draw_count, releases, blocked) for r, o in jobs]
        logs_dp = [a for res in results for a in res[0]]
        logs_origin = [a for res in results for a in res[1]]
        steps = sum(res[2] for res in results)
        t1 = time.perf_counter()
        steps += self._finish_parked([batch for res in results for batch in res[3]])
        t2 = time.perf_counter()
        self.seconds["bands"] += t1 - t0
        self.seconds["parked"] += t2 - t1
        if self.serial.mine.any():
            dp, org, st, parked = self._draw_region(self.serial, order[self.serial.mine[order] == 1], owed,
                                                    draw_count, releases, blocked)
            assert not parked
            logs_dp += dp
            logs_origin += org
            steps += st
            self.seconds["serial"] += time.perf_counter() - t2
        self.counts.walked()
        return np.concatenate(logs_dp), np.concatenate(logs_origin), steps

    @property
    def stalls(self) -> bool:
        """Can voids stall in the mass (arching, or gate rules in the walk)?"""
        return self.threshold > 0 or self.queued.size > 1

    def wake(self, changed: np.ndarray, n_changed: int, key: int) -> int:
        """Climb the stalled voids that a rule between shifts freed by changing the cells
        `changed[:n_changed]` (kernel_template.wake_changed), with the random stream of
        (seed, STREAM_RULE_WAKE, key); return the void steps."""
        if not self.stalls or n_changed == 0:
            return 0
        self.counts.refresh()
        t0 = time.perf_counter()
        s = np.uint64(self.kernel.stream_state(self.seed, STREAM_RULE_WAKE, key))
        steps = self._wake_changed(changed, n_changed, s)
        self.counts.walked()
        self.seconds["rule_wakes"] += time.perf_counter() - t0
        return int(steps)

    def _wake_changed(self, changed: np.ndarray, n_changed: int, s: np.uint64) -> int:
        return self.kernel.wake_changed(self.grid.state, self.grid.origin, self.mass, self.weights,
                                        self.rule_params, self.queued, changed, n_changed, self.counts.counts,
                                        self.threshold, self.touched, s, -FAR, FAR)

    def _resume(self, batch: tuple, walks: np.ndarray, lo: int, hi: int) -> tuple[int, tuple | None]:
        entries, meta, _ = batch
        st, e, m, n = self.kernel.resume_parked(self.grid.state, self.grid.origin, self.mass, self.weights,
                                                self.rule_params, self.queued, entries, meta, walks,
                                                self.counts.counts, self.threshold, self.touched, lo, hi)
        return st, ((e, m, n) if n else None)

    def _finish_parked(self, batches: list[tuple]) -> int:
        """Finish the walks the bands parked: first in the shifted bands, at the same time (each
        walk to the band holding the column of its parked void), then what parks again, in
        order, on one thread. Always the same order, whatever the number of threads: the
        bands' batches are joined end to end, and each band finishes its walks in that order."""
        if not batches:
            return 0
        joined = _join_parked(batches)
        entries, meta, n = joined
        if not self.shifted:
            st, re = self._resume(joined, np.arange(n, dtype=np.int64), -FAR, FAR)
            assert re is None
            return st
        top = entries[meta[0:3 * n:3] + meta[1:3 * n:3] - 1] >> 1
        col = top // self.column_cells
        # the shifted band whose columns lo..hi hold each walk's column, or -1 for none
        band = np.full(n, -1, np.int64)
        for b, (lo, hi) in enumerate(self.shifted):
            band[(col >= lo) & (col <= hi)] = b
        per_band = [np.flatnonzero(band == b).astype(np.int64) for b in range(len(self.shifted))]

        def finish(b: int) -> tuple[int, tuple | None]:
            lo, hi = self.shifted[b]
            return self._resume(joined, per_band[b], lo, hi) if len(per_band[b]) else (0, None)

        busy = [b for b in np.argsort([-len(w) for w in per_band], kind="stable") if len(per_band[b])]
        if self.pool is not None:
            futures = {b: self.pool.submit(finish, b) for b in busy}  # the most walks first
            done = [futures[b].result() if b in futures else (0, None) for b in range(len(per_band))]
        else:
            done = [finish(b) for b in range(len(per_band))]
        steps = sum(d[0] for d in done)
        serial = []
        left = np.flatnonzero(band < 0).astype(np.int64)
        if len(left):
            serial.append((joined, left))
        serial += [(re, np.arange(re[2], dtype=np.int64)) for _, re in done if re is not None]
        for batch, walks in serial:
            st, re = self._resume(batch, walks, -FAR, FAR)
            assert re is None
            steps += st
        return steps

    def close(self) -> None:
        """End of the run: bring the counts up to date with the last rules, stop the threads."""
        self.counts.refresh()
        if self.pool is not None:
            self.pool.shutdown()


def _join_parked(batches: list[tuple]) -> tuple[np.ndarray, np.ndarray, int]:
    """The parked walks of several batches (entries, meta, count; `kernel_template._park`'s
    layout) as one batch, in batch order."""
    if len(batches) == 1:
        return batches[0]
    return _join(tuple(b[0] for b in batches), tuple(b[1] for b in batches),
                 np.array([b[2] for b in batches], np.int64))


@numba.njit(cache=True, nogil=True)
def _join(entries, metas, counts):
    """`_join_parked` compiled (numpy's concatenations cost more in calls than in copying)."""
    used = np.zeros(len(entries), np.int64)  # entries in use: a batch's walks lie end to end from 0
    for b in range(len(entries)):
        if counts[b]:
            used[b] = metas[b][3 * (counts[b] - 1)] + metas[b][3 * (counts[b] - 1) + 1]
    joined = np.empty(used.sum(), np.int64)
    meta = np.empty(3 * counts.sum(), np.int64)
    base = 0
    w = 0
    for b in range(len(entries)):
        joined[base:base + used[b]] = entries[b][:used[b]]
        for t in range(counts[b]):
            meta[3 * w] = metas[b][3 * t] + base
            meta[3 * w + 1] = metas[b][3 * t + 1]
            meta[3 * w + 2] = metas[b][3 * t + 2]
            w += 1
        base += used[b]
    return joined, meta, counts.sum()
