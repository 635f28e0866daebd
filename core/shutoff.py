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

import numpy as np


def shift_value(tonnes: np.ndarray, metal: np.ndarray, economics: dict) -> np.ndarray:
    """Value ($) of what each drawpoint drew: recovered metal at the price, less the cost of
    every tonne drawn. `metal` is tonnes x grade in the block model's grade units."""
    e = economics
    return (metal * e["metal_per_grade_unit"] * e["metallurgical_recovery"] * e["metal_price"]
            - tonnes * e["cost_per_t"])


class TrailingWindow:
    """Sum of the last `length` values each drawpoint recorded (only shifts it drew count)."""

    def __init__(self, length: int, n_dp: int, n_series: int) -> None:
        self.length = int(length)
        self.buf = np.zeros((n_series, self.length, n_dp))
        self.pos = np.zeros(n_dp, np.int64)
        self.count = np.zeros(n_dp, np.int64)

    def push(self, mask: np.ndarray, *series: np.ndarray) -> None:
        d = np.flatnonzero(mask)
        for s, values in enumerate(series):
            self.buf[s, self.pos[d], d] = values[d]
        self.pos[d] = (self.pos[d] + 1) % self.length
        self.count[d] += 1

    def sums(self) -> np.ndarray:
        return self.buf.sum(axis=1)

    @property
    def full(self) -> np.ndarray:
        return self.count >= self.length


@dataclass
class ShutOffDecision:
    shut: np.ndarray           # bool per drawpoint: shut after this shift
    reason: list[str]          # per drawpoint, '' where not shut


class DrawRules:
    """Track windows and decide dilution entry and shut-off for all drawpoints at once."""

    def __init__(self, config: dict, n_dp: int) -> None:
        self.entry_cfg = config["dilution_entry"]
        self.shut_cfg = config["shut_off"]
        self.economics = config["economics"]
        self.entry_window = TrailingWindow(self.entry_cfg["window_shifts"], n_dp, 2)
        self.shut_window = TrailingWindow(self.shut_cfg["window_shifts"], n_dp, 3)
        self.losing = np.zeros(n_dp, np.int64)  # shifts of draw in a row with a negative value
        self.value = np.zeros(n_dp)             # the last shift's value ($)

    def update(self, drew: np.ndarray, tonnes: np.ndarray, metal: np.ndarray,
               dilution_t: np.ndarray) -> None:
        """`metal`: tonnes x grade (grade units); `dilution_t`: tonnes of dilution."""
        self.entry_window.push(drew, tonnes, dilution_t)
        self.shut_window.push(drew, tonnes, metal, dilution_t)
        if self.shut_cfg["economic"]:
            self.value = shift_value(tonnes, metal, self.economics)
            self.losing[drew] = np.where(self.value[drew] < 0, self.losing[drew] + 1, 0)

    def entry_reached(self) -> tuple[np.ndarray, np.ndarray]:
        """(reached, windowed dilution %) per drawpoint."""
        t, dil = self.entry_window.sums()
        pct = np.divide(100 * dil, t, out=np.zeros_like(t), where=t > 0)
        return (t > 0) & (pct >= self.entry_cfg["threshold_pct"]), pct

    def shut_off(self, open_: np.ndarray, pct_column: np.ndarray) -> ShutOffDecision:
        cfg = self.shut_cfg
        t, metal, dil = self.shut_window.sums()
        grade = np.divide(metal, t, out=np.zeros_like(t), where=t > 0)
        dil_pct = np.divide(100 * dil, t, out=np.zeros_like(t), where=t > 0)
        ready = open_ & self.shut_window.full & (pct_column >= cfg["min_pct_column"]) & (t > 0)
        shut = np.zeros_like(open_)
        reason = [""] * len(open_)
        w = cfg["window_shifts"]
        tests = []
        if cfg["cutoff_grade"] is not None:
            tests.append((ready & (grade < cfg["cutoff_grade"]),
                          lambda d: f"grade {grade[d]:.3f} below cut-off {cfg['cutoff_grade']:g} "
                                    f"over its last {w} shifts of draw"))
        if cfg["dilution_limit_pct"] is not None:
            tests.append((ready & (dil_pct > cfg["dilution_limit_pct"]),
                          lambda d: f"dilution {dil_pct[d]:.1f} % above limit "
                                    f"{cfg['dilution_limit_pct']:g} % over its last {w} shifts of draw"))
        if cfg["max_pct_column"] is not None:
            tests.append((open_ & (pct_column >= cfg["max_pct_column"]),
                          lambda d: f"drew {pct_column[d]:.1f} % of its column, limit "
                                    f"{cfg['max_pct_column']:g} %"))
        if cfg["economic"]:
            n = cfg["tolerance_shifts"]
            e = self.economics
            tests.append((open_ & (self.losing >= n) & (pct_column >= cfg["min_pct_column"]),
                          lambda d: f"shift value {self.value[d]:,.0f} $ negative for {n} shifts of draw in a row "
                                    f"(price {e['metal_price']:g} $/t, recovery {e['metallurgical_recovery']:g}, "
                                    f"cost {e['cost_per_t']:g} $/t)"))
        for hit, why in tests:
            for d in np.flatnonzero(hit & ~shut):
                reason[d] = why(d)
            shut |= hit
        return ShutOffDecision(shut, reason)
