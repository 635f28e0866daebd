"""FlowSim's charts as matplotlib figures, in the house style of `report.figure`.

* `mixing_chart`: the mixing chart (FlowSim Fig. 7): for each band of extracted height, the
  share of the drawn mass from each in-situ slice, stacked;
* `recovery_chart`: the recovery curves (FlowSim Fig. 8): % of each in-situ slice recovered by
  extracted height, with the total ore and metal recovery and the drawn grade;
* `ped_design_chart`: PED against drawpoint spacing (FlowSim Fig. 6), and against column
  height when given.

`caveflow run` writes the first two into its output folder (`mixing.png`, `recovery.png`);
the design sweeps write the third. Every command saves through `save`, so charts look alike.
Heights in m, shares and recoveries in %.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from .report import SIMULATED, figure

SLICE_COLOURS = "viridis"


def save(fig, path: str | Path) -> Path:
    """Write `fig` as a PNG at `path` and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    fig.savefig(path, format="png", bbox_inches="tight")
    plt.close(fig)
    return path


def _slice_label(bottom: float, top: float) -> str:
    return f"{bottom:g}-{top:g} m"


def mixing_chart(mixing: pd.DataFrame, title: str = "Mixing chart (FlowSim Fig. 7)"):
    """Stacked shares of each in-situ slice in the material drawn at each extracted height
    (`mixing` as in `recovery.mixing_and_recovery`)."""
    import matplotlib

    fig = figure(5.2, 3.4)
    ax = fig.add_subplot(1, 1, 1)
    if len(mixing):
        piv = mixing.pivot_table(index="extracted_height_m", columns="slice", values="fraction",
                                 fill_value=0.0).sort_index()
        bounds = mixing.drop_duplicates("slice").set_index("slice")[["slice_bottom_m", "slice_top_m"]]
        cmap = matplotlib.colormaps[SLICE_COLOURS]
        colours = [cmap(v) for v in np.linspace(0.0, 0.95, max(len(piv.columns), 1))]
        labels = [_slice_label(*bounds.loc[s]) for s in piv.columns]
        ax.stackplot(piv.index, piv.T.to_numpy() * 100, labels=labels, colors=colours, lw=0)
        ax.legend(title="in-situ slice (above the level)", fontsize=6, title_fontsize=6, ncol=2,
                  loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
        if piv.index.max() > piv.index.min():
            ax.set_xlim(piv.index.min(), piv.index.max())
    ax.set_ylim(0, 100)
    ax.set(xlabel="extracted height (m)", ylabel="% of the material drawn", title=title)
    return fig


def recovery_chart(recovery: pd.DataFrame, curve: pd.DataFrame, cutoff_height_m: float | None = None,
                   title: str = "Recovery curves (FlowSim Fig. 8)", max_slices: int = 10):
    """Per in-situ slice, % recovered by extracted height (the lowest `max_slices` slices), and
    the total ore and metal recovery; the drawn grade on the right axis. `cutoff_height_m`
    marks the height at which the drawn grade falls below a cut-off."""
    import matplotlib

    fig = figure(5.2, 3.4)
    ax = fig.add_subplot(1, 1, 1)
    cmap = matplotlib.colormaps[SLICE_COLOURS]
    slices = sorted(recovery["slice"].unique())[:max_slices] if len(recovery) else []
    for n, s in enumerate(slices):
        g = recovery[recovery["slice"] == s]
        ax.plot(g["extracted_height_m"], g["recovered_pct"], lw=0.9,
                color=cmap(0.95 * n / max(len(slices) - 1, 1)),
                label=_slice_label(g["slice_bottom_m"].iloc[0], g["slice_top_m"].iloc[0]))
    if len(curve):
        ax.plot(curve["extracted_height_m"], curve["ore_recovery_pct"], color="k", lw=1.6, label="ore, total")
        ax.plot(curve["extracted_height_m"], curve["metal_recovery_pct"], color="k", lw=1.0, ls="--",
                label="metal, total")
        g_ax = ax.twinx()
        g_ax.plot(curve["extracted_height_m"], curve["grade"], color=SIMULATED, lw=0.8, alpha=0.7)
        g_ax.set_ylabel("drawn grade", color=SIMULATED)
        g_ax.tick_params(axis="y", colors=SIMULATED)
        g_ax.spines["right"].set_visible(True)
    if cutoff_height_m is not None:
        ax.axvline(cutoff_height_m, color="0.3", ls=":", lw=0.9)
        ax.annotate("cut-off", (cutoff_height_m, 2), fontsize=6, rotation=90, ha="right", va="bottom")
    ax.set_ylim(0, 105)
    ax.set(xlabel="extracted height (m)", ylabel="% recovered", title=title)
    ax.legend(fontsize=6, ncol=2, loc="lower right", frameon=False)
    return fig


def ped_design_chart(by_spacing: Mapping[float, float], by_height: Mapping[float, float] | None = None,
                     spacing_label: str = "drawpoint spacing (m)",
                     title: str = "PED against layout (FlowSim Fig. 6)"):
    """Mean PED (% of column) against spacing, and against column height when given."""
    fig = figure(7.6 if by_height else 4.0, 3.0)
    ax = fig.add_subplot(1, 2 if by_height else 1, 1)
    ax.plot(list(by_spacing), list(by_spacing.values()), "o-", color=SIMULATED)
    ax.set(xlabel=spacing_label, ylabel="mean PED (% of column)")
    if by_height:
        ax2 = fig.add_subplot(1, 2, 2)
        ax2.plot(list(by_height), list(by_height.values()), "o-", color=SIMULATED)
        ax2.set(xlabel="ore column height (m)", ylabel="mean PED (% of column)")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def ped_spacing_chart(layouts: pd.DataFrame, title: str = "PED against layout (FlowSim Fig. 6)"):
    """Mean interior PED (% of column) against drawpoint spacing, one line per drift spacing,
    bars +/- one standard error of the mean over the realisations; and against ore column
    height when `layouts` has more than one (columns dc_m, de_m, ore_column_m, ped_pct, ped_se:
    `design.summary`)."""
    heights = sorted(layouts["ore_column_m"].unique())
    main_h = layouts["ore_column_m"].mode().iloc[0]
    fig = figure(7.6 if len(heights) > 1 else 4.0, 3.0)
    ax = fig.add_subplot(1, 2 if len(heights) > 1 else 1, 1)
    at = layouts[layouts["ore_column_m"] == main_h]
    import matplotlib

    cmap = matplotlib.colormaps[SLICE_COLOURS]
    dcs = sorted(at["dc_m"].unique())
    for n, (dc, g) in enumerate(at.groupby("dc_m")):
        g = g.sort_values("de_m")
        ax.errorbar(g["de_m"], g["ped_pct"], yerr=g["ped_se"], fmt="o-", ms=3.5, lw=1, capsize=2,
                    color=cmap(0.85 * n / max(len(dcs) - 1, 1)), label=f"drifts {dc:g} m apart")
    ax.set(xlabel="drawpoint spacing along the drift (m)", ylabel="mean interior PED (% of column)",
           title=f"{main_h:g} m ore column")
    ax.legend(fontsize=6, frameon=False)
    if len(heights) > 1:
        ax2 = fig.add_subplot(1, 2, 2)
        dc, de = layouts.groupby(["dc_m", "de_m"])["ore_column_m"].nunique().idxmax()  # the swept layout
        by_h = layouts[(layouts["dc_m"] == dc) & (layouts["de_m"] == de)].sort_values("ore_column_m")
        ax2.errorbar(by_h["ore_column_m"], by_h["ped_pct"], yerr=by_h["ped_se"], fmt="o-", ms=3.5, lw=1,
                     capsize=2, color=SIMULATED)
        ax2.set(xlabel="ore column height (m)", ylabel="mean interior PED (% of column)",
                title=f"{by_h['dc_m'].iloc[0]:g} x {by_h['de_m'].iloc[0]:g} m layout")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def recovery_cutoff_chart(curves: Mapping[str, pd.DataFrame], layouts: pd.DataFrame, cutoff_grade: float):
    """Per layout: total metal recovery (%) against extracted height (m), the point where the
    drawn grade falls below `cutoff_grade` marked (left); metal recovery at the cut-off by
    layout (right)."""
    fig = figure(7.6, 3.2)
    ax = fig.add_subplot(1, 2, 1)
    import matplotlib

    cmap = matplotlib.colormaps[SLICE_COLOURS]
    names = list(curves)
    for n, name in enumerate(names):
        c = curves[name]
        colour = cmap(0.9 * n / max(len(names) - 1, 1))
        ax.plot(c["extracted_height_m"], c["metal_recovery_pct"], lw=0.9, color=colour, label=name)
        row = layouts.set_index("layout").loc[name]
        if np.isfinite(row["height_at_cutoff_m"]):
            ax.plot(row["height_at_cutoff_m"], row["metal_recovery_at_cutoff_pct"], "o", ms=3.5, color=colour)
    ax.set(xlabel="extracted height (m)", ylabel="metal recovered (%)", ylim=(0, 105),
           title=f"recovery curves; dots: drawn grade below {cutoff_grade:g}")
    ax.legend(fontsize=5, frameon=False, loc="lower right")
    ax2 = fig.add_subplot(1, 2, 2)
    ordered = layouts.sort_values(["ore_column_m", "dc_m", "de_m"])
    ax2.barh(range(len(ordered)), ordered["metal_recovery_at_cutoff_pct"], color=SIMULATED)
    ax2.set_yticks(range(len(ordered)), [f"{r.dc_m:g} x {r.de_m:g} m, {r.ore_column_m:g} m" for r in
                                         ordered.itertuples()], fontsize=6)
    ax2.set(xlabel=f"metal recovery at cut-off {cutoff_grade:g} (%)", xlim=(0, 100))
    fig.tight_layout()
    return fig

