"""Benchmark cases, generated on demand (never committed): a panel cave of any size.

`panel_cave(folder, ...)` writes a complete case folder: a regular array of drawpoints
(production drifts `drift_spacing_m` apart, drawpoints `drawpoint_spacing_m` apart along
them, as in FlowSim's El Teniente layout), a broken column of ore up to a contact and a
waste cap above it, on cubic cells, and a multi-year schedule in the style of a real panel
cave: drifts open one after another as the undercut advances, each drawpoint ramps up over
its first month, rates differ by drawpoint and shift, and some shifts draw nothing. The
schedule asks for `draw_mt` million tonnes in all, and all of it is drawn (a replay of
history: no shut-off rule closes a drawpoint early).

With the defaults (20 x 20 drawpoints at 30 x 25 m, 2 m cells, a 220 m column of 170 m of
ore under 50 m of waste, 2.7 t/m3, 160 Mt over five years) the grid holds 8.25 million cells
and 178 Mt; the schedule asks for 116 % of the ore column, 7.4 million cells: the size of
PGCA's advertised 160 Mt panel cave.

The block model is written as Parquet, as large cases are in practice; `caveflow run` reads
it like any case.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd


def panel_cave(folder: Path, *, n_drifts: int = 20, per_drift: int = 20, drift_spacing_m: float = 30.0,
               drawpoint_spacing_m: float = 25.0, cell_m: float = 2.0, column_m: float = 220.0,
               contact_m: float = 170.0, density: float = 2.7, draw_mt: float = 160.0,
               years: float = 5.0, shifts_per_day: int = 3, seed: int = 160,
               rules: str = "") -> Path:
    """Write the case into `folder` and return it. Sizes in metres, density in t/m3."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    nx = int(round(n_drifts * drift_spacing_m / cell_m))
    ny = int(round(per_drift * drawpoint_spacing_m / cell_m))
    nz = int(round(column_m / cell_m))
    xs = cell_m * (0.5 + np.arange(nx))
    ys = cell_m * (0.5 + np.arange(ny))
    zs = cell_m * (0.5 + np.arange(nz))
    ore_z = zs < contact_m
    n = nx * ny * nz
    bm = pd.DataFrame({
        "x": np.repeat(xs, ny * nz),
        "y": np.tile(np.repeat(ys, nz), nx),
        "z": np.tile(zs, nx * ny),
        # the ore's grade varies a little by level, as a block model's would
        "grade": np.tile(np.where(ore_z, 1.0 + 0.1 * np.sin(zs / 37.0), 0.0), nx * ny).astype(np.float32),
        "material": pd.Categorical.from_codes(np.tile(np.where(ore_z, 0, 1), nx * ny), ["ore", "waste"]),
    })
    assert len(bm) == n
    bm.to_parquet(folder / "block_model.parquet", index=False)

    ids, dx_, dy_ = [], [], []
    for a in range(n_drifts):
        for b in range(per_drift):
            ids.append(f"P{a:02d}{b:02d}")
            dx_.append(drift_spacing_m * (a + 0.5))
            dy_.append(drawpoint_spacing_m * (b + 0.5))
    dps = pd.DataFrame({"id": ids, "x": dx_, "y": dy_, "z": 0.0, "width": 5.0,
                        "cluster": [f"drift{a:02d}" for a in range(n_drifts) for _ in range(per_drift)]})
    dps.to_csv(folder / "drawpoints.csv", index=False)

    n_shifts = int(years * 365 * shifts_per_day)
    opening_lag = int(0.25 * n_shifts / max(n_drifts - 1, 1))  # the undercut crosses in a quarter of the time
    start = np.repeat(np.arange(n_drifts) * opening_lag, per_drift)
    ramp_shifts = 30 * shifts_per_day
    per_dp = draw_mt * 1e6 / len(ids)
    rows_s, rows_d, rows_t = [], [], []
    for d in range(len(ids)):
        s = np.arange(start[d], n_shifts)
        ramp = np.minimum(1.0, 0.3 + 0.7 * (s - start[d]) / ramp_shifts)
        rate = ramp * np.maximum(0.0, 1 + 0.3 * rng.standard_normal(len(s)))
        rate[rng.random(len(s)) < 0.08] = 0.0
        t = per_dp * rate / rate.sum()
        rows_s.append(s)
        rows_d.append(np.full(len(s), d))
        rows_t.append(np.round(t, 1))
    sched = pd.DataFrame({"shift": np.concatenate(rows_s), "drawpoint": np.array(ids)[np.concatenate(rows_d)],
                          "tonnes": np.concatenate(rows_t)})
    sched = sched.sort_values(["shift", "drawpoint"], kind="stable")
    sched.to_parquet(folder / "schedule.parquet", index=False)
    (folder / "case.toml").write_text(f"""name = "{folder.name}"
description = "generated panel cave: {len(ids)} drawpoints, {cell_m:g} m cells, {column_m:g} m column, {draw_mt:g} Mt"
seed = {seed}
dilution_materials = ["waste"]
[tables]
block_model = "block_model.parquet"
drawpoints = "drawpoints.csv"
schedule = "schedule.parquet"
[grid]
default_density = {density}
[dilution_entry]
threshold_pct = 10.0
window_shifts = 3
[rules.surface_flow]
repose_angle = 45.0
{rules}
""")
    return folder


def concealed_panel(folder: Path, *, reach_m: float = 25.0, noise_seed: int = 160, **panel) -> tuple[Path, Path]:
    """A panel cave (`panel_cave`, with `panel`'s sizes) whose recordings hide lateral dilution:
    an exhausted sector along the east side, `reach_m` (m) into the footprint (the strip of
    Castro & Paredes 2014, as `lateral_dilution` lays it), sampled as a mine samples
    (`synth.Sampling`: a third of the shifts drawn, assay and eye-reading noise). The case
    as the user has it, without the sector, is `folder/case`; the recordings are its
    `recorded.csv`; the truth goes to `folder/truth`, which the diagnosis never reads.
    Returns (case folder, recordings): `mine_scale.py`'s case."""
    from caveflow.core.diagnosis.synth import Concealment, synthesize
    from caveflow.core.inputs.case import load_case
    from caveflow.plugins.lateral_dilution import LateralDilution

    case = panel_cave(folder / "case", **panel)
    settings = {"side": "east", "reach_m": reach_m}
    acts_on = LateralDilution.acts_on(load_case(case, ['tables.recorded=""']), settings)
    recorded = case / "recorded.csv"
    synthesize(case, Concealment("lateral_dilution", settings, acts_on), recorded, folder / "truth",
               noise_seed=noise_seed)
    return case, recorded
