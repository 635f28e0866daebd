"""`caveflow run` outputs exactly as in the contract: draw and events Parquet, MCAP with JSON
schemas readable by the standard reader, run.json; the same seed gives the same bytes."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader

from conftest import run_cli, write_case

DRAW_COLUMNS = ["shift", "drawpoint", "tonnes", "grade", "dilution_pct", "cum_tonnes", "pct_column", "status"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("out")
    case = write_case(tmp / "case", shifts=120, tonnes=[4.0, 6.5],
                      extra="[dilution_entry]\nthreshold_pct = 30\n[shut_off]\ndilution_limit_pct = 60\n")
    res = run_cli("run", str(case), "--out", str(tmp / "o"))
    assert res.returncode == 0, res.stderr
    return case, tmp / "o", res


def test_files_and_columns(run_dir):
    _, out, res = run_dir
    assert {p.name for p in out.iterdir()} == {"draw.parquet", "events.parquet", "events.mcap", "run.json",
                                               "mixing.parquet", "recovery.parquet", "recovery_curve.parquet",
                                               "drawpoints.parquet", "mixing.png", "recovery.png", "report.html",
                                               "summary.parquet"}
    for chart in ("mixing.png", "recovery.png"):
        assert (out / chart).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    dps = pd.read_parquet(out / "drawpoints.parquet")
    assert list(dps.columns) == ["id", "cluster", "x", "y", "z", "width"] and len(dps) == 2
    mix = pd.read_parquet(out / "mixing.parquet")
    assert list(mix.columns) == ["extracted_height_m", "slice", "slice_bottom_m", "slice_top_m", "mass_t",
                                 "fraction"]
    assert "recovery" in json.loads((out / "run.json").read_text())
    assert "recovery:" in res.stdout
    draw = pd.read_parquet(out / "draw.parquet")
    assert list(draw.columns[:8]) == DRAW_COLUMNS
    assert set(draw["status"]) <= {"open", "diluting", "shut", "hung_up"}
    ev = pd.read_parquet(out / "events.parquet")
    assert list(ev.columns) == ["shift", "drawpoint", "kind", "value", "detail"]
    assert "PED" in res.stdout and "shut" in res.stdout  # the summary


def test_pct_column_and_dilution_entry_follow_the_contract(run_dir):
    case, out, _ = run_dir
    draw = pd.read_parquet(out / "draw.parquet")
    ev = pd.read_parquet(out / "events.parquet")
    col_t = 12 * 8 / 2 * 14 * 0.5 * 2.0  # 2 drawpoints, each owning half of 12 x 8 columns of 14 ore cells (t)
    last = draw.groupby("drawpoint").tail(1)
    assert last["pct_column"].to_numpy() == pytest.approx(100 * last["cum_tonnes"].to_numpy() / col_t)
    entries = ev[ev["kind"] == "dilution_entry"]
    assert len(entries) >= 1
    for e in entries.itertuples():
        d = draw[(draw["drawpoint"] == e.drawpoint) & (draw["tonnes"] > 0)]
        first = d[d["dilution_pct"] >= 30].iloc[0]  # window_shifts = 1: the contract's definition
        assert e.shift == first["shift"] and e.value == pytest.approx(first["pct_column"])


def test_mcap_is_readable_by_standard_tools(run_dir):
    _, out, _ = run_dir
    draw = pd.read_parquet(out / "draw.parquet")
    ev = pd.read_parquet(out / "events.parquet")
    with open(out / "events.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        schemas = {s.name: s for s in summary.schemas.values()}
        counts = {}
        records = []
        for _schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/draw":
                batch = json.loads(message.data)
                assert all(r["shift"] == batch["shift"] for r in batch["records"])
                records += batch["records"]
    assert "/draw" in topics and {f"/events/{k}" for k in ev["kind"].unique()} <= topics
    assert schemas["caveflow.DrawRecord"].encoding == "jsonschema"
    props = json.loads(schemas["caveflow.DrawRecord"].data)["properties"]
    assert set(DRAW_COLUMNS) <= set(props)
    assert counts["/draw"] == draw["shift"].nunique()  # one message per shift
    assert len(records) == len(draw)
    assert sum(v for k, v in counts.items() if k.startswith("/events/")) == len(ev)
    assert set(DRAW_COLUMNS) <= set(records[0])
    got = pd.DataFrame(records)
    # the same records, value for value: numbers are written so that they read back exactly
    want = draw[list(got.columns)].sort_values("shift", kind="stable").reset_index(drop=True)
    pd.testing.assert_frame_equal(got.astype(want.dtypes.to_dict()), want, check_exact=True)
    assert got["grade"].isna().sum() == draw["grade"].isna().sum()  # NaN is written as null
    shift_props = json.loads(schemas["caveflow.DrawShift"].data)["properties"]
    assert shift_props["records"]["items"]["title"] == "DrawRecord"


def test_run_json_records_config_seed_versions_plugins(run_dir):
    _, out, _ = run_dir
    rec = json.loads((out / "run.json").read_text())
    assert rec["seed"] == 7 and rec["config"]["flow"]["n"] == 2.0
    assert {"numba", "pyarrow", "mcap", "caveflow"} <= set(rec["versions"])
    assert [r["name"] for r in rec["rules"]] == ["arching", "surface_flow"]
    assert rec["wall_time_s"] > 0


def test_same_seed_same_parquet_bytes_and_seed_flag(run_dir, tmp_path):
    case, out, _ = run_dir
    again = tmp_path / "again"
    assert run_cli("run", str(case), "--out", str(again), "--quiet").returncode == 0
    for f in ("draw.parquet", "events.parquet"):
        assert (out / f).read_bytes() == (again / f).read_bytes(), f
    other = tmp_path / "other"
    assert run_cli("run", str(case), "--out", str(other), "--quiet", "--seed", "99").returncode == 0
    assert (out / "draw.parquet").read_bytes() != (other / "draw.parquet").read_bytes()


def test_schedule_dates_become_mcap_log_times(tmp_path):
    case = write_case(tmp_path / "dated", shifts=6)
    s = pd.read_csv(case / "schedule.csv")
    s["date"] = (pd.Timestamp("2021-03-01 07:00") + pd.to_timedelta(s["shift"] * 8, unit="h")).astype(str)
    s.to_csv(case / "schedule.csv", index=False)
    assert run_cli("run", str(case), "--out", str(tmp_path / "o"), "--quiet").returncode == 0
    with open(tmp_path / "o" / "events.mcap", "rb") as fh:
        times = [m.log_time for _, c, m in make_reader(fh).iter_messages() if c.topic == "/draw"]
    assert times[0] == pd.Timestamp("2021-03-01 07:00").value
    assert np.diff(sorted(set(times)))[0] == 8 * 3600 * 10**9


def test_summary_prints_drawpoints_that_never_dilute_or_shut(tmp_path):
    case = write_case(tmp_path / "short", shifts=3)
    res = run_cli("run", str(case), "--out", str(tmp_path / "o"))
    assert res.returncode == 0, res.stderr
    line = next(row for row in res.stdout.splitlines() if row.strip().startswith("DP1"))
    assert line.split()[5:8] == ["-", "-", "-"]  # no PED, no PED shift, no shut-off (after the HOD)
    assert "shut off: 0 of 2 drawpoints" in res.stdout


def test_mcap_draw_messages_escape_ids_write_null_and_batch_whole_shifts(monkeypatch):
    from caveflow.core.reporting import outputs

    draw = pd.DataFrame({"shift": [0, 0, 1, 2, 2, 2], "drawpoint": ['a"b', "c\\d", "é", "x", "y", "z"],
                         "tonnes": [1.5, 0.1 + 0.2, 3.0, float("nan"), float("inf"), 1e-300],
                         "grade": [0.6, None, 1.0, 2.0, 3.0, 4.0], "dilution_pct": 0.0, "cum_tonnes": 1.0,
                         "pct_column": 2.0, "status": ["open", "shut", None, "open", "open", "open"],
                         "scheduled_tonnes": 1.0, "hod_m": 0.5})
    for batch in (outputs.ROWS_PER_BATCH, 2):  # whole shifts per batch, however small the batch
        monkeypatch.setattr(outputs, "ROWS_PER_BATCH", batch)
        msgs = outputs._draw_messages(draw)
        assert [s for s, _ in msgs] == [0, 1, 2]
        recs = [r for _, m in msgs for r in json.loads(m)["records"]]
        assert [r["drawpoint"] for r in recs] == list(draw["drawpoint"])
        assert recs[1]["tonnes"] == 0.1 + 0.2 and recs[5]["tonnes"] == 1e-300  # exact
        assert recs[3]["tonnes"] is None and recs[4]["tonnes"] is None  # NaN, inf: null
        assert recs[1]["grade"] is None and recs[2]["status"] is None
    odd = draw.assign(drawpoint=["a\tb", "c", "d", "x", "y", "z"])  # a control character: pandas' writer
    assert [r["drawpoint"] for _, m in outputs._draw_messages(odd) for r in json.loads(m)["records"]][0] == "a\tb"


def test_a_killed_runs_work_folder_is_removed_by_the_next_run_and_a_live_ones_kept(tmp_path):
    import os

    from caveflow.core.reporting.outputs import remove_stray_work

    out = tmp_path / "o"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stray = tmp_path / f".o.{dead.pid}.abcd1234"
    live = tmp_path / f".o.{os.getpid()}.efgh5678"
    other = tmp_path / ".other.123.x"
    for f in (stray, live, other):
        f.mkdir()
    assert remove_stray_work(out) == [stray]
    assert live.exists() and other.exists() and not stray.exists()


def test_outputs_that_cannot_be_written_are_a_clear_error_and_the_earlier_ones_stay(tmp_path, monkeypatch, capsys):
    import tempfile as tf

    from caveflow.core.cli import main

    case = write_case(tmp_path / "c", shifts=5)
    out = tmp_path / "o"
    assert main(["run", str(case), "--out", str(out), "--quiet"]) == 0
    before = (out / "draw.parquet").read_bytes()

    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(tf, "mkdtemp", full)
    assert main(["run", str(case), "--out", str(out), "--quiet", "--seed", "9"]) == 2
    assert "cannot write the outputs here: No space left on device" in capsys.readouterr().err
    assert (out / "draw.parquet").read_bytes() == before


def test_footprint_maps_name_every_drawpoint_or_on_a_large_footprint_those_that_stand_out():
    from caveflow.core.reporting.report import MAX_LABELS, labelled

    small = np.arange(10.0)
    assert labelled(small, sequential=True).all()
    rng = np.random.default_rng(3)
    v = rng.normal(size=MAX_LABELS + 300)
    v[7] = np.nan
    diverging = labelled(v, sequential=False, extremes=12)
    assert diverging.sum() == 12 and not diverging[7]
    assert np.abs(v[diverging]).min() >= np.nanmax(np.abs(v[~diverging]))
    seq = labelled(v, sequential=True, extremes=12)
    shown = v[seq]
    assert seq.sum() == 12 and (shown <= np.nanpercentile(v, 2)).sum() == 6 and (shown >= np.nanpercentile(v, 98)).sum() == 6


def test_the_hod_charts_row_quantiles_are_pandas_ones():
    from caveflow.core.reporting.run_report import _row_quantiles

    rng = np.random.default_rng(5)
    wide = pd.DataFrame(np.cumsum(rng.random((200, 70)), axis=0))
    wide.iloc[:20, :30] = np.nan  # drawpoints not yet drawing
    wide.iloc[:2, :] = np.nan     # no drawpoint yet
    expected = wide.quantile([0.1, 0.5, 0.9], axis=1).T
    got = _row_quantiles(wide.to_numpy(float), (0.1, 0.5, 0.9))
    for row, q in enumerate((0.1, 0.5, 0.9)):
        assert np.allclose(got[row], expected[q].to_numpy(), equal_nan=True)
