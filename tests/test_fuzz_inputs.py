"""Fuzzed readers: a valid tiny case with one table or case.toml mangled at random (text,
numbers, NaN, inf, huge and empty values, odd ids, dropped, renamed, repeated and extra
columns, other encodings, truncated files). Every input ends with exit 0 or 2 and a message,
never a traceback. A quick profile here; `make check-science` runs ten times as many."""

from __future__ import annotations

import io
import shutil
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from caveflow.core.cli import main
from conftest import write_case

TABLES = ("block_model.csv", "drawpoints.csv", "schedule.csv", "recorded.csv")
CELLS = st.one_of(
    st.text(max_size=12), st.sampled_from(["", "nan", "NaN", "inf", "-inf", "1e308", "-1e308", "1e-320", "0210",
                                           "-99", "NA", "null", "1,5", "1.234,5", "\ufeff1", "é", " ", "0x10",
                                           "True", "2024-13-45", "01/02/2024"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-10**20, 10**20).map(str))


def _base(folder: Path) -> Path:
    case = write_case(folder, shifts=6)
    pd.DataFrame({"shift": [0, 2, 4], "drawpoint": ["DP1", "DP2", "DP1"], "grade": [0.9, 1.0, 0.8],
                  "dilution_pct": [0, 5, 10]}).to_csv(case / "recorded.csv", index=False)
    text = (case / "case.toml").read_text().replace("[tables]", '[tables]\nrecorded = "recorded.csv"')
    (case / "case.toml").write_text(text)
    return case


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    return _base(tmp_path_factory.mktemp("fuzz") / "case")


@st.composite
def mangling(draw):
    table = draw(st.sampled_from(TABLES + ("case.toml",)))
    kind = draw(st.sampled_from(["cell", "cell", "cell", "drop", "rename", "repeat", "extra", "bytes", "truncate",
                                 "empty", "toml_value", "toml_key"]))
    return table, kind, draw(CELLS), draw(st.integers(0, 10**6)), draw(st.binary(max_size=64))


def _mangle(case: Path, table: str, kind: str, cell: str, pick: int, junk: bytes) -> None:
    path = case / table
    if table == "case.toml" or kind in ("toml_value", "toml_key"):
        path = case / "case.toml"
        lines = path.read_text().splitlines()
        i = pick % len(lines)
        if kind == "toml_key" and "=" in lines[i]:
            lines[i] = cell.replace("\n", " ") + " =" + lines[i].split("=", 1)[1]
        elif "=" in lines[i]:
            lines[i] = lines[i].split("=", 1)[0] + "= " + (repr(cell) if pick % 2 else cell.replace("\n", " "))
        else:
            lines[i] = cell.replace("\n", " ")
        path.write_text("\n".join(lines) + "\n")
        return
    if kind == "bytes":
        path.write_bytes(path.read_bytes()[: pick % 200] + junk)
        return
    if kind == "truncate":
        data = path.read_bytes()
        path.write_bytes(data[: pick % max(1, len(data))])
        return
    if kind == "empty":
        path.write_bytes(b"")
        return
    df = pd.read_csv(path, dtype=str, keep_default_na=False)
    col = df.columns[pick % len(df.columns)]
    if kind == "cell":
        df.loc[pick % len(df), col] = cell
    elif kind == "drop":
        df = df.drop(columns=col)
    elif kind == "rename":
        df = df.rename(columns={col: cell or "x"})
    elif kind == "repeat":
        df.insert(0, "dup", df[col])
        df = df.rename(columns={"dup": col})
    elif kind == "extra":
        df[cell or "extra"] = cell
    df.to_csv(path, index=False)


def _check(template: Path, tmp: Path, m) -> None:
    case = tmp / "case"
    if case.exists():
        shutil.rmtree(case)
    shutil.copytree(template, case)
    _mangle(case, *m)
    with redirect_stdout(io.StringIO()), redirect_stderr(io.StringIO()) as err:
        code = main(["check", str(case)])
    assert code in (0, 2), (m, code)
    if code == 2:
        assert "caveflow: error:" in err.getvalue()


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(m=mangling())
def test_mangled_inputs_end_in_exit_0_or_2(template, tmp_path, m):
    _check(template, tmp_path, m)


@pytest.mark.science
@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(m=mangling())
def test_mangled_inputs_end_in_exit_0_or_2_at_length(template, tmp_path, m):
    _check(template, tmp_path, m)
