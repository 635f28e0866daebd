"""The one entry point that replays a draw schedule: `simulate(case) -> RunResult`.

The command line and every analysis call this; none re-implements stepping. Per shift:

1. rules' `before_shift`;
2. each open drawpoint's scheduled tonnes are added to what it owes (the fraction of a cell
   left over from earlier shifts is carried, so cumulative tonnes drawn stay within half a
   cell of the schedule);
3. concurrent draw, interleaved: drawpoint d owing about n_d cells draws at times
   (m + phase_d) / n_d, m = 0..n_d-1, within the shift, all drawpoints merged by time (a
   random phase per drawpoint and shift breaks ties), so drawpoints drawn at different rates
   share the shift evenly instead of one after the other; then each tops up to within half a
   cell (kernel: `kernel_template.draw_shift`);
4. tallies per drawpoint from the logged in-situ origins: tonnes, mass-weighted grade,
   dilution % (mass of dilution materials), cumulative tonnes, % of ore column;
5. events: `dilution_entry`, `shut_off`, `hang_up` (nothing drawable: the shortfall is not
   drawn and not carried), `arch_broken` (stalled voids at the opening released);
6. rules' `after_shift` (surface flow), then observers (`caveflow_shift_finished`).
At the end, `not_drawn` events give each shut drawpoint's scheduled tonnes it did not draw.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any

import numba
import numpy as np
import pandas as pd
from tqdm import tqdm

from ..errors import CaseError, PluginError
from ..inputs.block_model import padded
from ..inputs.case import Case
from ..model.columns import ore_columns, tonnes_per_metre
from ..model.flow_probabilities import climb_probabilities
from ..model.grid import GridState
from ..plugin.context import RunContext, RunResult, ShiftTally, WalkLink
from ..plugin.registry import Registry, load_registry
from ..plugin.rules import RuleSet
from .checkpoint import Checkpoints, replay_identity
from .draw import ShiftDrawer, read_only
from .draw_control import DrawControl
from .footprint import Footprint, footprint_of
from .kernel_builder import load_kernel
from .shutoff import OPEN, SHUT, DrawRules

STREAM_ORDER = 1  # random-stream purposes, see DESIGN: one stream per purpose
STATUS = ("open", "diluting", "shut", "hung_up")  # by code: shutoff.OPEN, DILUTING and SHUT (the rules set them), HUNG_UP
HUNG_UP = 3


def instantiate_rules(case: Case, registry: Registry) -> list[RuleSet]:
    """The rule sets a case switches on, with their parameters checked against declarations."""
    wanted = case.config["rules"]
    for name in wanted:
        if name not in registry.rule_sets:
            raise CaseError(case.path, f"unknown rule set '{name}'; available: "
                            f"{sorted(registry.rule_sets)}", column=f"rules.{name}")
    active = []
    for name, cls in registry.rule_sets.items():
        given = dict(wanted.get(name, {}))
        enabled = given.pop("enabled", cls.enabled_by_default)
        if not isinstance(enabled, bool):
            raise CaseError(case.path, f"rules.{name}.enabled must be true or false",
                            column=f"rules.{name}.enabled")
        if not enabled:
            continue
        try:
            active.append(cls(given))
        except ValueError as exc:
            raise CaseError(case.path, f"rule '{name}': {exc}", column=f"rules.{name}") from exc
    return active


def interleave(counts: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """Drawpoint indices in draw order for one shift (see step 3 of the module docstring):
    `counts` cells of each drawpoint, `phase` its random phase in [0, 1) (`order_phases`)."""
    counts = np.asarray(counts, np.int64)
    if int(counts.sum()) == 0:
        return np.zeros(0, np.int64)
    return _merge_by_time(counts, phase)


def shift_rng(seed: int, shift: int) -> np.random.Generator:
    """The random stream that orders one shift's draw (purpose STREAM_ORDER, see DESIGN)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, STREAM_ORDER, shift])))


# phase tables kept at most this large (values); larger schedules make their phases per shift
PHASES_KEPT_MAX = 500_000


def order_phases(seed: int, shifts: np.ndarray, n_dp: int) -> np.ndarray:
    """Row k: the phases `interleave` orders shift `shifts[k]` by, n_dp of them drawn from
    `shift_rng(seed, shifts[k])` (read-only). A worker keeps the last few tables: a
    diagnosis replays the same realisation seeds on one schedule under many configurations,
    and seeding a stream per shift is a sizeable share of a small sector's replay."""
    shifts = np.ascontiguousarray(shifts, np.int64)
    if len(shifts) * n_dp > PHASES_KEPT_MAX:
        return _phases(seed, shifts, n_dp)
    return _kept_phases(int(seed), shifts.tobytes(), int(n_dp))


@functools.lru_cache(maxsize=8)
def _kept_phases(seed: int, shifts: bytes, n_dp: int) -> np.ndarray:
    out = _phases(seed, np.frombuffer(shifts, np.int64), n_dp)
    out.flags.writeable = False
    return out


def _phases(seed: int, shifts: np.ndarray, n_dp: int) -> np.ndarray:
    out = np.empty((len(shifts), n_dp))
    for k, shift in enumerate(shifts):
        out[k] = shift_rng(seed, int(shift)).random(n_dp)
    return out


@numba.njit(cache=True)
def _merge_by_time(counts, phase):
    """Draw d's m-th cell at time (m + phase[d]) / counts[d] in [0, 1), all ordered by time,
    ties by drawpoint index: the stable sort by time, made as a bucket sort (bucket
    floor(t * total), monotone in t, so equal times share a bucket; then insertion sort in
    each bucket, which keeps ties in drawpoint order). Linear time, where a stable argsort is
    n log n and dominates the numpy version."""
    total = 0
    for d in range(counts.shape[0]):
        total += counts[d]
    times = np.empty(total)
    bucket = np.empty(total, np.int64)
    start = np.zeros(total + 1, np.int64)
    a = 0
    for d in range(counts.shape[0]):
        for m in range(counts[d]):
            t = (m + phase[d]) / counts[d]
            times[a] = t
            b = min(int(t * total), total - 1)
            bucket[a] = b
            start[b + 1] += 1
            a += 1
    for b in range(total):
        start[b + 1] += start[b]
    fill = start[:total].copy()
    out = np.empty(total, np.int64)
    t_out = np.empty(total)
    a = 0
    for d in range(counts.shape[0]):  # in (drawpoint, m) order: stable within each bucket
        for _m in range(counts[d]):
            b = bucket[a]
            q = fill[b]
            fill[b] = q + 1
            t = times[a]
            while q > start[b] and t_out[q - 1] > t:  # strictly later only: ties keep their order
                out[q] = out[q - 1]
                t_out[q] = t_out[q - 1]
                q -= 1
            out[q] = d
            t_out[q] = t
            a += 1
    return out


@numba.njit(cache=True)
def _tally_shift(d_log, o_log, mass, grade, material, is_dilution, ore_col, cum):
    """Step 4 of the module docstring for one shift: from the drawpoint and in-situ origin of
    each cell drawn, per drawpoint the tonnes (t), metal (t x grade), dilution tonnes (t),
    whether it drew, its grade and dilution % (NaN where it drew nothing) and % of ore column
    drawn; adds the tonnes to `cum` (t, in place). Sums in the order the cells were drawn,
    in float64, as `np.bincount` summed them before this was compiled (bit-identical runs)."""
    n_dp = cum.shape[0]
    tonnes = np.zeros(n_dp)
    metal = np.zeros(n_dp)
    dil_t = np.zeros(n_dp)
    for k in range(d_log.shape[0]):
        d, o = d_log[k], o_log[k]
        m = np.float64(mass[o])
        tonnes[d] += m
        metal[d] += m * np.float64(grade[o])
        dil_t[d] += m * (1.0 if is_dilution[material[o]] else 0.0)
    drew = tonnes > 0
    pct = np.empty(n_dp)
    for d in range(n_dp):
        cum[d] += tonnes[d]
        pct[d] = 100 * cum[d] / ore_col[d]
    shift_grade, shift_dil = _reported(drew, tonnes, metal, dil_t)
    return drew, tonnes, metal, dil_t, shift_grade, shift_dil, pct


@numba.njit(cache=True)
def _reported(drew, tonnes, metal, dil_t):
    """Per drawpoint the grade and dilution % a shift reports from its tonnes (t), metal
    (t x grade) and dilution tonnes (t); NaN where it drew nothing."""
    n_dp = tonnes.shape[0]
    shift_grade = np.full(n_dp, np.nan)
    shift_dil = np.full(n_dp, np.nan)
    for d in range(n_dp):
        if drew[d]:
            shift_grade[d] = metal[d] / tonnes[d]
            shift_dil[d] = 100 * dil_t[d] / tonnes[d]
    return shift_grade, shift_dil


def _call(rule: RuleSet, hook: str, *args: Any, timing: dict[str, float] | None = None) -> None:
    t = time.perf_counter()
    try:
        getattr(rule, hook)(*args)
    except CaseError:
        raise
    except Exception as exc:
        raise PluginError(f"rule set '{rule.name}' failed in {hook}: {exc!r}") from exc
    if timing is not None:
        key = f"rule:{rule.name}"
        timing[key] = timing.get(key, 0.0) + time.perf_counter() - t


@dataclasses.dataclass
class _Loop:
    """What the shift loop carries from one shift to the next, besides the run context and
    the rules (a checkpoint holds all three, see `checkpoint`): per drawpoint the tonnes owed
    (t), draws so far (the walk's random streams are keyed by them), status, whether dilution
    has entered, tonnes scheduled after shut-off (t); the shut-off windows and draw control;
    the tallies and extraction log so far; the walk's void steps; the next shift's index."""

    owed: np.ndarray
    draw_count: np.ndarray
    status: np.ndarray
    entered: np.ndarray
    not_drawn_after_shut: np.ndarray
    window: DrawRules
    control: DrawControl
    t_per_m: np.ndarray
    rule_params: tuple
    rows: list[dict[str, np.ndarray]] = dataclasses.field(default_factory=list)
    ext_shift: list[np.ndarray] = dataclasses.field(default_factory=list)
    ext_dp: list[np.ndarray] = dataclasses.field(default_factory=list)
    ext_origin: list[np.ndarray] = dataclasses.field(default_factory=list)
    steps_total: int = 0
    next_index: int = 0


def simulate(case: Case, *, seed: int | None = None, registry: Registry | None = None,
             progress: bool | None = False, threads: int | None = None,
             checkpoints: Checkpoints | None = None) -> RunResult:
    """Replay `case`'s schedule; `seed` overrides the case's. `progress=None` shows a bar on a TTY.

    `threads` caps the threads that draw a wide footprint's bands at once (default: all
    cores); it never changes the result (see `draw`). `checkpoints` takes a checkpoint every
    so many shifts, or resumes from the last one (`checkpoint.Checkpoints`): a resumed
    replay's result is the uninterrupted one's, to the bit."""
    t0 = time.perf_counter()
    registry = registry or load_registry()
    seed = int(case.config["seed"] if seed is None else seed)
    config = case.config
    rules = instantiate_rules(case, registry)
    identity = replay_identity(case, seed, _rules_info(rules, registry)) if checkpoints is not None else {}
    # rules that extend the grid beyond the block model the user gave (an exhausted sector
    # the model leaves out) do so before it is laid: the run's case holds the padded model
    paddings = tuple(q for r in rules if (p := r.grid_padding(case)) is not None
                     for q in (p if isinstance(p, tuple) else (p,)))
    if paddings:
        case = dataclasses.replace(case, block_model=padded(case.block_model, paddings))
    rewrites_insitu = any(set(r.writes) & {"insitu_material", "insitu_grade", "insitu_mass"} for r in rules)
    grid = GridState.from_block_model(case.block_model, copy_insitu=rewrites_insitu)
    dilution_codes = np.array([grid.material_code(m) for m in config["dilution_materials"]], np.int64)
    fp = footprint_of(case, grid, dilution_codes)
    walk = WalkLink(touched_columns=np.zeros(grid.geometry.shape[0] * grid.geometry.shape[1], np.uint8))
    ctx = RunContext(case, config, grid, fp, seed, rules, dilution_codes, cum_tonnes=np.zeros(fp.n), _walk=walk)
    # what a checkpoint names rather than holds: the case as read, and the in-situ arrays of
    # its block model unless rules rewrite them
    named = {"case": case, "config": config, "registry": registry}
    if not rewrites_insitu:
        named |= {f"grid.{f}": getattr(grid, f) for f in ("insitu_material", "insitu_grade", "insitu_mass")}

    gates = [r for r in rules if r.kernel_gate]
    kernel = load_kernel([r.kernel_gate for r in gates], [r.gate_releasable for r in gates])
    counted = [r for r in rules if r.kernel_void_threshold]
    if len(counted) > 1:
        raise CaseError(case.path, f"rules {[r.name for r in counted]} both set the walk's arching "
                        "threshold; switch one off", column="rules")
    arch_threshold = int(counted[0][counted[0].kernel_void_threshold]) if counted else 0
    dx, dy, dz = grid.geometry.cell_size
    weights = climb_probabilities(config["flow"]["n"], dx, dy, dz).table()
    n_dp = fp.n

    restored = None
    if checkpoints is not None and checkpoints.resume:
        restored = checkpoints.read(identity, named)
        ctx, loop = restored.state["ctx"], restored.state["loop"]
        grid, fp, walk, rules = ctx.grid, ctx.footprint, ctx._walk, ctx.rules
        gates = [r for r in rules if r.kernel_gate]
    else:
        # one float64 array per gate, in a tuple: the composed gate indexes it with constants,
        # so no array view is made per void step
        rule_params = tuple(r.kernel_params() for r in gates) or (np.zeros(1),)
        for r in rules:
            _call(r, "setup", ctx)
        # a rule that declares it writes the in-situ rock (an exhausted sector) changes what
        # counts as ore: recount the ore columns after set-up
        if rewrites_insitu:
            fp.ore_column_t = ore_columns(grid, dilution_codes, fp.influence, fp.level)
        even = config["draw_control"]["mode"] == "even"  # only even draw needs extracted heights
        dps = case.drawpoints  # in footprint order (fp.ids is its id column)
        # broken tonnes per metre of each drawpoint's column (t/m): height of draw is tonnes over it
        t_per_m = tonnes_per_metre(grid, fp.influence, fp.level)
        loop = _Loop(owed=np.zeros(n_dp), draw_count=np.zeros(n_dp, np.int64), status=np.full(n_dp, OPEN, np.int64),
                     entered=np.zeros(n_dp, bool), not_drawn_after_shut=np.zeros(n_dp),
                     window=DrawRules(config, n_dp),
                     control=DrawControl(config["draw_control"], dps["x"].to_numpy(float),
                                         dps["y"].to_numpy(float), t_per_m if even else np.ones(n_dp)),
                     t_per_m=t_per_m, rule_params=rule_params)
    is_dilution = ctx.dilution_by_code()
    registry.manager.hook.caveflow_run_started(run=ctx)
    writers = [r for r in rules if "state" in r.writes]
    walk.rules_keep_counts = bool(arch_threshold) and all(r.keeps_void_counts for r in writers)
    drawer = ShiftDrawer(kernel, grid, fp, weights, loop.rule_params, arch_threshold, np.uint64(seed),
                         rules_write_state=bool(writers) and not walk.rules_keep_counts,
                         has_gates=bool(gates), threads=threads, touched=walk.touched_columns,
                         rule_wakes=bool(writers))
    if restored is not None:
        # the walk's memory as it was: the void counts (this very array, which rules may hold)
        # and the grid state they count (the next draw brings them up to date), the wake queue
        drawer.counts.counts = walk.void_counts if arch_threshold else drawer.counts.counts
        if restored.state["counts_before"] is not None:
            drawer.counts.before = restored.state["counts_before"]
        np.copyto(drawer.queued, restored.state["queued"])
    walk.void_counts = drawer.counts.counts if arch_threshold else None
    walk.voids_stall = drawer.stalls
    timing: dict[str, float] = {"setup": time.perf_counter() - t0, "void_walk": 0.0}

    sched = case.schedule
    shifts = sched["shift"].to_numpy()
    # a hash look-up per row (a Series.map over a dict is far slower on a mine's schedule)
    sched_dp = pd.Index(fp.ids).get_indexer(sched["drawpoint"]).astype(np.int64)
    if (sched_dp < 0).any():  # load_case checks this; kept so a bad index can never be drawn
        row = int(np.flatnonzero(sched_dp < 0)[0])
        raise CaseError(case.folder / config["tables"]["schedule"], f"unknown drawpoint "
                        f"{sched['drawpoint'].iloc[row]!r}", row=row + 1, column="drawpoint")
    sched_t = sched["tonnes"].to_numpy(float)
    bounds = np.flatnonzero(np.diff(shifts)) + 1
    starts = np.concatenate([[0], bounds])
    ends = np.concatenate([bounds, [len(shifts)]])

    owed, draw_count, status, entered = loop.owed, loop.draw_count, loop.status, loop.entered
    not_drawn_after_shut, window, control = loop.not_drawn_after_shut, loop.window, loop.control
    cum = ctx.cum_tonnes
    entry_threshold = config["dilution_entry"]["threshold_pct"]
    entry_window = config["dilution_entry"]["window_shifts"]
    # looked up per drawn cell, never copied whole: a mine's grid has hundreds of millions
    mass, grade, material = (read_only(a) for a in (grid.insitu_mass, grid.insitu_grade, grid.insitu_material))
    ore_col = np.where(fp.ore_column_t > 0, fp.ore_column_t, np.nan)

    # no observer of shifts (a replay in a worker, a diagnosis): no tally is made for it
    observed = bool(registry.manager.hook.caveflow_shift_finished.get_hookimpls())
    reporters = [r for r in rules if type(r).report_draw is not RuleSet.report_draw]
    rows = loop.rows
    events = ctx.events
    ext_shift, ext_dp, ext_origin = loop.ext_shift, loop.ext_dp, loop.ext_origin
    bar = None if progress is False else tqdm(total=len(starts), initial=loop.next_index, unit="shift",
                                              desc=case.name, leave=False,
                                              disable=None if progress is None else False)

    phases = order_phases(seed, shifts[starts], n_dp)
    for k in range(loop.next_index, len(starts)):
        a, b = starts[k], ends[k]
        shift = int(shifts[a])
        ctx.shift = shift
        for r in rules:
            _call(r, "before_shift", ctx, shift, timing=timing)
        scheduled = np.zeros(n_dp)
        listed = np.zeros(n_dp, bool)
        scheduled[sched_dp[a:b]] = sched_t[a:b]
        listed[sched_dp[a:b]] = True
        shut = status == SHUT
        if not control.redistributes:
            not_drawn_after_shut[shut] += scheduled[shut]
        asked = control.request(scheduled, listed, ~shut, cum)  # draw control (as scheduled by default)
        owed[~shut] += asked[~shut]
        want = np.where(~shut & (owed > 0), np.floor(owed / fp.nominal_cell_t + 0.5), 0)
        order = interleave(want, phases[k])
        releases = np.zeros(n_dp, np.int64)
        blocked = np.zeros(n_dp, np.uint8)
        t_walk = time.perf_counter()
        d_log, o_log, steps = drawer.draw(order, owed, draw_count, releases, blocked)
        timing["void_walk"] += time.perf_counter() - t_walk
        loop.steps_total += steps
        ext_shift.append(np.full(len(d_log), shift, np.int32))
        ext_dp.append(d_log)
        ext_origin.append(o_log)

        drew, tonnes, metal, dil_t, shift_grade, shift_dil, pct = _tally_shift(
            d_log, o_log, mass, grade, material, is_dilution, ore_col, cum)  # cum in place: ctx.cum_tonnes
        if reporters:  # rules that alter what a shift's draw reports (metal, dilution tonnes)
            for r in reporters:
                _call(r, "report_draw", ctx, shift, tonnes, metal, dil_t, pct, timing=timing)
            shift_grade, shift_dil = _reported(drew, tonnes, metal, dil_t)

        hung = blocked == 1
        any_hung = hung.any()
        if any_hung:
            for d in np.flatnonzero(hung):
                events.append((shift, d, "hang_up", float(max(owed[d], 0.0)),
                               "nothing drawable at the opening: tonnes not drawn this shift"))
            owed[hung] = 0.0
        if releases.any():
            for d in np.flatnonzero(releases > 0):
                events.append((shift, d, "arch_broken", float(releases[d]),
                               "opening bridged by stalled voids; arch released to draw"))

        decided = window.close_shift(drew, tonnes, metal, dil_t, pct, status, entered)  # status, entered in place
        if decided.any_entry:
            for d in np.flatnonzero(decided.new_entry):
                events.append((shift, d, "dilution_entry", float(pct[d]),
                               f"dilution {decided.entry_dilution[d]:.1f} % >= {entry_threshold:g} % "
                               f"(window {entry_window} shifts)"))
        row_status = status.copy()
        if any_hung:
            row_status[hung & (status != SHUT)] = HUNG_UP
        if decided.any_shut:
            for d in np.flatnonzero(decided.shut):
                events.append((shift, d, "shut_off", float(pct[d]), window.reason(d, float(pct[d]))))
                owed[d] = 0.0
            status[decided.shut] = SHUT
            row_status[decided.shut] = SHUT

        emit = listed | drew
        idx = np.flatnonzero(emit)
        rows.append({"shift": np.full(len(idx), shift, np.int64), "dp": idx,
                     "scheduled_tonnes": scheduled[idx], "tonnes": tonnes[idx],
                     "grade": shift_grade[idx], "dilution_pct": shift_dil[idx],
                     "cum_tonnes": cum[idx], "pct_column": pct[idx],
                     "status": row_status[idx]})
        for r in rules:
            _call(r, "after_shift", ctx, shift, timing=timing)
        walk.touched_columns[:] = 0
        if walk.pending_wakes:
            t_walk = time.perf_counter()
            cells = np.concatenate(walk.pending_wakes)
            walk.pending_wakes.clear()
            loop.steps_total += drawer.wake(cells, len(cells), shift)
            timing["void_walk"] += time.perf_counter() - t_walk
        if observed:
            registry.manager.hook.caveflow_shift_finished(
                run=ctx, tally=ShiftTally(shift, scheduled, tonnes, shift_grade, shift_dil, cum.copy(),
                                          pct, row_status))
        if bar is not None:
            bar.update(1)
        if checkpoints is not None and checkpoints.due(k, len(starts)):
            t_ck = time.perf_counter()
            loop.next_index = k + 1
            checkpoints.write(identity, k + 1, shift,
                              {"ctx": ctx, "loop": loop, "counts_before": drawer.counts.before,
                               "queued": drawer.queued}, {id(v): n for n, v in named.items()})
            timing["checkpoint_write"] = timing.get("checkpoint_write", 0.0) + time.perf_counter() - t_ck
    if bar is not None:
        bar.close()
    drawer.close()
    if len(drawer.regions) > 1:
        timing.update({f"void_walk_{k}": v for k, v in drawer.seconds.items()})

    last_shift = int(shifts[-1])
    for d in np.flatnonzero(not_drawn_after_shut > 0):
        events.append((last_shift, d, "not_drawn", float(not_drawn_after_shut[d]),
                       "scheduled tonnes after shut-off, not drawn"))

    draw = _draw_table(rows, fp, case, loop.t_per_m)
    ev = _events_table(events, fp)
    extraction = pd.DataFrame({"shift": np.concatenate(ext_shift), "dp": np.concatenate(ext_dp),
                               "origin": np.concatenate(ext_origin)})
    info = _rules_info(rules, registry)
    wall = time.perf_counter() - t0
    timing["tally"] = wall - sum(v for k, v in timing.items() if not k.startswith("void_walk_"))
    result = RunResult(draw, ev, extraction, ctx, wall, loop.steps_total, info, timing,
                       kernel={"module": kernel.__name__, "compiled": list(drawer.compiled)})
    registry.manager.hook.caveflow_run_finished(run=ctx, result=result)
    return result


def _rules_info(rules: list[RuleSet], registry: Registry) -> list[dict[str, Any]]:
    """The run record's account of each active rule set: name, origin, parameters, options."""
    return [{"name": r.name, "origin": registry.origins.get(r.name, ""), "parameters": r.values,
             "options": r.option_values, "kernel_gate": r.kernel_gate} for r in rules]


def _events_table(events: list[tuple[int, int, str, float, str]], fp: Footprint) -> pd.DataFrame:
    """The contract's events table from (shift, drawpoint index, kind, value, detail) tuples,
    built by column, several times faster than from the tuples with a cast after (the same
    table, dtypes included: `str` columns, or object when there are no events)."""
    shift, dp, kind, value, detail = zip(*events, strict=True) if events else ((),) * 5
    return pd.DataFrame({"shift": np.array(shift, np.int64),
                         "drawpoint": pd.Series([fp.ids[d] for d in dp], dtype=object),
                         "kind": pd.Series(kind), "value": np.array(value, np.float64),  # str (object if none)
                         "detail": pd.Series(detail)})


def _draw_table(rows: list[dict[str, np.ndarray]], fp: Footprint, case: Case, t_per_m: np.ndarray) -> pd.DataFrame:
    """The contract's draw table, with `hod_m`: the height of draw (m), cumulative tonnes over
    the broken tonnes per metre of the drawpoint's column (its area of influence times the
    column's mean broken density; FlowSim's extracted height)."""
    cols = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]} if rows else {}
    ids = np.array(fp.ids, dtype=object)
    out = pd.DataFrame({
        "shift": cols["shift"],
        "drawpoint": ids[cols["dp"]],
        "tonnes": cols["tonnes"],
        "grade": cols["grade"],
        "dilution_pct": cols["dilution_pct"],
        "cum_tonnes": cols["cum_tonnes"],
        "pct_column": cols["pct_column"],
        "status": np.array(STATUS, dtype=object)[cols["status"]],
        "scheduled_tonnes": cols["scheduled_tonnes"],
        "hod_m": np.divide(cols["cum_tonnes"], t_per_m[cols["dp"]], out=np.zeros(len(cols["dp"])),
                           where=t_per_m[cols["dp"]] > 0),
    })
    if "date" in case.schedule:
        dates = case.schedule.groupby("shift")["date"].first()
        out["date"] = out["shift"].map(dates)
    return out
