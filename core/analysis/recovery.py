"""Mixing chart, recovery curves and recovery at a shut-off, from the drawn rocks' in-situ origins.

After FlowSim's "FlowSim: a tool for determining drawpoint spacing" (Castro, Gonzalez &
Arancibia 2009, Figs. 7 and 8):

* extracted height: a drawpoint's cumulative tonnes over its area of influence and the mean
  broken density of its column (m): h = t / (A rho). Every drawn cell is given the extracted
  height of its drawpoint when it was drawn;
* in-situ slices: horizontal slices `slice_m` thick counted from the drawpoint's extraction
  level (slice 0 at the bottom); a drawn rock belongs to the slice of its in-situ cell;
* mixing chart (Fig. 7): for each band of extracted height, the share of the drawn mass
  that came from each in-situ slice (`mixing.parquet`);
* recovery curves (Fig. 8): for each in-situ slice, the % of its in-situ tonnes inside the
  drawpoints' areas recovered by each extracted height (`recovery.parquet`), with the total
  curve of ore and metal recovery, drawn grade and dilution per band (`recovery_curve.parquet`);
* FlowSim's worked example reads off the height at which the drawn grade falls below the
  cut-off (with zero-grade waste and 1 % ore, 0.6 % is 40 % dilution) and adds the slice
  recoveries at that height: `recovery_at_cutoff` (also for a dilution limit). This needs a run drawn past the cut-off
  (no shut-off), like FlowSim's curves. The recovery a run with shut-off actually achieved,
  drawpoint by drawpoint, is `achieved_recovery`.

All tonnes in t, heights in m, recoveries and dilution in % (of in-situ tonnes or metal).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from ..model.columns import tonnes_per_metre
from ..plugin.context import RunResult


def _drawn(result: RunResult, slice_m: float) -> pd.DataFrame:
    """One row per drawn cell: drawpoint, extracted height (m) after it, slice, mass, metal, dilution."""
    ctx = result.context
    grid = ctx.grid
    nz = grid.geometry.shape[2]
    dz = grid.geometry.cell_size[2]
    t_per_m = tonnes_per_metre(grid, ctx.footprint.influence, ctx.footprint.level)
    level = ctx.footprint.level.astype(np.int64)
    ext = result.extraction
    dp = ext["dp"].to_numpy(np.int64)
    o = ext["origin"].to_numpy(np.int64)
    m = grid.insitu_mass[o].astype(np.float64)
    # extraction order within each drawpoint is kept; as 16-bit keys numpy's stable sort is a
    # radix sort (several times faster on a mine's millions of cells), the same permutation
    keys = dp.astype(np.int16) if len(ctx.footprint.ids) <= np.iinfo(np.int16).max else dp
    order = np.argsort(keys, kind="stable")
    cum = np.empty(len(dp))
    cum[order] = pd.Series(m[order]).groupby(dp[order]).cumsum().to_numpy()
    height = np.divide(cum, t_per_m[dp], out=np.zeros(len(dp)), where=t_per_m[dp] > 0)
    k_above = o % nz - level[dp]
    is_dil = ctx.dilution_by_code()[grid.insitu_material[o]]
    return pd.DataFrame({"dp": dp, "height_m": height, "slice": np.floor(k_above * dz / slice_m).astype(np.int64),
                         "mass_t": m, "metal": m * grid.insitu_grade[o], "dilution_t": m * is_dil,
                         "ore_t": m * ~is_dil})


def _insitu_slices(result: RunResult, slice_m: float) -> pd.DataFrame:
    """In-situ tonnes, ore tonnes and metal of each slice inside the drawpoints' areas (the
    slices that hold at least one cell)."""
    ctx = result.context
    grid, fp = ctx.grid, ctx.footprint
    geom = grid.geometry
    nx, ny, nz = geom.shape
    material = grid.insitu_material.reshape(geom.shape)
    mass_cells = grid.insitu_mass.reshape(geom.shape)
    grade_cells = grid.insitu_grade.reshape(geom.shape)
    is_dil_code = ctx.dilution_by_code()
    k = np.arange(nz)
    n_slices = int(np.floor((nz - 1) * geom.cell_size[2] / slice_m)) + 1
    cells = np.zeros(n_slices, np.int64)
    sums = np.zeros((3, n_slices))  # in-situ t, ore t, metal
    for i in range(nx):  # one x-slice at a time: no whole-grid temporary
        owner = fp.influence[i]
        valid = owner >= 0
        above = k[None, :] - fp.level[np.where(valid, owner, 0)][:, None]
        keep = valid[:, None] & (above >= 0)
        if not keep.any():
            continue
        mass = mass_cells[i][keep].astype(np.float64)
        sl = np.floor(above[keep] * geom.cell_size[2] / slice_m).astype(np.int64)
        cells += np.bincount(sl, minlength=n_slices)
        sums[0] += np.bincount(sl, mass, n_slices)
        sums[1] += np.bincount(sl, mass * ~is_dil_code[material[i][keep]], n_slices)
        sums[2] += np.bincount(sl, mass * grade_cells[i][keep], n_slices)
    present = cells > 0
    return pd.DataFrame({"insitu_t": sums[0][present], "insitu_ore_t": sums[1][present],
                         "insitu_metal": sums[2][present]},
                        index=pd.Index(np.flatnonzero(present), name="slice"))


def mixing_and_recovery(result: RunResult, slice_m: float = 10.0, band_m: float = 5.0
                        ) -> dict[str, pd.DataFrame]:
    """FlowSim's mixing chart and recovery curves as tables (see the module docstring)."""
    drawn = _drawn(result, slice_m)
    insitu = _insitu_slices(result, slice_m)
    band = np.floor(drawn["height_m"] / band_m).astype(np.int64)
    drawn = drawn.assign(band=band)
    by = drawn.groupby(["band", "slice"])["mass_t"].sum().rename("mass_t").reset_index()
    by["fraction"] = by["mass_t"] / by.groupby("band")["mass_t"].transform("sum")
    mixing = pd.DataFrame({
        "extracted_height_m": (by["band"] + 0.5) * band_m, "slice": by["slice"],
        "slice_bottom_m": by["slice"] * slice_m, "slice_top_m": (by["slice"] + 1) * slice_m,
        "mass_t": by["mass_t"], "fraction": by["fraction"]})

    bands = np.arange(0, int(band.max()) + 1 if len(band) else 0)
    slices = insitu.index.to_numpy()
    grid = pd.MultiIndex.from_product([bands, slices], names=["band", "slice"])
    got = by.set_index(["band", "slice"])["mass_t"].reindex(grid, fill_value=0.0)
    cum = got.groupby(level="slice").cumsum()
    rec = cum.reset_index(name="recovered_t")
    rec["insitu_t"] = insitu["insitu_t"].reindex(rec["slice"]).to_numpy()
    recovery = pd.DataFrame({
        "extracted_height_m": (rec["band"] + 1) * band_m, "slice": rec["slice"],
        "slice_bottom_m": rec["slice"] * slice_m, "slice_top_m": (rec["slice"] + 1) * slice_m,
        "recovered_t": rec["recovered_t"],
        "recovered_pct": 100 * rec["recovered_t"] / rec["insitu_t"]})

    per_band = drawn.groupby("band")[["mass_t", "metal", "dilution_t", "ore_t"]].sum().reindex(bands, fill_value=0)
    ore_total = float(insitu["insitu_ore_t"].sum())
    metal_total = float(insitu["insitu_metal"].sum())
    with np.errstate(invalid="ignore", divide="ignore"):
        curve = pd.DataFrame({
            "extracted_height_m": (bands + 1) * band_m,
            "drawn_t": per_band["mass_t"].to_numpy(),
            "grade": (per_band["metal"] / per_band["mass_t"]).to_numpy(),
            "dilution_pct": (100 * per_band["dilution_t"] / per_band["mass_t"]).to_numpy(),
            "ore_recovery_pct": 100 * per_band["ore_t"].cumsum().to_numpy() / ore_total,
            "metal_recovery_pct": 100 * per_band["metal"].cumsum().to_numpy() / metal_total,
        })
    return {"mixing": mixing, "recovery": recovery, "recovery_curve": curve}


@dataclass(frozen=True)
class CutoffRecovery:
    """FlowSim's reading of the curves at a cut-off grade."""

    cutoff_grade: float | None
    height_m: float           # extracted height (m) after which the drawn grade is below cut-off
    dilution_pct: float       # dilution of the material drawn at that height
    ore_recovery_pct: float   # % of the in-situ ore tonnes recovered by then
    metal_recovery_pct: float


def recovery_at_cutoff(curve: pd.DataFrame, cutoff_grade: float | None = None, *,
                       dilution_limit_pct: float | None = None) -> CutoffRecovery:
    """Read the recovery curve at the first band whose drawn grade is below `cutoff_grade`
    (FlowSim's worked example), or whose dilution reaches `dilution_limit_pct`: the shut-off
    rule turned into total recovery. `curve` must come from a run drawn past the shut-off."""
    if (cutoff_grade is None) == (dilution_limit_pct is None):
        raise ValueError("give one of cutoff_grade and dilution_limit_pct")
    if cutoff_grade is not None:
        below = np.flatnonzero(curve["grade"].to_numpy() < cutoff_grade)
        rule = f"the drawn grade never falls below {cutoff_grade}"
    else:
        below = np.flatnonzero(curve["dilution_pct"].to_numpy() >= dilution_limit_pct)
        rule = f"the dilution never reaches {dilution_limit_pct} %"
    if not len(below):
        raise ValueError(f"{rule}: draw further, or switch the shut-off off, to read the "
                         "recovery at this rule")
    b = int(below[0])
    prev = curve.iloc[b - 1] if b > 0 else None
    return CutoffRecovery(
        cutoff_grade, float(prev["extracted_height_m"]) if prev is not None else 0.0,
        float(curve["dilution_pct"].iloc[b]),
        float(prev["ore_recovery_pct"]) if prev is not None else 0.0,
        float(prev["metal_recovery_pct"]) if prev is not None else 0.0)


def achieved_recovery(result: RunResult) -> dict[str, float]:
    """What a run (with its own shut-off rules) recovered: % of the in-situ ore tonnes and metal
    of the drawpoints' columns; at shut-off, the mean over the shut drawpoints of the dilution
    the rule saw (over each one's last `shut_off.window_shifts` shifts of draw: one shift of a
    cellular automaton is a handful of cells) and of the extracted height (m)."""
    ctx = result.context
    grid = ctx.grid
    o = result.extraction["origin"].to_numpy(np.int64)
    m = grid.insitu_mass[o].astype(np.float64)
    drawn_ore_t = float(m[~ctx.dilution_by_code()[grid.insitu_material[o]]].sum())
    drawn_metal = float(m @ grid.insitu_grade[o].astype(np.float64))
    insitu = _insitu_slices(result, 1e9).sum()
    ev = result.events
    shut = ev[ev["kind"] == "shut_off"]
    fp = ctx.footprint
    t_per_m = pd.Series(tonnes_per_metre(grid, fp.influence, fp.level), index=fp.ids)
    # each drawpoint's row of the shift it shut in: what it had drawn then
    at_shut = result.draw.merge(shut[["drawpoint", "shift"]], on=["drawpoint", "shift"])
    heights = (at_shut["cum_tonnes"] / t_per_m.reindex(at_shut["drawpoint"]).to_numpy()).tolist()
    # the dilution the shut-off rule saw: over the drawpoint's last `window_shifts` shifts of draw
    w = int(ctx.config["shut_off"]["window_shifts"])
    drawn = result.draw[result.draw["tonnes"] > 0].merge(shut[["drawpoint", "shift"]].rename(columns={"shift": "at"}),
                                                         on="drawpoint")
    last = drawn[drawn["shift"] <= drawn["at"]].sort_values("shift").groupby("drawpoint").tail(w)
    dil = (last["tonnes"] * last["dilution_pct"]).groupby(last["drawpoint"]).sum() / \
        last.groupby("drawpoint")["tonnes"].sum()
    return {
        "ore_recovery_pct": 100 * drawn_ore_t / float(insitu["insitu_ore_t"]),
        "metal_recovery_pct": 100 * drawn_metal / float(insitu["insitu_metal"]),
        "dilution_at_shutoff_pct": float(dil.mean()) if len(dil) else float("nan"),
        "height_at_shutoff_m": float(np.mean(heights)) if heights else float("nan"),
        "drawpoints_shut": int(len(shut)),
    }
