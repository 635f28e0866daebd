"""Generate the `salvador_55` case and its recordings (run from anywhere; writes beside itself).

A 55-drawpoint sector in the style of El Salvador's Inca panel caves, where the dilution the
mine watched for was the limonite of the leached cap (drawpoints report % limonite seen):

* 5 production drifts 30 m apart, 11 drawpoints 17 m apart along each, 5 m openings; cells
  2.5 x 2.5 x 2 m; broken density 2.1 t/m3;
* a 100 m broken column: primary ore from the drift up to a contact at 62-74 m (it dips
  gently to the east), its grade varying by position (0.55-1.05 % Cu, smooth), under a
  limonite cap (0.15 % Cu, the dilution marker) up to the top;
* on the west side a sub-vertical contact with a sector mined before: a 12.5 m strip of
  caved waste (0.05 % Cu, also dilution) from the drift to the top, against the ore;
* a historical-looking schedule: drifts open 25 days apart from west to east, each drawpoint
  ramps up over its first 30 days, rates differ by drawpoint (lognormal, 25 %), shift to
  shift (30 %), about 8 % of shifts draw nothing, and seven drawpoints stand for 20-60 days
  (repairs, hang-ups) at some point; each is drawn to 115-150 % of its column.

`recorded.csv` is what a sampling campaign would have reported from the mine, made from a
caveflow run of this case (its parameters as in case.toml, seed `TRUTH_SEED`, which no
ensemble uses):

* sampled shifts are sparse: a drawpoint is sampled on about a third of the shifts it draws,
  in runs (the sampler visits a drift for some days, then another), and never when it drew
  under 10 t;
* grade: the run's shift grade times lognormal assay and sampling noise (12 %), to 0.01 % Cu;
* dilution: the run's dilution % read by eye, as mines do: plus normal noise of 4 points,
  rounded to 5 %, kept within 0-100.

The noise-free values and the sampling are written to `truth/` (not read by caveflow), so the
recordings' noise floor is known. Regenerate after a change to the walk's random streams.

Usage: python make_case.py [--seed N] [--out DIR] [--no-recorded]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
DC, DE = 30.0, 17.0              # drift spacing, drawpoint spacing along the drift (m)
N_DRIFTS, N_PER_DRIFT = 5, 11
CELL = (2.5, 2.5, 2.0)           # m
COLUMN_H = 100.0                 # m of broken column above the drift
CONTACT_WEST_H, CONTACT_EAST_H = 74.0, 62.0   # ore/limonite contact height (m), west and east edge
MINED_STRIP = 12.5               # m of the mined sector's caved waste on the west side
DENSITY = 2.1                    # broken, t/m3
RATE_T_PER_SHIFT = 75.0
SHIFTS_PER_DAY = 3
TRUTH_SEED = 55_001
GRADE_NOISE, DILUTION_NOISE, SAMPLED = 0.12, 4.0, 1 / 3


def drawpoints() -> pd.DataFrame:
    rows = []
    for a in range(N_DRIFTS):
        for b in range(N_PER_DRIFT):
            rows.append({"id": f"D{a + 1}-{b + 1:02d}", "x": MINED_STRIP + DC / 2 + DC * a, "y": DE / 2 + DE * b,
                         "z": 0.0, "width": 5.0, "cluster": f"drift {a + 1}"})
    return pd.DataFrame(rows)


def block_model() -> pd.DataFrame:
    dx, dy, dz = CELL
    width = MINED_STRIP + DC * N_DRIFTS
    xs = dx / 2 + dx * np.arange(int(round(width / dx)))
    ys = dy / 2 + dy * np.arange(int(round(DE * N_PER_DRIFT / dy)))
    zs = dz / 2 + dz * np.arange(int(round(COLUMN_H / dz)))
    X, Y, Z = (a.ravel() for a in np.meshgrid(xs, ys, zs, indexing="ij"))
    f = (X - MINED_STRIP) / (width - MINED_STRIP)
    contact = CONTACT_WEST_H + (CONTACT_EAST_H - CONTACT_WEST_H) * np.clip(f, 0, 1)
    ore_grade = 0.8 + 0.2 * np.sin(X / 23.0) * np.cos(Y / 31.0) + 0.05 * np.sin(Z / 9.0)
    material = np.where(X < MINED_STRIP, "waste", np.where(Z < contact, "ore", "limonite"))
    grade = np.select([material == "ore", material == "limonite"], [ore_grade, 0.15], 0.05)
    return pd.DataFrame({"x": X, "y": Y, "z": Z, "grade": np.round(grade, 3), "material": material})


def schedule(dps: pd.DataFrame, rng: np.random.Generator) -> pd.DataFrame:
    column_t = DC * DE * COLUMN_H * DENSITY
    standing = set(rng.choice(len(dps), 7, replace=False))
    rows = []
    for d, dp in dps.iterrows():
        drift = int(dp["id"][1]) - 1
        start = drift * 25 * SHIFTS_PER_DAY + int(rng.integers(0, 6 * SHIFTS_PER_DAY))
        rate = RATE_T_PER_SHIFT * rng.lognormal(0.0, 0.25)
        target = column_t * rng.uniform(1.15, 1.5)
        stop_from = stop_to = -1
        if d in standing:
            stop_from = start + int(rng.integers(60, 600))
            stop_to = stop_from + int(rng.integers(20, 60)) * SHIFTS_PER_DAY
        total, shift = 0.0, start
        while target - total > 1.0:
            ramp = min(1.0, 0.3 + 0.7 * (shift - start) / (30 * SHIFTS_PER_DAY))
            if stop_from <= shift < stop_to or rng.random() < 0.08:
                t = 0.0
            else:
                t = max(0.0, rate * ramp * (1 + 0.3 * rng.standard_normal()))
            t = round(min(t, target - total), 1)
            rows.append((shift, dp["id"], t))
            total += t
            shift += 1
    df = pd.DataFrame(rows, columns=["shift", "drawpoint", "tonnes"]).sort_values(["shift", "drawpoint"],
                                                                                 kind="stable")
    start_date = pd.Timestamp("1994-03-01 07:00")
    df["date"] = (start_date + pd.to_timedelta(df["shift"] * (24 // SHIFTS_PER_DAY), unit="h")).dt.strftime(
        "%Y-%m-%dT%H:%M")
    return df.reset_index(drop=True)


def sample(draw: pd.DataFrame, rng: np.random.Generator) -> pd.DataFrame:
    """Sparse, noisy recordings of a run's per-shift draw table (see the module docstring)."""
    draw = draw[draw["tonnes"] >= 10.0].copy()
    # visits in runs: each drawpoint's shifts in blocks of 5 days, a block sampled with
    # probability SAMPLED (the sampler is on that drift), and within it 3 shifts in 4
    block = (draw["shift"] // (5 * SHIFTS_PER_DAY)).to_numpy()
    keys = pd.factorize(pd.Series(list(zip(draw["drawpoint"], block, strict=True))))[0]
    on = rng.random(keys.max() + 1) < SAMPLED / 0.75
    taken = on[keys] & (rng.random(len(draw)) < 0.75)
    rec = draw[taken].copy()
    grade = rec["grade"].to_numpy() * rng.lognormal(0.0, GRADE_NOISE, len(rec))
    dil = np.clip(np.round((rec["dilution_pct"].to_numpy() + rng.normal(0.0, DILUTION_NOISE, len(rec))) / 5) * 5,
                  0, 100)
    return pd.DataFrame({"shift": rec["shift"].to_numpy(), "drawpoint": rec["drawpoint"].to_numpy(),
                         "grade": np.round(grade, 2), "dilution_pct": dil,
                         "tonnes": rec["tonnes"].round(1).to_numpy()})


def recordings(folder: Path, rng: np.random.Generator) -> None:
    from caveflow.core.engine.simulate import simulate
    from caveflow.core.inputs.case import load_case

    result = simulate(load_case(folder, ['tables.recorded=""']), seed=TRUTH_SEED)
    draw = result.draw[["shift", "drawpoint", "tonnes", "grade", "dilution_pct", "pct_column"]]
    rec = sample(draw, rng)
    rec.to_csv(folder / "recorded.csv", index=False)
    truth = folder / "truth"
    truth.mkdir(exist_ok=True)
    draw.to_parquet(truth / "noise_free_draw.parquet", index=False)
    (truth / "README.json").write_text(json.dumps({
        "made_by": "make_case.py", "seed": TRUTH_SEED, "parameters": "as in case.toml",
        "grade_noise_lognormal_sigma": GRADE_NOISE, "dilution_noise_points": DILUTION_NOISE,
        "dilution_rounding_pct": 5, "sampled_fraction_of_shifts": SAMPLED, "rows": len(rec)}, indent=2))
    print(f"wrote {folder}/recorded.csv ({len(rec)} rows) and truth/")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1994)
    ap.add_argument("--out", type=Path, default=HERE, help="folder to write into (default: beside this script)")
    ap.add_argument("--no-recorded", action="store_true", help="write the case tables only")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    dps = drawpoints()
    dps.to_csv(args.out / "drawpoints.csv", index=False)
    block_model().to_parquet(args.out / "block_model.parquet", index=False, compression="zstd")
    schedule(dps, rng).to_parquet(args.out / "schedule.parquet", index=False, compression="zstd")
    if args.out != HERE:
        (args.out / "case.toml").write_text((HERE / "case.toml").read_text())
    print(f"wrote {args.out}/drawpoints.csv, block_model.parquet, schedule.parquet")
    if not args.no_recorded:
        recordings(args.out, rng)


if __name__ == "__main__":
    main()
