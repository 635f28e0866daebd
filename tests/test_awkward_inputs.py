"""A corpus of awkward inputs, as mines' exports write them (generated here from one clean
case): each either reads exactly as the clean case does, or is refused with an error that
names the file, the row and the column, with exit status 2. None is silently wrong."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from caveflow.core.cli import main as caveflow
from caveflow.core.errors import CaseError
from caveflow.core.inputs.case import load_case
from conftest import write_case

TABLES = ("block_model.csv", "drawpoints.csv", "schedule.csv", "recorded.csv")


def clean_case(folder: Path) -> Path:
    """A small case with text ids that look like numbers, dates, thousands of tonnes and sparse
    recordings: everything the awkward variants below rewrite."""
    case = write_case(folder, shifts=12, tonnes=1234.5, drawpoints=((3.0, 4.0), (9.0, 4.0)))
    for name in ("drawpoints.csv", "schedule.csv"):
        df = pd.read_csv(case / name, dtype=str)
        col = "id" if name == "drawpoints.csv" else "drawpoint"
        df[col] = df[col].map({"DP1": "0210", "DP2": "0211"})
        df.to_csv(case / name, index=False)
    sched = pd.read_csv(case / "schedule.csv", dtype=str)
    sched["date"] = sched["shift"].astype(int).map(lambda s: f"2024-02-{s + 1:02d}")
    sched.to_csv(case / "schedule.csv", index=False)
    rec = pd.DataFrame({"shift": [0, 0, 3, 5, 5], "drawpoint": ["0210", "0211", "0210", "0210", "0211"],
                        "grade": ["0.95", "", "0.91", "0.88", ""], "dilution_pct": ["0", "5", "", "10", "15"]})
    rec.to_csv(case / "recorded.csv", index=False)
    text = (case / "case.toml").read_text().replace("[tables]", '[tables]\nrecorded = "recorded.csv"')
    (case / "case.toml").write_text(text)
    return case


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def _rewrite(case: Path, fn, tables=TABLES) -> None:
    for name in tables:
        fn(case / name)


def _csv(path: Path, df: pd.DataFrame, **kw) -> None:
    df.to_csv(path, index=False, **kw)


# --- read right: each function turns the clean case into an awkward one that means the same


def bom(case):
    _rewrite(case, lambda p: p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes()))


def semicolons_and_decimal_commas(case):
    def f(p):
        df = pd.read_csv(p, dtype=str, keep_default_na=False)
        df = df.apply(lambda c: c.str.replace(".", ",", regex=False) if c.name not in ("date",) else c)
        _csv(p, df, sep=";")
    _rewrite(case, f)


def excel_thousands(case):
    p = case / "schedule.csv"
    df = pd.read_csv(p, dtype=str)
    df["tonnes"] = df["tonnes"].map(lambda v: f"{float(v):,.1f}")   # 1,234.5, quoted by the writer
    _csv(p, df)


def trailing_blank_lines(case):
    _rewrite(case, lambda p: p.write_text(p.read_text() + "\n\n\n"))


def mixed_case_headers(case):
    def f(p):
        lines = _lines(p)
        lines[0] = ",".join(h.upper() if i % 2 else h.title() for i, h in enumerate(lines[0].split(",")))
        p.write_text("\n".join(lines) + "\n")
    _rewrite(case, f)


def minus_99_declared(case):
    p = case / "recorded.csv"
    df = pd.read_csv(p, dtype=str, keep_default_na=False)
    df = df.replace("", "-99")
    _csv(p, df)
    text = (case / "case.toml").read_text().replace("[tables]", "[tables]\nmissing_values = [-99]")
    (case / "case.toml").write_text(text)


def windows_line_endings(case):
    _rewrite(case, lambda p: p.write_bytes(p.read_bytes().replace(b"\n", b"\r\n")))


def tabs(case):
    def f(p):
        _csv(p, pd.read_csv(p, dtype=str, keep_default_na=False), sep="\t")
    _rewrite(case, f)


def windows_1252_text(case):
    """Material names with accents, saved by a spreadsheet in Windows-1252."""
    p = case / "block_model.csv"
    df = pd.read_csv(p, dtype=str)
    df["material"] = df["material"].replace({"waste": "estéril"})
    p.write_bytes(df.to_csv(index=False).encode("cp1252"))
    text = (case / "case.toml").read_text().replace('dilution_materials = ["waste"]', 'dilution_materials = ["estéril"]')
    (case / "case.toml").write_text(text)


def spaces_and_quotes(case):
    def f(p):
        df = pd.read_csv(p, dtype=str, keep_default_na=False)
        df = df.apply(lambda c: "  " + c + " ")
        _csv(p, df, quoting=1)   # every cell quoted
    _rewrite(case, f)


def day_first_dates_declared(case):
    p = case / "schedule.csv"
    df = pd.read_csv(p, dtype=str)
    df["date"] = pd.to_datetime(df["date"]).dt.strftime("%d/%m/%Y")
    _csv(p, df)
    text = (case / "case.toml").read_text().replace("[tables]", '[tables]\ndate_format = "%d/%m/%Y"')
    (case / "case.toml").write_text(text)


def european_thousands(case):
    """`1.234,5` in a file separated by semicolons."""
    semicolons_and_decimal_commas(case)
    p = case / "schedule.csv"
    text = p.read_text().replace("1234,5", "1.234,5")
    p.write_text(text)


READ_RIGHT = [bom, semicolons_and_decimal_commas, excel_thousands, trailing_blank_lines, mixed_case_headers,
              minus_99_declared, windows_line_endings, tabs, windows_1252_text, spaces_and_quotes,
              day_first_dates_declared, european_thousands]


def _same(a, b):
    """Two loaded cases hold the same tables (materials compared by role, not by name)."""
    cols = ["shift", "drawpoint", "tonnes", "date"]
    pd.testing.assert_frame_equal(a.schedule[cols].reset_index(drop=True), b.schedule[cols].reset_index(drop=True))
    dcols = ["id", "x", "y", "z", "width", "cluster"]
    pd.testing.assert_frame_equal(a.drawpoints[dcols].reset_index(drop=True), b.drawpoints[dcols].reset_index(drop=True))
    rcols = ["shift", "drawpoint", "grade", "dilution_pct"]
    pd.testing.assert_frame_equal(a.recorded[rcols].reset_index(drop=True), b.recorded[rcols].reset_index(drop=True))
    assert a.geometry == b.geometry
    assert np.array_equal(a.block_model.grade, b.block_model.grade)
    assert np.array_equal(a.block_model.mass, b.block_model.mass)
    assert len(a.block_model.materials) == len(b.block_model.materials)
    assert (np.asarray(a.block_model.material) >= 0).all()


@pytest.mark.parametrize("variant", READ_RIGHT, ids=lambda f: f.__name__)
def test_an_awkward_export_reads_as_the_clean_one(tmp_path, variant):
    clean = load_case(clean_case(tmp_path / "clean"))
    awkward = clean_case(tmp_path / "awkward")
    variant(awkward)
    got = load_case(awkward)
    _same(clean, got)
    assert list(got.drawpoints["id"]) == ["0210", "0211"]


# --- refused: each with the file, row and column it names


def minus_99_undeclared(case):
    p = case / "recorded.csv"
    _csv(p, pd.read_csv(p, dtype=str, keep_default_na=False).replace("", "-99"))
    return "recorded.csv", "row 3", "'dilution_pct'", "tables.missing_values"


def a_units_row(case):
    p = case / "schedule.csv"
    lines = _lines(p)
    p.write_text("\n".join([lines[0], "-,-,t,date", *lines[1:]]) + "\n")
    return "schedule.csv", "row 1", "'shift'", "expected a whole number"


def ambiguous_dates(case):
    p = case / "schedule.csv"
    df = pd.read_csv(p, dtype=str)
    df["date"] = pd.to_datetime(df["date"]).dt.strftime("%m/%d/%Y")
    _csv(p, df)
    return "schedule.csv", "row 1", "'date'", "tables.date_format"


def a_duplicated_header(case):
    p = case / "drawpoints.csv"
    lines = _lines(p)
    header = lines[0].split(",")
    header[header.index("y")] = "x"
    p.write_text("\n".join([",".join(header), *lines[1:]]) + "\n")
    return "drawpoints.csv", "", "'x'", "twice"


def a_duplicated_block_model_header(case):
    p = case / "block_model.csv"
    lines = _lines(p)
    p.write_text("\n".join([lines[0].replace("grade", "material", 1), *lines[1:]]) + "\n")
    return "block_model.csv", "", "'material'", "twice"


def a_density_in_lb_ft3(case):
    text = (case / "case.toml").read_text().replace("default_density = 2.0", "default_density = 124.9")
    (case / "case.toml").write_text(text)
    return "case.toml", "", "grid.default_density", 'units.density = "lb/ft3"'


REFUSED = [minus_99_undeclared, a_units_row, ambiguous_dates, a_duplicated_header, a_duplicated_block_model_header,
           a_density_in_lb_ft3]


@pytest.mark.parametrize("variant", REFUSED, ids=lambda f: f.__name__)
def test_an_awkward_export_that_cannot_be_read_right_is_refused_clearly(tmp_path, variant, capsys):
    case = clean_case(tmp_path / "awkward")
    where, row, column, hint = variant(case)
    with pytest.raises(CaseError) as err:
        load_case(case)
    msg = str(err.value)
    assert where in msg and row in msg and column in msg and hint in msg, msg
    assert caveflow(["check", str(case)]) == 2
    assert where in capsys.readouterr().err
