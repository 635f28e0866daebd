"""Draw control: how a shift's scheduled tonnes become what each drawpoint is asked to draw.

The schedule says which drawpoints are worked in a shift and how many tonnes each gives
(`[draw_control] mode` in case.toml):

* ``scheduled``: as scheduled. A shut drawpoint's tonnes are not drawn (the `not_drawn`
  event counts them).
* ``even``: even (uniform) draw. The shift's tonnes over the open drawpoints it lists are
  kept, but shared so that neighbours' extracted heights stay level: a drawpoint's share is
  its scheduled tonnes times ``1 + (h_nb - h) / height_tolerance_m``, clipped to
  ``[0, max_rate_factor]``, where h is its extracted height (m: tonnes drawn over the
  tonnes per metre of its area of influence) and h_nb the mean of its open neighbours' (those
  within `neighbour_radius_m`, by default 1.5 x the smallest drawpoint spacing). A drawpoint
  a tolerance or more ahead of its neighbours waits. Laubscher's draw-control practice:
  uneven draw lets waste in early through the over-drawn drawpoints (FlowSim, Fig. 9's
  isolated-draw zones; Susaeta 2004).
* ``target``: a production target per shift (`target_t_per_shift`, else the schedule's own
  total for the shift, shut drawpoints included) shared over the open drawpoints the shift
  lists, in proportion to their scheduled tonnes; with none of them open, over every open
  drawpoint that has drawn, equally. So shutting a drawpoint moves its tonnes to the others
  instead of losing them.

In ``even`` and ``target`` no drawpoint is asked more than `max_rate_factor` times its
scheduled tonnes (its loader's capacity); what that cap leaves is not drawn that shift. The
rules see only tonnes drawn and status: the walk, and so the grade, respond to them.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

MODES = ("scheduled", "even", "target")


def neighbours(x: np.ndarray, y: np.ndarray, radius_m: float | None):
    """Which drawpoints are neighbours: a sparse n x n 0/1 matrix (scipy CSR), 1 where two are
    within `radius_m` (m) in plan; by default 1.5 x the smallest spacing between two drawpoints
    (the ring of adjacent ones)."""
    from scipy.sparse import csr_matrix

    xy = np.stack([x, y], 1)
    n = len(xy)
    tree = cKDTree(xy)
    if radius_m is None and n >= 2:
        d, _ = tree.query(xy, k=2)
        radius_m = 1.5 * float(d[:, 1].min())
    pairs = tree.query_pairs(radius_m, output_type="ndarray") if n >= 2 else np.zeros((0, 2), np.int64)
    rows = np.concatenate([pairs[:, 0], pairs[:, 1]])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0]])
    return csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))


class DrawControl:
    """Turns a shift's scheduled tonnes into each drawpoint's request (see the module doc).

    `config`: the case's `[draw_control]`; `x`, `y`: drawpoint positions (m);
    `t_per_m`: tonnes per metre of extracted height of each drawpoint's area."""

    def __init__(self, config: dict, x: np.ndarray, y: np.ndarray, t_per_m: np.ndarray) -> None:
        self.mode = config["mode"]
        if self.mode not in MODES:
            raise ValueError(f"draw_control.mode {self.mode!r}; expected one of {MODES}")
        self.factor = float(config["max_rate_factor"])
        self.tolerance = float(config["height_tolerance_m"])
        self.target = config["target_t_per_shift"]
        self.t_per_m = np.where(t_per_m > 0, t_per_m, np.inf)
        self.nb = neighbours(np.asarray(x, float), np.asarray(y, float), config["neighbour_radius_m"]) \
            if self.mode == "even" else None

    @property
    def redistributes(self) -> bool:
        """Whether a shut drawpoint's scheduled tonnes go to others (not reported not drawn)."""
        return self.mode == "target"

    def request(self, scheduled: np.ndarray, listed: np.ndarray, is_open: np.ndarray,
                cum_tonnes: np.ndarray) -> np.ndarray:
        """Tonnes each drawpoint is asked to draw this shift (0 where shut)."""
        if self.mode == "scheduled":
            return np.where(is_open, scheduled, 0.0)
        if self.mode == "even":
            return self._even(scheduled, listed & is_open, is_open, cum_tonnes)
        return self._target(scheduled, listed, is_open, cum_tonnes)

    def _even(self, scheduled, worked, is_open, cum_tonnes) -> np.ndarray:
        total = scheduled[worked].sum()
        if total <= 0:
            return np.zeros_like(scheduled)
        h = cum_tonnes / self.t_per_m
        started = (is_open & (cum_tonnes > 0)).astype(float)
        n_nb = self.nb @ started  # open neighbours that have drawn, and the mean of their heights
        mean_nb = np.divide(self.nb @ (h * started), n_nb, out=h.copy(), where=n_nb > 0)
        lead = h - mean_nb  # 0 where a drawpoint has no such neighbour
        share = np.where(worked, scheduled * np.clip(1.0 - lead / self.tolerance, 0.0, self.factor), 0.0)
        if share.sum() <= 0:  # every worked drawpoint is ahead: draw them as scheduled
            share = np.where(worked, scheduled, 0.0)
        out = share * (total / share.sum())
        return np.minimum(out, self.factor * np.where(worked, scheduled, 0.0))

    def _target(self, scheduled, listed, is_open, cum_tonnes) -> np.ndarray:
        total = float(self.target) if self.target is not None else float(scheduled[listed].sum())
        out = np.zeros_like(scheduled)
        if total <= 0:
            return out
        worked = listed & is_open & (scheduled > 0)
        if worked.any():
            weight = np.where(worked, scheduled, 0.0)
            cap = self.factor * weight
        else:
            active = is_open & (cum_tonnes > 0)
            if not active.any():
                return out
            weight = active.astype(float)
            n_listed = max(int(listed.sum()), 1)
            cap = self.factor * weight * total / n_listed
        return np.minimum(weight * (total / weight.sum()), cap)
