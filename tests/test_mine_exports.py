"""Real mine data in: dates in other layouts and time zones, feet and lb/ft3, block models
without their air: each read right or refused with a clear error, never silently wrong."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from caveflow.core.errors import CaseError
from caveflow.core.inputs.case import load_case
from conftest import run_cli, write_case

FT = 0.3048          # m
LB_FT3 = 0.016018463  # t/m3 per lb/ft3
SHORT_TON = 0.90718474  # t


def _dated(case, dates: list[str], extra_toml: str = ""):
    sched = pd.read_csv(case / "schedule.csv")
    shifts = sorted(sched["shift"].unique())
    sched["date"] = sched["shift"].map(dict(zip(shifts, dates, strict=False)))
    sched.to_csv(case / "schedule.csv", index=False)
    if extra_toml:
        text = (case / "case.toml").read_text()
        (case / "case.toml").write_text(extra_toml + "\n" + text)
    return case


def test_day_first_dates_are_refused_unless_the_layout_is_named(tmp_path):
    days = [f"{d:02d}/02/2024" for d in range(1, 13)]
    case = _dated(write_case(tmp_path / "c", shifts=12), days)
    with pytest.raises(CaseError) as err:
        load_case(case)
    msg = str(err.value)
    assert "row 1" in msg and "'date'" in msg and "'01/02/2024' is not a date" in msg
    assert "tables.date_format" in msg and "does not guess" in msg
    text = (case / "case.toml").read_text().replace("[tables]", '[tables]\ndate_format = "%d/%m/%Y"')
    (case / "case.toml").write_text(text)
    got = load_case(case).schedule.groupby("shift")["date"].first()
    assert list(got.dt.day) == list(range(1, 13)) and set(got.dt.month) == {2}


def test_dates_with_an_offset_are_converted_to_the_cases_time_zone_and_stated(tmp_path):
    dates = [f"2024-01-{d:02d}T08:00:00-03:00" for d in range(1, 13)]
    case = _dated(write_case(tmp_path / "c", shifts=12), dates, 'timezone = "America/Santiago"')
    got = load_case(case).schedule["date"]
    assert str(got.dt.tz) == "America/Santiago" and got.iloc[0].hour == 8   # 08:00 -03:00 is 08:00 there in summer
    res = run_cli("run", str(case), "--out", str(tmp_path / "o"), "--quiet")
    assert res.returncode == 0, res.stderr
    assert "Warning" not in res.stderr
    run = json.loads((tmp_path / "o" / "run.json").read_text())
    assert run["timezone"] == "America/Santiago"
    draw = pd.read_parquet(tmp_path / "o" / "draw.parquet")
    assert str(draw["date"].dt.tz) == "America/Santiago"
    # with no time zone named, the instants are kept, in UTC
    case2 = _dated(write_case(tmp_path / "d", shifts=12), dates)
    assert load_case(case2).schedule["date"].iloc[0] == pd.Timestamp("2024-01-01T11:00:00Z")


def test_a_mix_of_dates_with_and_without_an_offset_is_refused(tmp_path):
    dates = ["2024-01-01T08:00-03:00"] + [f"2024-01-{d:02d}T08:00" for d in range(2, 13)]
    case = _dated(write_case(tmp_path / "c", shifts=12), dates)
    with pytest.raises(CaseError, match="no time zone offset"):
        load_case(case)


def _imperial(metric, folder):
    """The metric case `metric` written in feet, lb/ft3 and short tons."""
    folder.mkdir()
    bm = pd.read_csv(metric / "block_model.csv")
    bm[["x", "y", "z"]] = bm[["x", "y", "z"]] / FT
    bm.to_csv(folder / "block_model.csv", index=False)
    dps = pd.read_csv(metric / "drawpoints.csv")
    dps[["x", "y", "z", "width"]] = dps[["x", "y", "z", "width"]] / FT
    dps.to_csv(folder / "drawpoints.csv", index=False)
    sched = pd.read_csv(metric / "schedule.csv")
    sched["tonnes"] = sched["tonnes"] / SHORT_TON
    sched.to_csv(folder / "schedule.csv", index=False)
    text = (metric / "case.toml").read_text().replace("default_density = 2.0", f"default_density = {2.0 / LB_FT3}")
    text = text.replace("[tables]", '[units]\nlength = "ft"\ndensity = "lb/ft3"\nmass = "short ton"\n[tables]')
    (folder / "case.toml").write_text(text)
    return folder


def test_a_case_in_feet_lb_ft3_and_short_tons_replays_as_its_metric_twin(tmp_path):
    metric = write_case(tmp_path / "m", shifts=40)
    imperial = _imperial(metric, tmp_path / "i")
    a, b = load_case(metric), load_case(imperial)
    np.testing.assert_allclose(a.geometry.cell_size, b.geometry.cell_size, rtol=1e-9)
    np.testing.assert_allclose(a.block_model.mass, b.block_model.mass, rtol=1e-6)
    np.testing.assert_allclose(a.schedule["tonnes"], b.schedule["tonnes"], rtol=1e-9)
    for name, case in (("m", metric), ("i", imperial)):
        res = run_cli("run", str(case), "--out", str(tmp_path / f"o{name}"), "--quiet")
        assert res.returncode == 0, res.stderr
    dm = pd.read_parquet(tmp_path / "om" / "draw.parquet")
    di = pd.read_parquet(tmp_path / "oi" / "draw.parquet")
    np.testing.assert_allclose(dm["tonnes"], di["tonnes"], rtol=1e-6)
    np.testing.assert_allclose(dm["grade"].fillna(-1), di["grade"].fillna(-1), rtol=1e-6)
    meta = __import__("pyarrow.parquet", fromlist=["x"]).read_schema(tmp_path / "oi" / "draw.parquet")
    assert meta.field("tonnes").metadata[b"unit"] == b"t" and b"SI" in meta.metadata[b"caveflow.units"]
    run = json.loads((tmp_path / "oi" / "run.json").read_text())
    assert run["units"]["input"]["length"] == "ft" and run["units"]["outputs"]["mass"] == "t"


def test_a_density_in_the_wrong_unit_is_refused_with_a_hint(tmp_path):
    case = write_case(tmp_path / "c", density=125.0)
    with pytest.raises(CaseError) as err:
        load_case(case)
    assert "grid.default_density = 125 t/m3" in str(err.value) and 'set units.density = "lb/ft3"' in str(err.value)


@pytest.mark.parametrize("bad, message", [("furlongs per fortnight", "not a unit"), ("kg", "not a unit of length"),
                                          ("ton", "ambiguous")])
def test_units_caveflow_cannot_read_are_refused(tmp_path, bad, message):
    case = write_case(tmp_path / "c")
    key = "mass" if bad == "ton" else "length"
    text = (case / "case.toml").read_text().replace("[tables]", f'[units]\n{key} = "{bad}"\n[tables]')
    (case / "case.toml").write_text(text)
    with pytest.raises(CaseError, match=message):
        load_case(case)


def test_a_block_model_without_its_air_reads_with_fill_missing(tmp_path):
    """The usual export leaves out the air above the topography: refused with a pointer to
    grid.fill_missing, and with it the same case as the full export."""
    full = write_case(tmp_path / "f", surface_k=lambda i, j: 20 + (i % 3), shifts=30)
    cut = write_case(tmp_path / "c", surface_k=lambda i, j: 20 + (i % 3), shifts=30)
    bm = pd.read_csv(cut / "block_model.csv")
    bm[bm["material"] != "air"].to_csv(cut / "block_model.csv", index=False)
    with pytest.raises(CaseError, match='grid.fill_missing = "air"'):
        load_case(cut)
    text = (cut / "case.toml").read_text().replace("[grid]", '[grid]\nfill_missing = "air"')
    (cut / "case.toml").write_text(text)
    a, b = load_case(full), load_case(cut)
    nx, ny, nz = b.geometry.shape   # the export's bounding box ends at the highest rock
    assert b.geometry.origin == a.geometry.origin and nz == 22 and a.block_model.materials == b.block_model.materials
    full_cells = a.block_model.material.reshape(a.geometry.shape)[:, :, :nz]
    assert np.array_equal(full_cells.ravel(), b.block_model.material)


def _with(case, toml: str):
    text = (case / "case.toml").read_text()
    (case / "case.toml").write_text(text + "\n" + toml + "\n")
    return case


def test_a_daily_schedule_replays_as_the_same_tonnes_spread_over_its_shifts(tmp_path):
    """Tonnes a day with `period = "day"` replay exactly as the shift schedule a planner would
    have written by hand: 3 shifts a day, a third each (or the profile's shares)."""
    daily = write_case(tmp_path / "d", shifts=10, tonnes=9.0)          # 10 rows a drawpoint: 10 days
    by_hand = write_case(tmp_path / "h", shifts=30, tonnes=3.0)        # the same as 30 shifts
    _with(daily, '[schedule]\nperiod = "day"')
    a, b = load_case(daily).schedule, load_case(by_hand).schedule
    pd.testing.assert_frame_equal(a[["shift", "drawpoint", "tonnes"]], b[["shift", "drawpoint", "tonnes"]])
    for name, case in (("d", daily), ("h", by_hand)):
        assert run_cli("run", str(case), "--out", str(tmp_path / f"o{name}"), "--quiet").returncode == 0
    assert (tmp_path / "od" / "draw.parquet").read_bytes() == (tmp_path / "oh" / "draw.parquet").read_bytes()
    profiled = _with(write_case(tmp_path / "p", shifts=2, tonnes=10.0),
                     '[schedule]\nperiod = "day"\nprofile = [0.5, 0.3, 0.2]')
    s = load_case(profiled).schedule
    assert list(s.loc[s["drawpoint"] == "DP1", "tonnes"].round(9)) == [5.0, 3.0, 2.0] * 2


def test_a_monthly_schedule_takes_the_calendar_days_and_needs_dates(tmp_path):
    case = _with(write_case(tmp_path / "m", shifts=2, tonnes=870.0), '[schedule]\nperiod = "month"')
    with pytest.raises(CaseError, match="needs a date column"):
        load_case(case)
    _dated(case, ["2024-02-01", "2024-03-01"])
    s = load_case(case).schedule
    dp1 = s[s["drawpoint"] == "DP1"]
    assert len(dp1) == (29 + 31) * 3 and dp1["shift"].max() == (29 + 31) * 3 - 1
    assert dp1["tonnes"].iloc[0] == pytest.approx(870.0 / 87) and dp1["tonnes"].sum() == pytest.approx(1740.0)
    assert dp1["date"].iloc[87] == pd.Timestamp("2024-03-01")


def test_a_run_says_hang_ups_are_hang_ups(tmp_path):
    """A schedule far beyond the column hangs the drawpoints up: the summary says so, and not
    that tonnes were scheduled after a shut-off."""
    case = write_case(tmp_path / "c", shifts=40, tonnes=200.0)
    res = run_cli("run", str(case), "--out", str(tmp_path / "o"))
    assert res.returncode == 0, res.stderr
    assert "hung up: 2 of 2 drawpoints" in res.stdout and "after shut-off" not in res.stdout
    assert "nan" not in res.stdout
    check = run_cli("check", str(case))
    assert "more than its column holds" in check.stderr


def test_a_rotated_model_in_mine_coordinates_replays_as_the_model_itself(tmp_path):
    """A model turned 30 degrees on the mine grid, drawpoints in the same coordinates: with
    grid.origin and grid.rotation_deg it replays as the unturned model; without, the error
    says what to set (it used to report a nonsense spacing)."""
    plain = write_case(tmp_path / "p", shifts=30)
    turned = write_case(tmp_path / "t", shifts=30)
    a = np.radians(30.0)
    x0, y0 = 1000.0, 500.0

    def turn(df):
        x, y = df["x"].to_numpy(), df["y"].to_numpy()
        df["x"], df["y"] = x0 + x * np.cos(a) - y * np.sin(a), y0 + x * np.sin(a) + y * np.cos(a)
        return df

    turn(pd.read_csv(turned / "block_model.csv")).to_csv(turned / "block_model.csv", index=False)
    turn(pd.read_csv(turned / "drawpoints.csv")).to_csv(turned / "drawpoints.csv", index=False)
    with pytest.raises(CaseError, match="grid.origin and grid.rotation_deg"):
        load_case(turned)
    text = (turned / "case.toml").read_text().replace("[grid]", "[grid]\norigin = [1000.0, 500.0]\nrotation_deg = 30.0")
    (turned / "case.toml").write_text(text)
    p, t = load_case(plain), load_case(turned)
    assert p.geometry == t.geometry and np.array_equal(p.block_model.material, t.block_model.material)
    np.testing.assert_allclose(t.drawpoints[["x", "y"]], p.drawpoints[["x", "y"]], atol=1e-6)
    for name, case in (("p", plain), ("t", turned)):
        assert run_cli("run", str(case), "--out", str(tmp_path / f"o{name}"), "--quiet").returncode == 0
    assert (tmp_path / "op" / "draw.parquet").read_bytes() == (tmp_path / "ot" / "draw.parquet").read_bytes()


def test_a_sub_blocked_model_regularises_to_its_parent_grid(tmp_path):
    """A model exported with every other parent cell split into 2 x 2 x 2 sub-blocks (grades
    spread about the parent's, densities varying, sizes in dx, dy, dz columns) replays on the
    parent grid as the parent model: mass-weighted grade, majority material, mean density."""
    parent = write_case(tmp_path / "p", shifts=20)
    sub = write_case(tmp_path / "s", shifts=20)
    bm = pd.read_csv(parent / "block_model.csv")
    bm["density"] = 2.0
    bm.to_csv(parent / "block_model.csv", index=False)
    rng = np.random.default_rng(3)
    rows = []
    for n, r in enumerate(bm.itertuples(index=False)):
        if n % 2:
            rows.append({"x": r.x, "y": r.y, "z": r.z, "grade": r.grade, "material": r.material,
                         "density": 2.0, "dx": 1.0, "dy": 1.0, "dz": 0.5})
            continue
        spread = rng.uniform(-0.2, 0.2, 8) * r.grade
        spread -= spread.mean()          # equal masses below: their mean grade is the parent's
        for m, (ox, oy, oz) in enumerate(np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3)):
            rows.append({"x": r.x + ox * 0.25, "y": r.y + oy * 0.25, "z": r.z + oz * 0.125,
                         "grade": r.grade + spread[m], "material": r.material, "density": 2.0,
                         "dx": 0.5, "dy": 0.5, "dz": 0.25})
    pd.DataFrame(rows).to_csv(sub / "block_model.csv", index=False)
    with pytest.raises(CaseError, match="off the grid"):
        load_case(sub)
    text = (sub / "case.toml").read_text().replace("[grid]", "[grid]\nregularise = true\ncell_size = [1.0, 1.0, 0.5]")
    (sub / "case.toml").write_text(text)
    a, b = load_case(parent), load_case(sub)
    assert a.geometry == b.geometry and a.block_model.materials == b.block_model.materials
    assert np.array_equal(a.block_model.material, b.block_model.material)
    np.testing.assert_allclose(b.block_model.grade, a.block_model.grade, atol=1e-6)
    np.testing.assert_allclose(b.block_model.mass, a.block_model.mass, rtol=1e-6)


def test_regularising_takes_the_majority_material_by_mass():
    import tempfile
    from pathlib import Path

    from caveflow.core.inputs.regularise import regularised
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "bm.csv"
        pd.DataFrame({"x": [0.25, 0.75, 0.25], "y": [0.5, 0.5, 0.5], "z": [0.5, 0.5, 0.5],
                      "grade": [1.0, 0.0, 1.0], "material": ["ore", "waste", "ore"],
                      "density": [2.0, 3.0, 2.0], "dx": [0.5, 0.5, 0.5], "dy": [1.0, 1.0, 1.0],
                      "dz": [1.0, 1.0, 1.0]}).iloc[:2].to_csv(p, index=False)
        out = regularised(p, {}, (1.0, 1.0, 1.0), [0.0, 0.0, 0.0], 1.0, 1.0, 2.0)
    assert len(out) == 1 and out["material"].iloc[0] == "waste"          # 1.5 t of waste against 1.0 t of ore
    assert out["grade"].iloc[0] == pytest.approx(1.0 / 2.5) and out["density"].iloc[0] == pytest.approx(2.5)
