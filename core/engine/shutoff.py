"""Dilution entry and shut-off: the per-drawpoint rules applied after every shift.

Both work on trailing windows of each drawpoint's own draw (its last `window_shifts` shifts
in which it drew), because a shift of a cellular automaton is a handful of cells: one waste
cell makes a shift 30 % dilute. `window_shifts = 1` is the contract's per-shift definition.

* Dilution entry (PED): the first shift at which the windowed dilution % reaches
  `dilution_entry.threshold_pct`; its value is `pct_column` at that shift.
* Shut-off, any of (`[shut_off]` in case.toml): windowed grade below `cutoff_grade`;
  windowed dilution above `dilution_limit_pct`; `pct_column` at or above `max_pct_column`.
  Economic (`economic = true`): the shift's value, tonnes x (grade x `metal_per_grade_unit`
  x `metallurgical_recovery` x `metal_price` - `cost_per_t`) from `[economics]`, has been
  negative for `tolerance_shifts` shifts of draw in a row (a drawpoint pays its way until its
  marginal tonne does not: the break-even grade is cost / (price x recovery x unit)).
  Grade, dilution and economic rules wait for `min_pct_column` % drawn; grade and dilution
  also for a full window.
  A shut drawpoint draws no more; what the schedule still asks of it is reported not drawn.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

# which test shut a drawpoint: bits of `DrawRules.tests`, in the order their reasons are given
GRADE_TEST, DILUTION_TEST, COLUMN_TEST, ECONOMIC_TEST = 1, 2, 4, 8
OPEN, DILUTING, SHUT = 0, 1, 2  # a drawpoint's status codes (engine.STATUS), which the rules read and set


def shift_value(tonnes: np.ndarray, metal: np.ndarray, economics: dict) -> np.ndarray:
    """Value ($) of what each drawpoint drew: recovered metal at the price, less the cost of
    every tonne drawn. `metal` is tonnes x grade in the block model's grade units."""
    e = economics
    return (metal * e["metal_per_grade_unit"] * e["metallurgical_recovery"] * e["metal_price"]
            - tonnes * e["cost_per_t"])


@dataclass
class ShiftRules:
    """What `DrawRules.close_shift` decided for one shift (arrays per drawpoint, the rules'
    own: the next shift overwrites them)."""

    new_entry: np.ndarray      # bool: dilution entry this shift
    entry_dilution: np.ndarray  # windowed dilution % the entry rule saw
    shut: np.ndarray           # bool: shut after this shift
    any_entry: bool
    any_shut: bool


class DrawRules:
    """Trailing windows of each drawpoint's draw, and the dilution-entry and shut-off rules
    applied to them after every shift (module docstring), for all drawpoints at once.

    The windows keep each drawpoint's last `window_shifts` shifts of draw in a ring; their
    sums are taken in ring order as numpy's `sum(axis=1)` took them before this was compiled
    (sequentially; pairwise with one drawpoint), so runs are bit-identical with earlier
    versions. Compiled (numba): the numpy version's ~30 calls on arrays of a few dozen
    drawpoints were a sixth of a 3 x 3 sector's replay (cProfile, 10 replays)."""

    def __init__(self, config: dict, n_dp: int) -> None:
        self.entry_cfg = config["dilution_entry"]
        self.shut_cfg = config["shut_off"]
        self.economics = config["economics"]
        self.entry_buf = np.zeros((2, int(self.entry_cfg["window_shifts"]), n_dp))
        self.entry_pos = np.zeros(n_dp, np.int64)
        self.shut_buf = np.zeros((3, int(self.shut_cfg["window_shifts"]), n_dp))
        self.shut_pos = np.zeros(n_dp, np.int64)
        self.shut_count = np.zeros(n_dp, np.int64)
        self.losing = np.zeros(n_dp, np.int64)  # shifts of draw in a row with a negative value
        self.value = np.zeros(n_dp)             # the last shift's value ($)
        self.grade = np.zeros(n_dp)             # windowed grade and dilution % the shut-off saw
        self.dilution_pct = np.zeros(n_dp)
        self.entry_dilution = np.zeros(n_dp)
        self.new_entry = np.zeros(n_dp, np.bool_)
        self.tests = np.zeros(n_dp, np.uint8)  # bits of the shut-off tests that hit (GRADE_TEST ...)
        c = self.shut_cfg
        unset = np.nan
        # one float array for the compiled rules; NaN marks a test that is off
        self.limits = np.array([
            float(self.entry_cfg["threshold_pct"]),
            unset if c["cutoff_grade"] is None else float(c["cutoff_grade"]),
            unset if c["dilution_limit_pct"] is None else float(c["dilution_limit_pct"]),
            unset if c["max_pct_column"] is None else float(c["max_pct_column"]),
            float(c["min_pct_column"]),
            float(c["tolerance_shifts"]) if c["economic"] else unset])

    def close_shift(self, drew: np.ndarray, tonnes: np.ndarray, metal: np.ndarray, dilution_t: np.ndarray,
                    pct_column: np.ndarray, status: np.ndarray, entered: np.ndarray) -> ShiftRules:
        """Push the shift into the windows and apply the rules: a drawpoint that drew and
        whose windowed dilution reaches the threshold enters dilution (`entered` set, an
        open `status` becomes DILUTING, in place); then the shut-off tests on every
        drawpoint not shut. `metal`: tonnes x grade (grade units); `dilution_t`: tonnes of
        dilution; `pct_column`: % of ore column drawn."""
        if self.shut_cfg["economic"]:
            self.value[:] = shift_value(tonnes, metal, self.economics)
        flags = _close_shift(drew, tonnes, metal, dilution_t, pct_column, status, entered,
                             self.entry_buf, self.entry_pos, self.shut_buf, self.shut_pos, self.shut_count,
                             self.losing, self.value, self.limits, self.entry_dilution, self.grade,
                             self.dilution_pct, self.new_entry, self.tests)
        return ShiftRules(self.new_entry, self.entry_dilution, self.tests > 0, bool(flags & 1), bool(flags & 2))

    def reason(self, d: int, pct_column: float) -> str:
        """Why drawpoint d was shut: the first test that hit, in the order of the module doc."""
        cfg, e, w, hit = self.shut_cfg, self.economics, self.shut_cfg["window_shifts"], int(self.tests[d])
        if hit & GRADE_TEST:
            return (f"grade {self.grade[d]:.3f} below cut-off {cfg['cutoff_grade']:g} "
                    f"over its last {w} shifts of draw")
        if hit & DILUTION_TEST:
            return (f"dilution {self.dilution_pct[d]:.1f} % above limit "
                    f"{cfg['dilution_limit_pct']:g} % over its last {w} shifts of draw")
        if hit & COLUMN_TEST:
            return f"drew {pct_column:.1f} % of its column, limit {cfg['max_pct_column']:g} %"
        return (f"shift value {self.value[d]:,.0f} $ negative for {cfg['tolerance_shifts']} shifts of draw "
                f"in a row (price {e['metal_price']:g} $/t, recovery {e['metallurgical_recovery']:g}, "
                f"cost {e['cost_per_t']:g} $/t)")


@numba.njit(cache=True)
def _window_sum(buf, k, d):
    """buf[k, :, d] summed as numpy's `buf.sum(axis=1)` sums it: in order along the window,
    except with one drawpoint, where that axis is contiguous and numpy sums pairwise."""
    length = buf.shape[1]
    if buf.shape[2] == 1:
        return _pairwise(buf[k, :, 0], 0, length)
    s = buf[k, 0, d]
    for i in range(1, length):
        s += buf[k, i, d]
    return s


@numba.njit(cache=True)
def _pairwise_block(a, lo, n):
    """numpy's pairwise sum of a[lo:lo + n] for n <= 128: in order below 8 values, else eight
    running sums combined as a tree (numpy/_core/src/umath/loops_utils.h.src)."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r = np.empty(8)
    for j in range(8):
        r[j] = a[lo + j]
    i = 8
    while i < n - (n % 8):
        for j in range(8):
            r[j] += a[lo + i + j]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@numba.njit(cache=True)
def _pairwise(a, lo, n):
    """numpy's pairwise sum of a[lo:lo + n]: above 128 values the two halves (cut at a
    multiple of 8) are summed apart and added. numpy recurses; numba's cache does not take a
    recursive function, so the recursion runs on an explicit stack."""
    if n <= 128:
        return _pairwise_block(a, lo, n)
    todo = np.empty((64, 3), np.int64)   # (lo, n, 0: to sum / 1: add the last two sums)
    sums = np.empty(64)
    top, done = 0, 0
    todo[0, 0], todo[0, 1], todo[0, 2] = lo, n, 0
    top = 1
    while top > 0:
        top -= 1
        lo_, n_, stage = todo[top, 0], todo[top, 1], todo[top, 2]
        if stage == 1:
            done -= 1
            sums[done - 1] = sums[done - 1] + sums[done]
        elif n_ <= 128:
            sums[done] = _pairwise_block(a, lo_, n_)
            done += 1
        else:
            n2 = n_ // 2
            n2 -= n2 % 8
            todo[top, 0], todo[top, 1], todo[top, 2] = lo_, n_, 1
            todo[top + 1, 0], todo[top + 1, 1], todo[top + 1, 2] = lo_ + n2, n_ - n2, 0
            todo[top + 2, 0], todo[top + 2, 1], todo[top + 2, 2] = lo_, n2, 0
            top += 3
    return sums[0]


@numba.njit(cache=True)
def _close_shift(drew, tonnes, metal, dil_t, pct_column, status, entered, entry_buf, entry_pos,
                 shut_buf, shut_pos, shut_count, losing, value, limits, entry_dil, grade, dil_pct,
                 new_entry, tests):
    """DrawRules.close_shift compiled (`value`: the shift's value, when the economic rule is
    on); returns bit 1 if any drawpoint entered, bit 2 if any shut."""
    n_dp = drew.shape[0]
    entry_len, shut_len = entry_buf.shape[1], shut_buf.shape[1]
    threshold, cutoff, dil_limit, max_pct = limits[0], limits[1], limits[2], limits[3]
    min_pct, tolerance = limits[4], limits[5]
    for d in range(n_dp):
        if drew[d]:
            q = entry_pos[d]
            entry_buf[0, q, d], entry_buf[1, q, d] = tonnes[d], dil_t[d]
            entry_pos[d] = (q + 1) % entry_len
            q = shut_pos[d]
            shut_buf[0, q, d], shut_buf[1, q, d], shut_buf[2, q, d] = tonnes[d], metal[d], dil_t[d]
            shut_pos[d] = (q + 1) % shut_len
            shut_count[d] += 1
            if not np.isnan(tolerance):
                losing[d] = losing[d] + 1 if value[d] < 0 else 0
    flags = 0
    for d in range(n_dp):
        t = _window_sum(entry_buf, 0, d)
        dil = _window_sum(entry_buf, 1, d)
        entry_dil[d] = 100 * dil / t if t > 0 else 0.0
        new_entry[d] = t > 0 and entry_dil[d] >= threshold and not entered[d] and drew[d]
        if new_entry[d]:
            entered[d] = True
            flags |= 1
        if status[d] != SHUT and entered[d]:
            status[d] = DILUTING
        is_open = status[d] != SHUT
        t = _window_sum(shut_buf, 0, d)
        m = _window_sum(shut_buf, 1, d)
        dil = _window_sum(shut_buf, 2, d)
        grade[d] = m / t if t > 0 else 0.0
        dil_pct[d] = 100 * dil / t if t > 0 else 0.0
        ready = is_open and shut_count[d] >= shut_len and pct_column[d] >= min_pct and t > 0
        hit = 0
        if ready and not np.isnan(cutoff) and grade[d] < cutoff:
            hit |= GRADE_TEST
        if ready and not np.isnan(dil_limit) and dil_pct[d] > dil_limit:
            hit |= DILUTION_TEST
        if is_open and not np.isnan(max_pct) and pct_column[d] >= max_pct:
            hit |= COLUMN_TEST
        if is_open and not np.isnan(tolerance) and losing[d] >= tolerance and pct_column[d] >= min_pct:
            hit |= ECONOMIC_TEST
        tests[d] = hit
        if hit:
            flags |= 2
    return flags
