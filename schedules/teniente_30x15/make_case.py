"""Generate the tables of the `teniente_30x15` case (run from anywhere; writes beside itself).

An El Teniente style production level after the seed's design example (Castro et al. 2009,
"FlowSim: a tool for determining drawpoint spacing"): production drifts 30 m apart (Dc),
drawpoints 15 m apart along them (De), 16 drawpoints in 4 drifts; a 150 m broken column of
uniform 1 % Cu ore up to an ore/waste contact 90 m above the drift, zero-grade waste above,
broken density 2.0 t/m3. Cells are 2.5 x 2.5 x 1.25 m: narrower than the 5 m opening (seed:
cells no larger than the drawpoint width), and flat enough that surface flow can resolve a
37 degree repose angle (one-cell steps are 26.6 degrees).

The schedule looks historical: drifts start 20 days apart as the undercut advances, each
drawpoint ramps up over its first 30 days to about 60 t a shift (three 8-hour shifts a day),
rates differ by drawpoint and shift, about 8 % of shifts draw nothing (loader availability),
and drawpoint 2912H, an interior one, is drawn 60 % faster than its neighbours. Each
drawpoint is scheduled until it has been asked for 150 % of its ore column; the case's
shut-off at 0.6 % Cu closes drawpoints before that.

Usage: python make_case.py [--seed N] [--out DIR]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
DC, DE = 30.0, 15.0             # drift spacing, drawpoint spacing along the drift (m)
N_DRIFTS, N_PER_DRIFT = 4, 4
CELL = (2.5, 2.5, 1.25)          # m
COLUMN_H, CONTACT_H = 150.0, 90.0
ORE_GRADE = 1.0                  # % Cu
DENSITY = 2.0                    # broken, t/m3
RATE_T_PER_SHIFT = 60.0
FAST_DRAWPOINT, FAST_FACTOR = "2912H", 1.6
SHIFTS_PER_DAY = 3


def drawpoints() -> pd.DataFrame:
    rows = []
    for a in range(N_DRIFTS):
        for b in range(N_PER_DRIFT):
            dp_id = f"{27 + 2 * a}{10 + 2 * (b // 2)}{'H' if b % 2 == 0 else 'F'}"
            rows.append({"id": dp_id, "x": DC / 2 + DC * a, "y": DE / 2 + DE * b, "z": 0.0,
                         "width": 5.0, "cluster": str(1 + a // 2 + 2 * (b // 2))})
    return pd.DataFrame(rows)


def block_model() -> pd.DataFrame:
    dx, dy, dz = CELL
    xs = dx / 2 + dx * np.arange(int(DC * N_DRIFTS / dx))
    ys = dy / 2 + dy * np.arange(int(DE * N_PER_DRIFT / dy))
    zs = dz / 2 + dz * np.arange(int(COLUMN_H / dz))
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
    ore = Z.ravel() < CONTACT_H
    return pd.DataFrame({"x": X.ravel(), "y": Y.ravel(), "z": Z.ravel(),
                         "grade": np.where(ore, ORE_GRADE, 0.0),
                         "material": np.where(ore, "ore", "waste")})


def schedule(dps: pd.DataFrame, rng: np.random.Generator) -> pd.DataFrame:
    area = DC * DE
    column_t = area * CONTACT_H * DENSITY
    target = 1.5 * column_t
    rows = []
    for _, dp in dps.iterrows():
        drift = int(dp["id"][:2])
        start = (drift - 27) // 2 * 20 * SHIFTS_PER_DAY
        rate = RATE_T_PER_SHIFT * rng.lognormal(0.0, 0.12)
        if dp["id"] == FAST_DRAWPOINT:
            rate *= FAST_FACTOR
        total, shift = 0.0, start
        while target - total > 1.0:
            ramp = min(1.0, 0.3 + 0.7 * (shift - start) / (30 * SHIFTS_PER_DAY))
            t = 0.0 if rng.random() < 0.08 else max(0.0, rate * ramp * (1 + 0.3 * rng.standard_normal()))
            t = round(min(t, target - total), 1)
            rows.append((shift, dp["id"], t))
            total += t
            shift += 1
    df = pd.DataFrame(rows, columns=["shift", "drawpoint", "tonnes"]).sort_values(
        ["shift", "drawpoint"], kind="stable")
    start_date = pd.Timestamp("2019-01-07 07:00")
    df["date"] = (start_date + pd.to_timedelta(df["shift"] * (24 // SHIFTS_PER_DAY), unit="h")).dt.strftime(
        "%Y-%m-%dT%H:%M")
    return df


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=2009)
    ap.add_argument("--out", type=Path, default=HERE, help="folder to write into (default: beside this script)")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    dps = drawpoints()
    dps.to_csv(args.out / "drawpoints.csv", index=False)
    block_model().to_parquet(args.out / "block_model.parquet", index=False, compression="zstd")
    schedule(dps, rng).to_parquet(args.out / "schedule.parquet", index=False, compression="zstd")
    print(f"wrote {args.out}/drawpoints.csv, block_model.parquet, schedule.parquet")


if __name__ == "__main__":
    main()
