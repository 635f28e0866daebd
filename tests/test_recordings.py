"""Recordings as mines keep them: empty cells are values not measured, grade and dilution at
cadences of their own (in one file or two), recorded tonnes compared, drawpoint ids as text."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from caveflow.core.cli import main as caveflow
from caveflow.core.errors import CaseError
from caveflow.core.inputs.case import load_case
from caveflow.core.inputs.tables import read_recorded, read_recordings
from conftest import write_case


def recordings(shifts=range(0, 40, 2), ids=("DP1", "DP2")) -> pd.DataFrame:
    rows = [{"shift": s, "drawpoint": d, "grade": 0.9, "dilution_pct": 5.0 * (s > 20), "tonnes": 3.0}
            for s in shifts for d in ids]
    return pd.DataFrame(rows)


def write(df: pd.DataFrame, path: Path) -> Path:
    df.to_csv(path, index=False)
    return path


def compare_json(case: Path, out: Path, *recorded: Path) -> dict:
    args = ["compare", str(case), "--out", str(out), "--realisations", "2"]
    for r in recorded:
        args += ["--recorded", str(r)]
    assert caveflow(args) == 0
    return json.loads((out / "compare.json").read_text())


@pytest.mark.parametrize("empty", ["", "NA", "nan", "N/A", " "])
def test_an_empty_grade_cell_is_a_value_not_measured(tmp_path, empty):
    df = recordings().astype({"grade": object})
    df.loc[[0, 3, 7], "grade"] = empty
    rec = read_recorded(write(df, tmp_path / "rec.csv"))
    assert len(rec) == len(df)
    assert rec["grade"].isna().sum() == 3 and rec["dilution_pct"].notna().all()


def test_text_that_is_not_a_number_is_still_an_error_naming_row_and_column(tmp_path):
    df = recordings().astype({"grade": object})
    df.loc[4, "grade"] = "0,91"
    with pytest.raises(CaseError) as e:
        read_recorded(write(df, tmp_path / "rec.csv"))
    assert e.value.row == 5 and e.value.column == "grade" and "'0,91'" in str(e.value)
    df.loc[4, "grade"] = "inf"
    with pytest.raises(CaseError, match="finite"):
        read_recorded(write(df, tmp_path / "rec.csv"))


def test_rows_of_one_shift_at_different_cadences_in_one_file_merge(tmp_path):
    """Assays on rows of their own, dilution read on every shift on others."""
    dil = recordings(range(40))[["shift", "drawpoint", "dilution_pct"]]
    assay = recordings(range(0, 40, 5))[["shift", "drawpoint", "grade"]]
    both = pd.concat([dil, assay], ignore_index=True)  # grade column empty on the dilution rows
    rec = read_recorded(write(both, tmp_path / "rec.csv"))
    assert len(rec) == len(dil) and rec.duplicated(["shift", "drawpoint"]).sum() == 0
    assert rec["grade"].notna().sum() == len(assay) and rec["dilution_pct"].notna().all()
    assert (np.diff(rec["shift"].to_numpy()) >= 0).all()


def test_one_measurement_given_two_values_names_the_later_row(tmp_path):
    df = pd.concat([recordings(), recordings().iloc[[3]].assign(grade=1.4)], ignore_index=True)
    with pytest.raises(CaseError) as e:
        read_recorded(write(df, tmp_path / "rec.csv"))
    assert e.value.row == len(df) and e.value.column == "grade" and "differs from 0.9 in row 4" in str(e.value)


def test_grade_and_dilution_from_two_files_through_the_command(tmp_path):
    case = write_case(tmp_path / "case", shifts=40)
    rec = recordings()
    a = write(rec[["shift", "drawpoint", "grade"]].iloc[::2], tmp_path / "assays.csv")
    b = write(rec[["shift", "drawpoint", "dilution_pct"]], tmp_path / "dilution.csv")
    both = compare_json(case, tmp_path / "out", a, b)
    assert both["grade_rmse"] is not None and both["dilution_rmse"] is not None
    assert both["recorded_rows"] == len(rec)
    only_a = compare_json(case, tmp_path / "out_a", a)
    assert only_a["grade_rmse"] == pytest.approx(both["grade_rmse"]) and only_a["dilution_rmse"] is None
    # the same two files named in case.toml
    toml = case / "case.toml"
    toml.write_text(toml.read_text().replace("[tables]", f"[tables]\nrecorded = ['{a}', '{b}']"))
    assert len(load_case(case).recorded) == len(rec)
    # a measurement the second file gives differently is refused, naming that file
    clash = write(rec[["shift", "drawpoint", "grade"]].assign(grade=0.5), tmp_path / "assays2.csv")
    with pytest.raises(CaseError) as e:
        read_recordings([a, clash], {}, {"DP1", "DP2"})
    assert e.value.path == clash and e.value.column == "grade" and "assays.csv" in str(e.value)
    assert caveflow(["compare", str(case), "--out", str(tmp_path / "out"), "--recorded", str(a),
                     "--recorded", str(clash)]) == 2
    assert json.loads((tmp_path / "out" / "compare.json").read_text()) == both  # nothing written is lost


def test_recorded_tonnes_are_compared(tmp_path):
    case = write_case(tmp_path / "case", shifts=40)
    rec = recordings()
    rec.loc[rec["drawpoint"] == "DP2", "tonnes"] = 6.0  # the mine reports twice the schedule there
    out = compare_json(case, tmp_path / "out", write(rec, tmp_path / "rec.csv"))
    assert out["tonnes_recorded_t"] == pytest.approx(rec["tonnes"].sum())
    assert out["tonnes_simulated_t"] == pytest.approx(3.0 * len(rec), rel=0.15)
    assert 2.0 < out["tonnes_rmse"] < 3.5  # 3 t off on half the rows: sqrt(4.5) = 2.1, plus rounding


def test_drawpoint_ids_stay_text(tmp_path):
    """`0210` is not 210: ids with leading zeros are matched as written, and an id that only
    equals one as a number is refused as unknown."""
    case = write_case(tmp_path / "case", shifts=40)
    for name, col in (("drawpoints.csv", "id"), ("schedule.csv", "drawpoint")):
        df = pd.read_csv(case / name, dtype=str, keep_default_na=False)
        df[col] = df[col].map({"DP1": "0210", "DP2": "0211"})
        df.to_csv(case / name, index=False)
    rec = recordings(ids=("0210", "0211"))
    out = compare_json(case, tmp_path / "out", write(rec, tmp_path / "rec.csv"))
    assert sorted(d["drawpoint"] for d in out["drawpoints"]) == ["0210", "0211"]
    bad = write(recordings(ids=("210",)), tmp_path / "bad.csv")
    assert caveflow(["compare", str(case), "--out", str(tmp_path / "out2"), "--recorded", str(bad)]) == 2
