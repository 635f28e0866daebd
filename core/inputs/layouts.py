"""Generated production-level layouts: for the validation suite and design sweeps.

`isolated_case` writes one drawpoint in the middle of a wide grid (isolated draw, as in the
large physical model of Castro et al. 2007).

`layout_case` writes a case like FlowSim's design study: a rectangular array of drawpoints
spaced `spacing_x` by `spacing_y` metres, uniform ore of grade 1 up to a contact, zero-grade
waste above, broken density 2 t/m3, 1 m cells by default, and an even schedule (every
drawpoint drawn the same tonnes every shift) until each has been asked for `draw_pct` % of its
ore column. `design` builds its layouts with it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

DENSITY = 2.0
# cubic cells resolve repose angles of 45 degrees and more (one-cell steps), see surface_flow
SURFACE = "[rules.surface_flow]\nrepose_angle = 45.0"


def _case_head(name: str, seed: int | None = None, ext: str = "csv") -> str:
    """The start of a generated case.toml: name, seed, waste as dilution, the tables (block
    model and schedule as `ext`: csv or parquet), density."""
    seed_line = "" if seed is None else f"seed = {seed}\n"
    return (f'name = "{name}"\n{seed_line}dilution_materials = ["waste"]\n[tables]\n'
            f'block_model = "block_model.{ext}"\ndrawpoints = "drawpoints.csv"\nschedule = "schedule.{ext}"\n'
            f"[grid]\ndefault_density = {DENSITY}\n")


def _write(df: pd.DataFrame, path: Path) -> None:
    if path.suffix == ".parquet":
        df.to_parquet(path, index=False)
    else:
        df.to_csv(path, index=False)


def layout_case(folder: Path, *, nx_dp: int = 4, ny_dp: int = 3, spacing_x: float = 6, spacing_y: float = 6,
                contact_m: float = 20, column_m: float = 30, width: float = 2.0, tonnes_per_shift: float = 12.0,
                draw_pct: float = 150.0, rules: str = "", seed: int = 11,
                cell: tuple[float, float, float] = (1.0, 1.0, 1.0), entry_window: int = 3, ext: str = "csv",
                header: str = "") -> Path:
    """`nx_dp` x `ny_dp` drawpoints `width` m wide, `spacing_x` by `spacing_y` m apart, on cells
    of `cell` (m); ore up to `contact_m`, waste to `column_m`; every drawpoint drawn
    `tonnes_per_shift` every shift from the first (concurrent draw) until asked for `draw_pct`
    % of its ore column. Surface flow at 45 degrees unless `rules` sets it; no shut-off.
    `entry_window`: shifts of the dilution-entry window; `ext`: csv or parquet for the block
    model and schedule; `header`: a comment line for case.toml."""
    folder.mkdir(parents=True, exist_ok=True)
    dx, dy, dz = cell
    nx, ny, nz = round(nx_dp * spacing_x / dx), round(ny_dp * spacing_y / dy), round(column_m / dz)
    X, Y, Z = np.meshgrid(dx / 2 + dx * np.arange(nx), dy / 2 + dy * np.arange(ny), dz / 2 + dz * np.arange(nz),
                          indexing="ij")
    ore = Z.ravel() < contact_m
    _write(pd.DataFrame({"x": X.ravel(), "y": Y.ravel(), "z": Z.ravel(), "grade": np.where(ore, 1.0, 0.0),
                         "material": np.where(ore, "ore", "waste")}), folder / f"block_model.{ext}")
    rows = []
    for a in range(nx_dp):
        for b in range(ny_dp):
            rows.append({"id": f"D{a}{b}", "x": spacing_x * (a + 0.5), "y": spacing_y * (b + 0.5), "z": 0.0,
                         "width": width, "cluster": str(a)})
    dps = pd.DataFrame(rows)
    dps.to_csv(folder / "drawpoints.csv", index=False)
    column_t = spacing_x * spacing_y * contact_m * DENSITY
    shifts = int(np.ceil(draw_pct / 100 * column_t / tonnes_per_shift))
    _write(pd.DataFrame({"shift": np.repeat(np.arange(shifts), len(dps)), "drawpoint": np.tile(dps["id"], shifts),
                         "tonnes": float(tonnes_per_shift)}), folder / f"schedule.{ext}")
    (folder / "case.toml").write_text(header + _case_head(folder.name, seed, ext) + f"""[dilution_entry]
threshold_pct = 10.0
window_shifts = {entry_window}
{"" if "rules.surface_flow" in rules else SURFACE}
{rules}
""")
    return folder


def isolated_case(folder: Path, *, size: int = 41, nz: int = 40, width: float = 3.0, shifts: int = 70,
                  tonnes_per_shift: float = 8.0, n: float = 2.0, rules: str = "") -> Path:
    """One drawpoint `width` m wide at the centre of a `size` x `size` x `nz` grid of 1 m cells,
    ore up to the top level, which is waste (a dilution material must exist), 2 t/m3."""
    folder.mkdir(parents=True, exist_ok=True)
    X, Y, Z = np.meshgrid(0.5 + np.arange(size), 0.5 + np.arange(size), 0.5 + np.arange(nz), indexing="ij")
    ore = Z.ravel() < nz - 1
    pd.DataFrame({"x": X.ravel(), "y": Y.ravel(), "z": Z.ravel(), "grade": np.where(ore, 1.0, 0.0),
                  "material": np.where(ore, "ore", "waste")}).to_csv(folder / "block_model.csv", index=False)
    pd.DataFrame({"id": ["DP1"], "x": [size / 2], "y": [size / 2], "z": [0.0], "width": [width]}) \
        .to_csv(folder / "drawpoints.csv", index=False)
    pd.DataFrame({"shift": range(shifts), "drawpoint": "DP1", "tonnes": tonnes_per_shift}) \
        .to_csv(folder / "schedule.csv", index=False)
    (folder / "case.toml").write_text(_case_head(folder.name) + f"""[flow]
n = {n}
{rules}
""")
    return folder


def ped(result) -> pd.Series:
    """PED (% of ore column) per drawpoint, in footprint order; NaN where dilution never entered."""
    ev = result.events
    ids = result.context.footprint.ids
    return ev[ev["kind"] == "dilution_entry"].set_index("drawpoint")["value"].reindex(ids)


def caving_case(folder: Path, *, nx_dp: int = 4, ny_dp: int = 4, spacing: int = 6, contact_m: int = 18,
                column_m: int = 28, width: float = 2.0, mean_tonnes: float = 12.0, draw_pct: float = 140.0,
                seed: int = 7, rules: str = "") -> Path:
    """A small caving sector for proving the diagnosis: `nx_dp` x `ny_dp` drawpoints `spacing`
    m apart, 1 m cells, 2 t/m3; ore whose grade varies smoothly (0.7-1.3, a low-order field
    drawn from `seed`) up to a contact at `contact_m` +/- 2 m, waste of grade 0.1 above (the
    dilution marker); a mine-like schedule: rates differ by drawpoint (lognormal, 20 %) and
    shift to shift (25 %), 5 % of shifts draw nothing, one drawpoint in four stands for a
    while, each drawn to `draw_pct` % (+/- 10) of its ore column. Arching (threshold 4) and
    surface flow (45 degrees, one-cell steps) are on; no other rule."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    nx, ny, nz = nx_dp * spacing, ny_dp * spacing, column_m
    X, Y, Z = np.meshgrid(0.5 + np.arange(nx), 0.5 + np.arange(ny), 0.5 + np.arange(nz), indexing="ij")
    a = rng.uniform(0, 2 * np.pi, 4)
    field_ = (np.sin(2 * np.pi * X / nx + a[0]) * np.cos(2 * np.pi * Y / ny + a[1])
              + 0.5 * np.sin(np.pi * (X + Y) / (nx + ny) * 3 + a[2]))
    grade = 1.0 + 0.2 * field_ / 1.5
    contact = contact_m + 2.0 * np.sin(2 * np.pi * X / nx + a[3]) * np.cos(np.pi * Y / ny)
    ore = (Z < contact).ravel()
    pd.DataFrame({"x": X.ravel(), "y": Y.ravel(), "z": Z.ravel(),
                  "grade": np.where(ore, np.round(grade.ravel(), 3), 0.1),
                  "material": np.where(ore, "ore", "waste")}).to_csv(folder / "block_model.csv", index=False)
    dps = pd.DataFrame([{"id": f"P{a_}{b}", "x": spacing * (a_ + 0.5), "y": spacing * (b + 0.5), "z": 0.0,
                         "width": width, "cluster": f"row{b}"} for a_ in range(nx_dp) for b in range(ny_dp)])
    dps.to_csv(folder / "drawpoints.csv", index=False)
    column_t = spacing * spacing * contact_m * DENSITY
    rows = []
    for d in dps["id"]:
        rate = mean_tonnes * rng.lognormal(0.0, 0.2)
        target = column_t * rng.uniform(draw_pct - 10, draw_pct + 10) / 100
        stand_from = int(rng.integers(20, 120)) if rng.random() < 0.25 else -1
        stand_to = stand_from + int(rng.integers(10, 30))
        total, shift = 0.0, 0
        while target - total > 0.5:
            t = 0.0 if (stand_from <= shift < stand_to or rng.random() < 0.05) else \
                max(0.0, rate * (1 + 0.25 * rng.standard_normal()))
            t = round(min(t, target - total), 1)
            rows.append((shift, d, t))
            total += t
            shift += 1
    sched = pd.DataFrame(rows, columns=["shift", "drawpoint", "tonnes"]).sort_values(["shift", "drawpoint"],
                                                                                   kind="stable")
    sched.to_csv(folder / "schedule.csv", index=False)
    (folder / "case.toml").write_text(_case_head(folder.name, seed) + f"""[dilution_entry]
threshold_pct = 10.0
window_shifts = 3
[rules.arching]
threshold = 4
{SURFACE}
{rules}
""")
    return folder
