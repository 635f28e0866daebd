"""Every bad input gives its own error naming file, row and column, exit status 2, and
leaves earlier outputs untouched (tested through the command line, as a user meets it; the
table of bad rows through `cli.main` in this process, the exit status the `caveflow` script
returns, with one of them also through the installed command)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd
import pytest

from caveflow.core.cli import main as caveflow
from conftest import run_cli, write_case


def edit_csv(path: Path, fn) -> None:
    df = pd.read_csv(path, dtype=str, keep_default_na=False)
    df = fn(df)
    df.to_csv(path, index=False)


def set_cell(df, row, col, value):
    df.loc[row, col] = value
    return df


CASES = {
    # name: (file, edit, expected fragments of the message)
    "incomplete_grid": ("block_model.csv", lambda d: d.drop(index=40).reset_index(drop=True),
                        ["block_model.csv", "incomplete", "no row for the cell"]),
    "off_grid_centroid": ("block_model.csv", lambda d: set_cell(d, 30, "x", "0.8"),
                          ["block_model.csv", "row 31 (line 32)", "column 'x'", "off the grid"]),
    "duplicate_cell": ("block_model.csv",
                       lambda d: pd.concat([d.iloc[:-1], d.iloc[[5]]]).reset_index(drop=True),
                       ["block_model.csv", "duplicate cell", "also given in row 6"]),
    "nan_grade": ("block_model.csv", lambda d: set_cell(d, 12, "grade", "NaN"),
                  ["block_model.csv", "row 13", "column 'grade'", "expected a number"]),
    "negative_grade": ("block_model.csv", lambda d: set_cell(d, 12, "grade", "-1"),
                       ["block_model.csv", "row 13", "column 'grade'", "negative"]),
    "unknown_drawpoint": ("schedule.csv", lambda d: set_cell(d, 7, "drawpoint", "DP9"),
                          ["schedule.csv", "row 8", "column 'drawpoint'", "unknown drawpoint 'DP9'"]),
    "negative_tonnes": ("schedule.csv", lambda d: set_cell(d, 3, "tonnes", "-2"),
                        ["schedule.csv", "row 4", "column 'tonnes'", "negative"]),
    "nan_tonnes": ("schedule.csv", lambda d: set_cell(d, 3, "tonnes", "nan"),
                   ["schedule.csv", "row 4", "column 'tonnes'", "expected a number"]),
    "empty_tonnes": ("schedule.csv", lambda d: set_cell(d, 3, "tonnes", ""),
                     ["schedule.csv", "row 4", "column 'tonnes'", "empty tonnes"]),
    "non_monotone_shift": ("schedule.csv", lambda d: set_cell(d, 10, "shift", "0"),
                           ["schedule.csv", "row 11", "column 'shift'", "non-decreasing"]),
    "fractional_shift": ("schedule.csv", lambda d: set_cell(d, 10, "shift", "5.5"),
                         ["schedule.csv", "row 11", "column 'shift'", "whole number"]),
    "drawpoint_outside": ("drawpoints.csv", lambda d: set_cell(d, 1, "x", "40"),
                          ["drawpoints.csv", "row 2", "column 'x'", "outside the block model"]),
    "drawpoint_below": ("drawpoints.csv", lambda d: set_cell(d, 0, "z", "-3"),
                        ["drawpoints.csv", "row 1", "column 'z'", "outside the block model"]),
    "duplicate_drawpoint": ("drawpoints.csv", lambda d: set_cell(d, 1, "id", "DP1"),
                            ["drawpoints.csv", "row 2", "column 'id'", "repeats the id of row 1"]),
    "missing_column": ("block_model.csv", lambda d: d.drop(columns="material"),
                       ["block_model.csv", "missing required column 'material'"]),
}


@pytest.fixture(scope="module")
def good_run(tmp_path_factory):
    """A good case and the outputs of its run, which every bad edit must leave untouched."""
    root = tmp_path_factory.mktemp("good")
    case = write_case(root / "case", shifts=20)
    assert caveflow(["run", str(case), "--out", str(root / "out"), "--quiet"]) == 0
    return case, root / "out"


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input_exit_2_and_names_the_place(tmp_path, good_run, capsys, name):
    case, out = tmp_path / "case", tmp_path / "out"
    shutil.copytree(good_run[0], case)
    shutil.copytree(good_run[1], out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    file, edit, fragments = CASES[name]
    edit_csv(case / file, edit)
    capsys.readouterr()
    code = caveflow(["run", str(case), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2, err
    for f in fragments:
        assert f in err, (f, err)
    assert "Traceback" not in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing written is lost


def test_a_bad_row_through_the_installed_command(tmp_path, good_run):
    """The same through the `caveflow` script, as a user meets it: exit status 2 and the
    place, and the earlier outputs kept."""
    case, out = tmp_path / "case", tmp_path / "out"
    shutil.copytree(good_run[0], case)
    shutil.copytree(good_run[1], out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    file, edit, fragments = CASES["nan_tonnes"]
    edit_csv(case / file, edit)
    res = run_cli("run", str(case), "--out", str(out), "--quiet")
    assert res.returncode == 2, res.stderr
    assert all(f in res.stderr for f in fragments), res.stderr
    assert "Traceback" not in res.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_unknown_dilution_material(tmp_path):
    case = write_case(tmp_path / "case", dilution='["limonite"]')
    res = run_cli("check", str(case))
    assert res.returncode == 2
    assert "case.toml" in res.stderr and "key 'dilution_materials'" in res.stderr
    assert "'limonite' does not occur in the block model" in res.stderr


@pytest.mark.parametrize("toml, fragment", [
    ("[flow]\nbogus = 1", "unknown key 'flow.bogus'"),
    ("[rules.nonsense]\nenabled = true", "unknown rule set 'nonsense'"),
    ("[rules.arching]\nthreshold = 40", "threshold = 40 is outside [1, 18] voids"),
    ("[rules.arching]\nthresh = 4", "unknown parameter(s) ['thresh']"),
    ("[shut_off]\nwindow_shifts = 2.5", "shut_off.window_shifts must be a whole number"),
])
def test_case_toml_errors(tmp_path, toml, fragment):
    case = write_case(tmp_path / "case", extra=toml)
    text = (case / "case.toml").read_text()
    # the fixture already has a [flow] table: merge the bogus key into it
    if toml.startswith("[flow]"):
        text = text.replace(toml, "").replace("[flow]\n", "[flow]\nbogus = 1\n")
        (case / "case.toml").write_text(text)
    res = run_cli("check", str(case))
    assert res.returncode == 2, res.stdout
    assert "case.toml" in res.stderr and fragment in res.stderr, res.stderr


def test_column_mapping_of_a_real_export(tmp_path):
    case = write_case(tmp_path / "case", shifts=10)
    edit_csv(case / "block_model.csv",
             lambda d: d.rename(columns={"x": "XC", "y": "YC", "z": "ZC", "grade": "CU", "material": "ROCK"}))
    res = run_cli("check", str(case))
    assert res.returncode == 2 and "missing required column 'x'" in res.stderr
    text = (case / "case.toml").read_text()
    text += '\n[columns.block_model]\nx = "XC"\ny = "YC"\nz = "ZC"\ngrade = "CU"\nmaterial = "ROCK"\n'
    (case / "case.toml").write_text(text)
    res = run_cli("check", str(case))
    assert res.returncode == 0, res.stderr
    # an error in a mapped column is reported under the file's own column name
    edit_csv(case / "block_model.csv", lambda d: set_cell(d, 2, "CU", "abc"))
    res = run_cli("check", str(case))
    assert res.returncode == 2 and "column 'CU'" in res.stderr and "row 3" in res.stderr


def test_parquet_tables_are_read_by_extension(tmp_path):
    case = write_case(tmp_path / "case", shifts=10)
    bm = pd.read_csv(case / "block_model.csv")
    bm.loc[4, "grade"] = float("nan")
    bm.to_parquet(case / "block_model.parquet")
    text = (case / "case.toml").read_text().replace('block_model = "block_model.csv"',
                                                    'block_model = "block_model.parquet"')
    (case / "case.toml").write_text(text)
    res = run_cli("check", str(case))
    assert res.returncode == 2
    assert "block_model.parquet, row 5, column 'grade'" in res.stderr


def test_missing_case(tmp_path):
    res = run_cli("run", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o"))
    assert res.returncode == 2 and "no case here" in res.stderr


def test_out_naming_a_file_is_refused_before_running(tmp_path):
    case = write_case(tmp_path / "case", shifts=3)
    target = tmp_path / "a_file"
    target.write_text("keep me")
    res = run_cli("run", str(case), "--out", str(target))
    assert res.returncode == 2 and "--out names a file" in res.stderr
    assert target.read_text() == "keep me"
