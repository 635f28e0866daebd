"""Surface flow: the free surface of the broken pile relaxes to its angle of repose.

Seed, "Modelling of surface flow" (after the self-organised criticality sandpile of Bak et
al.): the pile height h of every column is its count of cells up to the top granular cell;
where the height difference to an adjacent column exceeds the threshold dz = dx tan(alpha),
the top cell slides onto the lower neighbour, directions taken at random, until no
difference exceeds it (kinematic equilibrium). Here heights are in cells of height dz, so
the test is (h_a - h_b) * dz > d tan(alpha), with d = dx for neighbours along x and dy along y.

The rule acts between shifts on the whole grid (the draw of a shift is short against the
time the surface takes to settle). A one-cell step between neighbouring columns is the
finest slope the grid can show, atan(dz / d): a repose angle below it cannot be resolved
(with cubic cells, anything under 45 degrees); the rule then settles to one-cell steps and
warns once. Choose dz < d tan(alpha) to resolve the angle.
"""

from __future__ import annotations

import math
import warnings

import numba
import numpy as np

from caveflow.core.model.grid import AIR, GRANULAR, VOID
from caveflow.core.model.streams import next_uniform, stream_state
from caveflow.core.model.void_counts import COUNT_DTYPE, add_to_void_counts
from caveflow.core.plugin.hookspecs import hookimpl
from caveflow.core.plugin.rules import DiagnosisHints, Parameter, RuleSet

STREAM_SURFACE = 0x5F


@numba.njit(cache=True)
def _top(state, i, j, start):
    """1 + index of the highest granular cell of column (i, j) at or below `start`; 0 if none."""
    for k in range(start, -1, -1):
        if state[i, j, k] == GRANULAR:
            return k + 1
    return 0


AIR_WORD = np.uint64(0x0202020202020202)  # eight air cells


@numba.njit(cache=True, nogil=True)
def _column_top(flat, words, base, nz):
    """Pile height of the column whose cells are flat[base:base + nz]: scanning down from
    the top, single cells to a word boundary, then whole 64-bit words of air (eight cells at
    a time, which matters once a panel cave has drawn a deep gap), then single cells."""
    n8 = words.shape[0]
    f = base + nz - 1
    while f >= base and (f + 1) % 8 != 0 and flat[f] != GRANULAR:
        f -= 1
    if f >= base and flat[f] != GRANULAR:
        w = (f + 1) // 8 - 1
        while f - 7 >= base and w < n8 and words[w] == AIR_WORD:
            f -= 8
            w -= 1
        while f >= base and flat[f] != GRANULAR:
            f -= 1
    return f - base + 1


@numba.njit(cache=True, nogil=True)
def pile_heights(state):
    """Pile height of every column (1 + index of its highest granular cell, 0 if none)."""
    nx, ny, nz = state.shape
    flat = state.reshape(-1)
    words = flat[: flat.shape[0] // 8 * 8].view(np.uint64)
    h = np.zeros((nx, ny), np.int64)
    for i in range(nx):
        for j in range(ny):
            h[i, j] = _column_top(flat, words, (i * ny + j) * nz, nz)
    return h


class SurfaceWork:
    """Work arrays of `relax_surface` for a grid of n columns, kept between shifts (one
    allocation per run, not per shift): the visiting order, the queue of columns to visit
    again, and one flag per column each for 'may be unstable' and 'queued'."""

    def __init__(self, n: int) -> None:
        self.queue = np.empty(n, np.int64)
        self.fifo = np.empty(n, np.int64)
        self.active = np.zeros(n, np.uint8)
        self.inq = np.empty(n, np.uint8)
        # the loop's own state, so it can stop to grow `changed` and resume:
        # [next in the first pass, fifo head, fifo count, moves, entries in changed]
        self.loop = np.zeros(5, np.int64)
        self.rng = np.zeros(1, np.uint64)


@numba.njit(cache=True)
def _prepare(state, h, touched, full, seed, shift, queue, active, inq, rng):
    """Measure the pile heights (all, or those of the touched columns), flag the columns that
    may be unstable (all, or each touched column whose height changed and its four
    neighbours), and shuffle the visiting order."""
    nx, ny, nz = state.shape
    n = nx * ny
    if full:
        active[:] = 1
        h[:, :] = pile_heights(state)
    else:
        flat = state.reshape(-1)
        words = flat[: flat.shape[0] // 8 * 8].view(np.uint64)
        for c in range(n):
            if touched[c] == 1:
                i = c // ny
                j = c % ny
                top = _column_top(flat, words, c * nz, nz)
                if top == h[i, j]:
                    continue  # the walk's mark was cautious: this top did not move, and the
                    # surface was stable when the last shift's relaxation ended, so the column
                    # and its neighbours stay so unless a neighbour's top moved (about 5 of 6
                    # marked columns on a panel cave: visiting them cost half the relaxation)
                h[i, j] = top
                active[c] = 1
                if i > 0:
                    active[c - ny] = 1
                if i < nx - 1:
                    active[c + ny] = 1
                if j > 0:
                    active[c - 1] = 1
                if j < ny - 1:
                    active[c + 1] = 1
    s = stream_state(seed, STREAM_SURFACE, shift)
    for a in range(n):
        queue[a] = a
    for a in range(n - 1, 0, -1):  # Fisher-Yates: visit columns in random order
        s, u = next_uniform(s)
        b = int(u * (a + 1))
        queue[a], queue[b] = queue[b], queue[a]
    inq[:] = 1
    rng[0] = s


@numba.njit(cache=True)
def _relax_loop(state, origin, limit_x, limit_y, h, void_count, changed, queue, fifo, active, inq, loop, rng):
    """The relaxation proper (see `relax_surface`), resumable: its scalars live in `loop` and
    `rng`. Returns 0 when the surface is stable, 1 when `changed` is full (the caller grows
    it and calls again). No array is reassigned in here: numba would then count references
    on every pass of the loop, which cost more than the relaxation itself."""
    nx, ny, nz = state.shape
    n = nx * ny
    counts = void_count.shape[0] > 1
    record = changed.shape[0] > 1
    p, head, count, moves, n_changed = loop[0], loop[1], loop[2], loop[3], loop[4]
    s = rng[0]
    di = (1, -1, 0, 0)
    dj = (0, 0, 1, -1)
    cand = np.empty(4, np.int64)
    status = 0
    while p < n or count > 0:
        if record and n_changed + 2 > changed.shape[0]:
            status = 1
            break
        # first pass: every column in the shuffled order, skipping those nothing changed
        # round (stable: visiting them would do nothing); then the columns queued again
        if p < n:
            c = queue[p]
            p += 1
            inq[c] = 0
            if active[c] == 0:
                continue
        else:
            c = fifo[head]
            head += 1
            if head == n:
                head = 0
            count -= 1
            inq[c] = 0
        i = c // ny
        j = c % ny
        hc = h[i, j]
        if hc == 0:
            continue  # h is exact (measured where the walk may have moved a top, kept here
            # for every slide), so state[i, j, hc - 1] is the column's top rock: not read
            # again, which saved a cache miss per column visited
        nd = 0
        for d in range(4):
            ni = i + di[d]
            nj = j + dj[d]
            if ni < 0 or ni >= nx or nj < 0 or nj >= ny:
                continue
            lim = limit_x if d < 2 else limit_y
            hn = h[ni, nj]
            if hc - hn > lim and hn < nz and (state[ni, nj, hn] == AIR or state[ni, nj, hn] == VOID):
                cand[nd] = d
                nd += 1
        if nd == 0:
            continue
        s, u = next_uniform(s)
        d = cand[min(int(u * nd), nd - 1)]
        ni = i + di[d]
        nj = j + dj[d]
        hn = h[ni, nj]
        state[ni, nj, hn] = GRANULAR
        origin[ni, nj, hn] = origin[i, j, hc - 1]
        state[i, j, hc - 1] = AIR
        origin[i, j, hc - 1] = -1
        if counts:
            add_to_void_counts(void_count, nx, ny, nz, ni, nj, hn, -1)  # was air or a void
            add_to_void_counts(void_count, nx, ny, nz, i, j, hc - 1, 1)
        if record:
            changed[n_changed] = ((i * ny + j) * nz + hc - 1) * 2
            changed[n_changed + 1] = ((ni * ny + nj) * nz + hn) * 2 + 1
            n_changed += 2
        h[i, j] = _top(state, i, j, hc - 2) if hc >= 2 else 0
        h[ni, nj] = hn + 1
        moves += 1
        for side in range(2):
            ci = i if side == 0 else ni
            cj = j if side == 0 else nj
            for e in range(-1, 4):
                qi = ci + (di[e] if e >= 0 else 0)
                qj = cj + (dj[e] if e >= 0 else 0)
                if qi < 0 or qi >= nx or qj < 0 or qj >= ny:
                    continue
                q = qi * ny + qj
                active[q] = 1
                if inq[q] == 0:
                    inq[q] = 1
                    t = head + count
                    if t >= n:
                        t -= n
                    fifo[t] = q
                    count += 1
    loop[0], loop[1], loop[2], loop[3], loop[4] = p, head, count, moves, n_changed
    rng[0] = s
    if status == 0:
        active[:] = 0  # ready for the next shift
    return status


def relax_surface(state, origin, limit_x, limit_y, seed, shift, h, touched, full, void_count, changed,
                  work: SurfaceWork | None = None):
    """Slide top cells until every adjacent height difference is within the limits (in cells).

    limit_x / limit_y: largest stable difference, in cells, to neighbours along x / y (>= 1).
    `h` holds the pile heights, kept here between calls: with `full` every column is measured
    again, otherwise only the columns whose top the walk may have changed (`touched`, one per
    column; the others' tops did not move). The columns are taken in the same random order
    either way, and a column round which no height changed is skipped on the first pass (it is
    stable, so visiting it would do nothing); a column next to a slide is queued again: the
    result does not depend on which columns were measured, only the time does.
    `void_count` (one per cell, or one element for none) is kept right for every cell moved
    (the walk's arching counts, kernel_template.void_counts): a cell that slides leaves air,
    one void more round it at its level; where it lands, one less.
    `changed` (int64, length >= 1; length 1: record nothing) gets the cells moved, for the
    walk to wake the stalled voids they free (kernel_template.wake_changed): flat index * 2
    of a cell a slide left, flat index * 2 + 1 of one it landed on; it grows when full.
    `work`: the run's `SurfaceWork` (made here when not given).
    Returns (cells moved, `changed`, entries in `changed`).
    """
    nx, ny, _ = state.shape
    work = work if work is not None else SurfaceWork(nx * ny)
    _prepare(state, h, touched, full, seed, shift, work.queue, work.active, work.inq, work.rng)
    work.loop[:] = 0
    while _relax_loop(state, origin, limit_x, limit_y, h, void_count, changed, work.queue, work.fifo,
                      work.active, work.inq, work.loop, work.rng):
        grown = np.empty(2 * changed.shape[0], np.int64)
        grown[: work.loop[4]] = changed[: work.loop[4]]
        changed = grown
    return int(work.loop[3]), changed, int(work.loop[4])


def stable_step_cells(repose_angle_deg: float, d: float, dz: float) -> int:
    """Largest stable height difference, in cells, between columns d metres apart (>= 1)."""
    return max(1, math.floor(d * math.tan(math.radians(repose_angle_deg)) / dz + 1e-9))


class SurfaceFlow(RuleSet):
    """Sandpile relaxation of the free surface to the angle of repose, between shifts."""

    name = "surface_flow"
    summary = "top cells slide to lower neighbours until no slope exceeds the angle of repose"
    source = ("Castro, Gonzalez & Arancibia (2009), J. SAIMM 109(7), 'Modelling of surface flow'; "
              "Bak, Tang & Wiesenfeld (1987) self-organised criticality")
    parameters = (
        Parameter("repose_angle", "degrees", default=37.0, lower=20.0, upper=60.0,
                  doc="angle of repose of the broken rock on a free surface", fittable=True),
    )
    reads = ("state", "origin")
    writes = ("state", "origin")
    keeps_void_counts = True  # relax_surface updates the arching counts of the cells it moves
    enabled_by_default = True
    # part of FlowSim's base model: the diagnosis refits it, never names it as left out
    diagnosis = DiagnosisHints(baseline=True)

    @classmethod
    def fit_range(cls, case, parameter):
        """The part of the repose angle's range over which the grid's stable steps differ:
        below atan(dz / d) every angle settles to one-cell steps. None if one step covers it
        all (the case cannot tell the angles apart)."""
        lo, hi = super().fit_range(case, parameter)
        if parameter.name != "repose_angle":
            return (lo, hi)
        dx, dy, dz = case.geometry.cell_size
        angles = np.linspace(lo, hi, 401)
        steps = {(stable_step_cells(a, dx, dz), stable_step_cells(a, dy, dz)) for a in angles}
        if len(steps) < 2:
            return None
        finest = float(np.degrees(np.arctan(dz / min(dx, dy))))
        return (round(max(lo, finest), 3), hi)

    def setup(self, run) -> None:
        dx, dy, dz = run.grid.geometry.cell_size
        alpha = self["repose_angle"]
        self.limit_x = stable_step_cells(alpha, dx, dz)
        self.limit_y = stable_step_cells(alpha, dy, dz)
        finest = math.degrees(math.atan(dz / min(dx, dy)))
        if finest > alpha:
            warnings.warn(f"surface_flow: repose angle {alpha} deg is below the finest slope the grid "
                          f"resolves ({finest:.1f} deg = atan(dz/dx)); the surface settles to one-cell "
                          "steps. Use cells with dz < dx tan(alpha).", stacklevel=2)
        self.moved = 0
        nx, ny, _ = run.grid.geometry.shape
        self.heights = np.zeros((nx, ny), np.int64)
        self.full_next = True
        # another rule that writes the state between shifts may change any column: then the
        # whole surface is measured every shift; else only the columns the walk changed (the
        # result is the same either way, only the time differs)
        self.others_write_state = any("state" in r.writes for r in run.rules if r is not self)
        self.no_counts = np.zeros(1, COUNT_DTYPE)
        self.changed = np.zeros(1024, np.int64)  # the cells slides moved, when voids can stall
        self.no_changes = np.zeros(1, np.int64)  # record nothing
        self.work = SurfaceWork(nx * ny)

    def after_shift(self, run, shift: int) -> None:
        """Relax the surface. Where slides may have freed stalled voids (arching), the cells
        they moved go to the walk (`run.request_wakes`), which climbs those voids at the end of
        the shift; the columns they move are relaxed with the next shift's."""
        full = self.full_next or self.others_write_state or run.touched_columns.size == 0
        kept = run.void_counts_to_keep()
        counts = self.no_counts if kept is None else kept
        record = self.changed if run.voids_stall else self.no_changes
        moves, record, n_changed = relax_surface(
            run.grid.state, run.grid.origin, self.limit_x, self.limit_y, np.uint64(run.seed), shift,
            self.heights, run.touched_columns, full, counts, record, self.work)
        self.moved += moves
        self.full_next = False
        if n_changed:
            self.changed = record  # it may have grown
            run.request_wakes(record[:n_changed])


@hookimpl
def caveflow_rule_sets():
    return [SurfaceFlow]
