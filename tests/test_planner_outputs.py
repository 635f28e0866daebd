"""What a planner looks for after a run: height of draw, a run report and summary table,
CLI conventions, the Python API, and output tables whose ids join."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from conftest import REPO, run_cli, write_case


@pytest.fixture(scope="module")
def run_out(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("run")
    case = write_case(tmp / "c", shifts=200, tonnes=[3.0, 5.0], extra="[shut_off]\nmax_pct_column = 120\n")
    res = run_cli("run", str(case), "--out", str(tmp / "o"))
    assert res.returncode == 0, res.stderr
    return case, tmp / "o", res


def test_height_of_draw_is_tonnes_over_the_columns_tonnes_per_metre(run_out):
    from caveflow.core.engine.footprint import footprint_of
    from caveflow.core.inputs.case import load_case
    from caveflow.core.model.columns import tonnes_per_metre
    from caveflow.core.model.grid import GridState

    case, out, _ = run_out
    draw = pd.read_parquet(out / "draw.parquet")
    c = load_case(case)
    grid = GridState.from_block_model(c.block_model)
    fp = footprint_of(c, grid, np.array([grid.material_code("waste")]))
    per_m = dict(zip(fp.ids, tonnes_per_metre(grid, fp.influence, fp.level), strict=True))
    np.testing.assert_allclose(draw["hod_m"], draw["cum_tonnes"] / draw["drawpoint"].map(per_m), rtol=1e-12)
    assert (draw.groupby("drawpoint")["hod_m"].diff().dropna() >= 0).all()
    assert pq.read_schema(out / "draw.parquet").field("hod_m").metadata[b"unit"] == b"m"


def test_run_writes_a_self_contained_report_and_a_summary_table(run_out):
    _, out, res = run_out
    summary = pd.read_parquet(out / "summary.parquet")
    assert list(summary["drawpoint"]) == ["DP1", "DP2"]
    for col in ("tonnes", "hod_m", "ped_pct", "shut_shift", "shut_reason", "ore_recovery_pct", "mean_grade",
                "mean_dilution_pct"):
        assert col in summary
    draw = pd.read_parquet(out / "draw.parquet")
    assert summary["hod_m"].tolist() == draw.groupby("drawpoint")["hod_m"].max().loc[["DP1", "DP2"]].tolist()
    page = (out / "report.html").read_text()
    assert "Height of draw over the shifts" in page and "Footprint: PED and height of draw" in page
    assert "Grade-tonnage curve" in page and page.count("data:image/png;base64,") >= 6
    assert not re.search(r'src="(?!data:)', page)      # nothing outside the page
    assert "HOD m" in res.stdout and "report.html" in res.stdout


def test_grade_tonnage_counts_every_parcel_at_or_above_the_cut_off():
    from caveflow.core.reporting.run_report import grade_tonnage

    draw = pd.DataFrame({"tonnes": [10.0, 20.0, 30.0, 0.0], "grade": [1.0, 0.5, 0.2, 9.0]})
    gt = grade_tonnage(draw, steps=3).set_index("cutoff")
    assert gt.loc[0.0, "tonnes"] == 60.0 and gt.loc[0.5, "tonnes"] == 30.0 and gt.loc[1.0, "tonnes"] == 10.0
    assert gt.loc[0.5, "mean_grade"] == pytest.approx((10 + 10) / 30)


@pytest.mark.long(8)
@pytest.mark.parametrize("case", ["teniente_30x15", "salvador_55", "concealed_demo"])
def test_no_nan_and_no_library_warning_in_the_shipped_cases_summaries(tmp_path, case):
    res = run_cli("run", str(REPO / "schedules" / case), "--out", str(tmp_path / "o"), "--shifts", "150")
    assert res.returncode == 0, res.stderr
    assert not re.search(r"\bnan\b", res.stdout.lower())
    assert "Warning" not in res.stderr      # caveflow's own warnings read "caveflow: warning: ..."


def test_version_python_m_and_every_help_has_an_example_and_the_exit_codes():
    import caveflow

    res = run_cli("--version")
    assert res.returncode == 0 and res.stdout.strip() == f"caveflow {caveflow.__version__}"
    mod = subprocess.run([sys.executable, "-m", "caveflow", "check", str(REPO / "schedules" / "concealed_demo")],
                         capture_output=True, text=True, timeout=120)
    assert mod.returncode == 0 and "valid" in mod.stdout
    from caveflow.core.cli import EXAMPLES, build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert set(sub.choices) == set(EXAMPLES)
    for name, p in sub.choices.items():
        text = p.format_help()
        assert "example:" in text and "exit status: 0 done; 2 bad input" in text, name
    for name in ("run", "compare", "strategies", "design", "calibrate", "diagnose"):
        assert "--quiet" in sub.choices[name].format_help(), name


def test_the_python_api_runs_a_case_from_frames_as_from_disk(tmp_path):
    import caveflow

    disk = write_case(tmp_path / "d", shifts=30)
    a = caveflow.load_case(disk)
    b = caveflow.Case.from_frames(block_model=pd.read_csv(disk / "block_model.csv"),
                                  drawpoints=pd.read_csv(disk / "drawpoints.csv"),
                                  schedule=pd.read_csv(disk / "schedule.csv"),
                                  config={"name": "tiny", "seed": 7, "dilution_materials": ["waste"],
                                          "grid": {"default_density": 2.0}, "flow": {"n": 2.0}},
                                  folder=tmp_path / "f")
    ra, rb = caveflow.simulate(a, shifts=20), caveflow.simulate(b, shifts=20)
    pd.testing.assert_frame_equal(ra.draw, rb.draw)
    assert ra.draw["shift"].max() == 19 and "_row" not in ra.draw
    with pytest.raises(caveflow.CaseError):
        caveflow.Case.from_frames(block_model=pd.read_csv(disk / "block_model.csv"),
                                  drawpoints=pd.read_csv(disk / "drawpoints.csv").assign(x=-50.0),
                                  schedule=pd.read_csv(disk / "schedule.csv"), folder=tmp_path / "bad",
                                  config={"dilution_materials": ["waste"]})


def test_output_tables_join_on_their_drawpoint_ids(run_out):
    _, out, _ = run_out
    tables = {n: pq.read_table(out / f"{n}.parquet") for n in ("draw", "events", "drawpoints", "summary")}
    for name, t in tables.items():
        col = "id" if name == "drawpoints" else "drawpoint"
        assert str(t.schema.field(col).type) == "string", name
    joined = tables["draw"].join(tables["drawpoints"], keys="drawpoint", right_keys="id")
    assert joined.num_rows == tables["draw"].num_rows
    assert tables["draw"].join(tables["summary"], keys="drawpoint").num_rows == tables["draw"].num_rows
    merged = pd.read_parquet(out / "draw.parquet").merge(pd.read_parquet(out / "drawpoints.parquet"),
                                                         left_on="drawpoint", right_on="id")
    assert len(merged) == tables["draw"].num_rows
    duckdb = pytest.importorskip("duckdb")
    n = duckdb.sql(f"select count(*) from '{out / 'draw.parquet'}' d join '{out / 'drawpoints.parquet'}' p "
                   "on d.drawpoint = p.id").fetchone()[0]
    assert n == tables["draw"].num_rows


def test_the_notebook_page_runs_top_to_bottom():
    """docs/notebook.md's code blocks, in order, in one namespace, from the repository."""
    import os

    page = (REPO / "docs" / "notebook.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", page, re.S)
    assert len(blocks) >= 4
    here = os.getcwd()
    os.chdir(REPO)
    try:
        namespace: dict = {}
        for block in blocks:
            exec(compile(block, "docs/notebook.md", "exec"), namespace)  # noqa: S102 - the page is ours
    finally:
        os.chdir(here)
    assert namespace["draw"]["hod_m"].max() > 0


def test_period_tables_sum_to_the_draw_and_weight_grade_by_tonnes(run_out, tmp_path):
    from caveflow.core.reporting.periods import by_period

    _, out, _ = run_out
    draw = pd.read_parquet(out / "draw.parquet")
    day = by_period(draw, "day", 3)
    assert day["tonnes"].sum() == pytest.approx(draw["tonnes"].sum())
    one = draw[(draw["drawpoint"] == "DP1") & (draw["shift"] // 3 == 10)]
    row = day[(day["drawpoint"] == "DP1") & (day["day"] == 10)].iloc[0]
    assert row["shifts"] == 3 and row["tonnes"] == pytest.approx(one["tonnes"].sum())
    assert row["grade"] == pytest.approx((one["tonnes"] * one["grade"]).sum() / one["tonnes"].sum())
    assert row["hod_m"] == one["hod_m"].iloc[-1]
    week = by_period(draw, "week", 3)
    assert week["tonnes"].sum() == pytest.approx(draw["tonnes"].sum()) and week["week"].max() == 199 // 21
    with pytest.raises(ValueError, match="needs the schedule's dates"):
        by_period(draw, "month", 3)
    res = run_cli("export", str(out), "--period", "week")
    assert res.returncode == 0, res.stderr
    csv = pd.read_csv(out / "draw_by_week.csv")
    assert len(csv) == len(week) and list(csv.columns)[:3] == ["week", "drawpoint", "first_shift"]


def test_a_saved_state_reads_back_as_the_residual_block_model_and_exports_to_vtk(tmp_path):
    from caveflow.core.inputs.case import load_case

    case = write_case(tmp_path / "c", shifts=60)
    res = run_cli("run", str(case), "--out", str(tmp_path / "o"), "--save-state", "0,59", "--quiet")
    assert res.returncode == 0, res.stderr
    late = pd.read_parquet(tmp_path / "o" / "state_shift_59.parquet")
    early = pd.read_parquet(tmp_path / "o" / "state_shift_0.parquet")
    assert len(late) == 12 * 8 * 24 and set(late["state"]) <= {"granular", "void", "air", "solid"}
    moved = late.dropna(subset=["origin_z"])
    assert (moved["origin_z"] >= moved["z"] - 1e-9).all()        # rock only ever comes down
    assert (late["material"] == "air").sum() > (early["material"] == "air").sum()
    # the residual block model reads back as a case's block model
    rb = tmp_path / "rb"
    rb.mkdir()
    late[["x", "y", "z", "grade", "material", "density"]].to_csv(rb / "block_model.csv", index=False)
    for name in ("drawpoints.csv", "schedule.csv", "case.toml"):
        (rb / name).write_text((case / name).read_text())
    residual = load_case(rb)
    assert residual.geometry.shape == (12, 8, 24)
    # rock drawn out is gone from the model: more of it is air than in situ
    def air(c):
        names = c.block_model.materials
        return int((c.block_model.material == names.index("air")).sum()) if "air" in names else 0
    assert air(residual) == int((late["material"] == "air").sum()) > air(load_case(case))
    assert run_cli("export", str(tmp_path / "o"), "--vtk").returncode == 0
    head = (tmp_path / "o" / "state_shift_59.vtk").read_bytes()[:200].decode(errors="replace")
    assert "DATASET STRUCTURED_POINTS" in head and "DIMENSIONS 13 9 25" in head
    bad = run_cli("run", str(case), "--out", str(tmp_path / "x"), "--save-state", "999")
    assert bad.returncode == 2 and "not in the schedule" in bad.stderr
