"""Readers and validators for the tables of a case (block model, drawpoints, schedule, recordings).

Each reader takes a CSV or Parquet file (chosen by extension), renames the file's columns to
the contract names through an optional mapping from `case.toml` (real exports say `XC`, `CU`,
`ROCK`, ...), checks types and values, and returns a `pandas.DataFrame` with contract column
names and a `_row` column holding the 1-based data row of the file, so later checks (grid
completeness, cross-table references) can still name the offending row. Every problem raises
`CaseError` naming file, row and column. The tables and columns are the contract's (docs/case-format.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import CaseError
from .reading import Reading, parse_dates

ROW = "_row"


@dataclass(frozen=True)
class ColumnSpec:
    """A contract column: its name, kind (`float`, `int`, `str`, `date`), whether required,
    whether a cell may be empty (`missing`: the value was not measured that row, NaN), and
    the kind of unit its numbers are in (`reading.UNIT_KINDS`: converted at reading)."""

    name: str
    kind: str
    required: bool = True
    missing: bool = False
    unit: str | None = None


# what a spreadsheet, a database export or pandas writes for "no value" in a numeric cell
MISSING_TEXT = frozenset({"", "na", "n/a", "nan", "null", "none", "-"})


BLOCK_MODEL_COLUMNS = (
    ColumnSpec("x", "float"),
    ColumnSpec("y", "float"),
    ColumnSpec("z", "float"),
    ColumnSpec("grade", "float"),
    ColumnSpec("material", "str"),
    ColumnSpec("density", "float", required=False),
)
DRAWPOINT_COLUMNS = (
    ColumnSpec("id", "str"),
    ColumnSpec("x", "float", unit="length"),
    ColumnSpec("y", "float", unit="length"),
    ColumnSpec("z", "float", unit="length"),
    ColumnSpec("width", "float", required=False, unit="length"),
    ColumnSpec("cluster", "str", required=False),
)
SCHEDULE_COLUMNS = (
    ColumnSpec("shift", "int"),
    ColumnSpec("drawpoint", "str"),
    ColumnSpec("tonnes", "float", unit="mass"),
    ColumnSpec("date", "date", required=False),
)
# a mine assays some shifts and reads dilution on every shift: a value left empty in a row was
# not measured there (NaN), which is not bad input
RECORDED_VALUES = ("grade", "dilution_pct", "tonnes")
RECORDED_COLUMNS = (
    ColumnSpec("shift", "int"),
    ColumnSpec("drawpoint", "str"),
    *(ColumnSpec(name, "float", required=False, missing=True, unit="mass" if name == "tonnes" else None)
      for name in RECORDED_VALUES),
)


def csv_dialect(path: Path) -> dict[str, str]:
    """How a CSV file is written, from its first bytes: `encoding` (UTF-8, with or without a
    byte-order mark, else Windows-1252 as spreadsheets on Windows save), `sep` (the commonest
    of `,` `;` and tab in the header line) and `decimal` (`,` in a file separated by `;`, as
    European spreadsheets write numbers; else `.`)."""
    head = path.read_bytes()[:65536]
    if head.startswith(b"\xef\xbb\xbf"):
        encoding = "utf-8-sig"
    else:
        try:
            head.decode("utf-8")
            encoding = "utf-8"
        except UnicodeDecodeError as exc:
            encoding = "utf-8" if exc.start > len(head) - 4 else "cp1252"  # a character cut at the 64 KB mark
    first = head.decode(encoding if encoding != "utf-8-sig" else "utf-8", errors="replace").lstrip("\ufeff")
    first = first.splitlines()[0] if first.strip() else ""
    sep = max((",", ";", "\t"), key=lambda s: (first.count(s), s == ","))
    return {"encoding": encoding, "sep": sep, "decimal": "," if sep == ";" else "."}


NEGATIVE_HINT = " (if a number such as -99 marks a value not measured, list it in tables.missing_values)"


def check_header(path: Path, dialect: dict[str, str]) -> None:
    """A column named twice in a CSV's header is an error (a reader would rename one copy and
    take the other, silently)."""
    import csv

    with open(path, newline="", encoding=dialect["encoding"]) as fh:
        header = next(csv.reader(fh, delimiter=dialect["sep"]), [])
    seen: dict[str, int] = {}
    for i, name in enumerate(h.strip().lower() for h in header):
        if name and name in seen:
            raise CaseError(path, f"the header names column '{header[i].strip()}' twice (columns {seen[name] + 1} "
                            f"and {i + 1}): which one is meant cannot be told", column=header[i].strip())
        seen[name] = i


def read_csv_text(path: Path, dialect: dict[str, str], **kwargs):
    """`pandas.read_csv` of `path` in its `dialect`, every cell as text, its header checked
    (`check_header`); `kwargs` go to pandas (e.g. `nrows`, `chunksize`, `usecols`)."""
    check_header(path, dialect)
    return pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True, sep=dialect["sep"],
                       encoding=dialect["encoding"], **kwargs)


def read_raw(path: Path) -> pd.DataFrame:
    """Read a CSV or Parquet file as it is, every CSV column as text (types are checked later);
    a CSV's dialect (`csv_dialect`) goes in `attrs["decimal"]` for the numbers."""
    if not path.exists():
        raise CaseError(path, "file not found (named in case.toml)")
    suffix = path.suffix.lower()
    try:
        if suffix == ".csv":
            dialect = csv_dialect(path)
            df = read_csv_text(path, dialect)
            df.attrs["decimal"] = dialect["decimal"]
            return df
        if suffix in (".parquet", ".pq"):
            return pd.read_parquet(path)
    except (ValueError, OSError, pd.errors.ParserError) as exc:
        raise CaseError(path, f"cannot be read as {suffix[1:].upper()}: {exc}") from exc
    raise CaseError(path, f"unknown table format '{suffix}': expected .csv or .parquet")


def _first_bad(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def coerce_column(path: Path, raw: pd.Series, spec: ColumnSpec, shown: str, offset: int = 0, *,
                  decimal: str = ".", missing_values: frozenset[str] = frozenset()) -> pd.Series:
    """Convert one column to its contract type; name the first row that does not convert.

    `offset` is the number of data rows before `raw` in the file (for chunked reading)."""
    try:
        return _coerce(path, raw, spec, shown, decimal=decimal, missing_values=missing_values)
    except CaseError as exc:
        if offset and exc.row is not None:
            raise CaseError(exc.path, exc.message, row=exc.row + offset, column=exc.column) from None
        raise


def resolve_columns(path: Path, header: list[str], specs: tuple[ColumnSpec, ...],
                    mapping: Mapping[str, str] | None, *, what: str) -> dict[str, str]:
    """Contract name -> the file's column, through the mapping and a case-insensitive match."""
    mapping = dict(mapping or {})
    known = {s.name for s in specs}
    for name in mapping:
        if name not in known:
            raise CaseError(path, f"the column mapping in case.toml names '{name}', which is not a "
                            f"{what} column (expected one of {sorted(known)})")
    found: dict[str, str] = {}
    for spec in specs:
        source = mapping.get(spec.name, spec.name)
        if source not in header:
            # case-insensitive fallback: exports vary in case (X vs x)
            matches = [c for c in header if c.lower() == source.lower()]
            if matches:
                source = matches[0]
            elif spec.required:
                hint = f" (mapped from '{spec.name}' in case.toml)" if spec.name in mapping else ""
                raise CaseError(path, f"missing required column '{source}'{hint}; the {what} needs "
                                f"{[s.name for s in specs if s.required]}; found {list(header)}",
                                column=source)
            else:
                continue
        found[spec.name] = source
    return found


THOUSANDS = {".": r"^[+-]?\d{1,3}(?:,\d{3})+(?:\.\d+)?$", ",": r"^[+-]?\d{1,3}(?:\.\d{3})+(?:,\d+)?$"}


def _numeric_text(text: pd.Series, decimal: str) -> pd.Series:
    """Numbers as a spreadsheet writes them, in Python's form: thousands separators dropped
    where a cell is grouped in threes (`1,234.5`, or `1.234,5` with a decimal comma), and a
    decimal comma made a point."""
    grouped = text.str.match(THOUSANDS[decimal])
    if grouped.any():
        text = text.where(~grouped, text.str.replace("," if decimal == "." else ".", "", regex=False))
    if decimal == ",":
        text = text.str.replace(",", ".", regex=False)
    return text


def _coerce(path: Path, raw: pd.Series, spec: ColumnSpec, shown: str, dates: tuple[str | None, str | None]
            = (None, None), decimal: str = ".", missing_values: frozenset[str] = frozenset()) -> pd.Series:
    """Convert one column to its contract type; name the first row that does not convert."""
    if spec.kind == "str":
        values = raw.astype(str).str.strip()
        empty = (values == "") | raw.isna().to_numpy()
        if empty.any():
            i = _first_bad(np.asarray(empty))
            raise CaseError(path, f"empty {spec.name}: a text value is expected",
                            row=i + 1, column=shown)
        return values
    if spec.kind == "date":
        return parse_dates(path, raw, shown, *dates)
    as_text = raw.dtype == object or pd.api.types.is_string_dtype(raw.dtype)
    text = raw.astype(str).str.strip() if as_text else raw
    if as_text:
        text = _numeric_text(text, decimal)
    declared = (text.astype(str).str.strip().isin(missing_values).to_numpy() if missing_values
                else np.zeros(len(text), bool))
    values = pd.to_numeric(text, errors="coerce")
    if declared.any():
        if not spec.missing:
            i = _first_bad(declared)
            raise CaseError(path, f"'{raw.iloc[i]}' is a missing value (tables.missing_values) in {spec.name}, "
                            "which needs a value on every row", row=i + 1, column=shown)
        values = values.mask(declared)
    bad = values.isna().to_numpy() & ~declared
    if spec.missing:
        absent = raw.isna().to_numpy() | text.astype(str).str.strip().str.lower().isin(MISSING_TEXT).to_numpy()
        bad = bad & ~absent
    if bad.any():
        i = _first_bad(bad)
        shown_value = raw.iloc[i]
        what = "empty" if str(shown_value).strip() in ("", "nan", "NaN", "None") else f"'{shown_value}'"
        expected = "a whole number" if spec.kind == "int" else "a number"
        raise CaseError(path, f"{what} {spec.name}: expected {expected}", row=i + 1, column=shown)
    values = values.astype(float)
    if spec.kind == "int":
        v = values.to_numpy()
        huge = ~np.isfinite(v) | (np.abs(np.nan_to_num(v)) > 2.0**53)
        if huge.any():
            i = _first_bad(huge)
            raise CaseError(path, f"{raw.iloc[i]!s} {spec.name}: expected a whole number", row=i + 1, column=shown)
        frac = values.to_numpy() != np.round(values.to_numpy())
        if frac.any():
            i = _first_bad(frac)
            raise CaseError(path, f"{values.iloc[i]} is not a whole number", row=i + 1, column=shown)
        values = values.astype(np.int64)
    return values


def read_table(
    path: Path,
    specs: tuple[ColumnSpec, ...],
    mapping: Mapping[str, str] | None = None,
    *,
    what: str,
    reading: Reading | None = None,
    table: str = "",
) -> pd.DataFrame:
    """Read `path` and return its contract columns, typed, plus the `_row` column.

    `mapping` maps a contract name to the file's column name (e.g. ``{"grade": "CU"}``).
    Columns of the file that the contract does not name are kept as they are (extra
    attributes are welcome) unless they collide with a contract name.
    """
    raw = read_raw(path)
    raw.columns = [str(c).strip() for c in raw.columns]
    known = {s.name for s in specs}
    source = resolve_columns(path, list(raw.columns), specs, mapping, what=what)
    reading = reading or Reading()
    dates = (reading.date_format(table), reading.timezone)
    decimal = raw.attrs.get("decimal", ".")
    out = pd.DataFrame(index=raw.index)
    for spec in specs:
        if spec.name in source:
            out[spec.name] = _coerce(path, raw[source[spec.name]], spec, source[spec.name], dates, decimal,
                                     reading.missing_values)
            if spec.unit is not None and reading.factor(spec.unit) != 1.0:
                out[spec.name] = out[spec.name] * reading.factor(spec.unit)
            out.attrs.setdefault("source_columns", {})[spec.name] = source[spec.name]
    used = set(out.attrs.get("source_columns", {}).values())
    for c in raw.columns:
        if c not in used and c not in known and c != ROW:
            out[c] = raw[c]
    out[ROW] = np.arange(1, len(out) + 1)
    if len(out) == 0:
        raise CaseError(path, f"the {what} has no rows")
    return out


def source_column(df: pd.DataFrame, name: str) -> str:
    """The file's own name of contract column `name` (for error messages)."""
    return df.attrs.get("source_columns", {}).get(name, name)


def fail_at(path: Path, df: pd.DataFrame, mask: np.ndarray, column: str, message: str) -> None:
    """Raise a `CaseError` at the first row where `mask` is true, if any."""
    mask = np.asarray(mask, dtype=bool)
    if mask.any():
        i = _first_bad(mask)
        raise CaseError(path, message.format(value=df[column].iloc[i]),
                        row=int(df[ROW].iloc[i]), column=source_column(df, column))


def read_drawpoints(path: Path, mapping: Mapping[str, str] | None = None, reading: Reading | None = None
                    ) -> pd.DataFrame:
    """Drawpoints: unique ids, plan position and extraction level, optional width and cluster."""
    df = read_table(path, DRAWPOINT_COLUMNS, mapping, what="drawpoints table", reading=reading, table="drawpoints")
    dup = df["id"].duplicated().to_numpy()
    if dup.any():
        i = _first_bad(dup)
        first = int(df[ROW].iloc[int(np.flatnonzero(df["id"].to_numpy() == df["id"].iloc[i])[0])])
        raise CaseError(path, f"drawpoint id '{df['id'].iloc[i]}' repeats the id of row {first}: "
                        "ids must be unique", row=int(df[ROW].iloc[i]), column=source_column(df, "id"))
    if "width" in df:
        fail_at(path, df, df["width"].to_numpy() <= 0, "width", "opening width {value} m: expected > 0")
    return df


def read_schedule(path: Path, mapping: Mapping[str, str] | None = None, reading: Reading | None = None
                  ) -> pd.DataFrame:
    """Draw schedule: shifts >= 0, non-decreasing in the file; tonnes finite and >= 0."""
    df = read_table(path, SCHEDULE_COLUMNS, mapping, what="draw schedule", reading=reading, table="schedule")
    shifts = df["shift"].to_numpy()
    fail_at(path, df, shifts < 0, "shift", "shift {value} is negative: expected an index >= 0")
    back = np.zeros(len(df), bool)
    back[1:] = shifts[1:] < shifts[:-1]
    if back.any():
        i = _first_bad(back)
        raise CaseError(path, f"shift {shifts[i]} comes after shift {shifts[i - 1]}: shifts must be "
                        "non-decreasing down the file", row=int(df[ROW].iloc[i]),
                        column=source_column(df, "shift"))
    tonnes = df["tonnes"].to_numpy()
    fail_at(path, df, ~np.isfinite(tonnes), "tonnes", "tonnes {value} is not finite: expected a number >= 0")
    fail_at(path, df, tonnes < 0, "tonnes", "tonnes {value} is negative: expected >= 0")
    dup = df.duplicated(["shift", "drawpoint"]).to_numpy()
    if dup.any():
        i = _first_bad(dup)
        raise CaseError(path, f"drawpoint '{df['drawpoint'].iloc[i]}' appears twice in shift "
                        f"{shifts[i]}: one row per drawpoint per shift is expected",
                        row=int(df[ROW].iloc[i]), column=source_column(df, "drawpoint"))
    return df


def first_shifts(schedule: pd.DataFrame, n: int) -> pd.DataFrame:
    """The rows of `schedule`'s first `n` shifts (by shift number), index reset."""
    if n < 1:
        raise ValueError(f"{n} shifts: expected a whole number >= 1")
    first = np.sort(schedule["shift"].unique())[:n]
    return schedule[schedule["shift"] <= first[-1]].reset_index(drop=True)


def read_recorded(path: Path, mapping: Mapping[str, str] | None = None, reading: Reading | None = None
                  ) -> pd.DataFrame:
    """Recordings: sparse measured grade / dilution % / tonnes per (shift, drawpoint).

    An empty cell (`""`, `NA`, `nan`, ...) is a value not measured that row. Rows of one
    (shift, drawpoint) are merged, so grade and dilution kept on rows of their own (different
    cadences in one file) read as one record; two different values of one measurement for
    the same (shift, drawpoint) are an error naming the later row."""
    df = read_table(path, RECORDED_COLUMNS, mapping, what="recordings", reading=reading, table="recorded")
    present = [c for c in RECORDED_VALUES if c in df]
    if not present:
        raise CaseError(path, f"the recordings have none of the measured columns {list(RECORDED_VALUES)}; "
                        f"found {[c for c in df.columns if c != ROW]}")
    for c in present:
        fail_at(path, df, np.isinf(df[c].to_numpy(float)), c, c + " {value}: expected a finite number or an empty cell")
    fail_at(path, df, df["shift"].to_numpy() < 0, "shift", "shift {value} is negative: expected an index >= 0")
    if "dilution_pct" in df:
        d = df["dilution_pct"].to_numpy()
        fail_at(path, df, (d < 0) | (d > 100), "dilution_pct", "dilution {value} %: expected 0 to 100" + NEGATIVE_HINT)
    if "grade" in df:
        fail_at(path, df, df["grade"].to_numpy() < 0, "grade", "grade {value}: expected >= 0" + NEGATIVE_HINT)
    if "tonnes" in df:
        fail_at(path, df, df["tonnes"].to_numpy() < 0, "tonnes", "tonnes {value}: expected >= 0" + NEGATIVE_HINT)
    return merge_recordings([(path, df)])


def read_recordings(paths: list[Path], mapping: Mapping[str, str] | None, drawpoint_ids: set[str],
                    reading: Reading | None = None) -> pd.DataFrame:
    """The recordings of one or more files (e.g. assays in one, dilution readings in another),
    each read by `read_recorded`, its drawpoints checked against `drawpoint_ids`, then merged
    (`merge_recordings`)."""
    tables = []
    for p in paths:
        df = read_recorded(p, mapping, reading)
        check_references(p, df, "drawpoint", drawpoint_ids, "drawpoint")
        tables.append((p, df))
    return tables[0][1] if len(tables) == 1 else merge_recordings(tables)


def merge_recordings(tables: list[tuple[Path, pd.DataFrame]]) -> pd.DataFrame:
    """One recordings table from several (each `(path, table)` as `read_recorded` reads it):
    the rows of a (shift, drawpoint) merged, each measurement taken from whichever row has
    it; sorted by shift (stable). Two rows that give one measurement two different values are
    an error naming the file and row of the later."""
    keys = ["shift", "drawpoint"]
    frames = [df.assign(_file=i) for i, (_p, df) in enumerate(tables)]
    df = pd.concat(frames, ignore_index=True) if len(frames) > 1 else frames[0]
    if not df.duplicated(keys).any():
        return df.drop(columns="_file").sort_values("shift", kind="stable").reset_index(drop=True)
    for c in RECORDED_VALUES:
        if c not in df:
            continue
        measured = df.dropna(subset=[c])
        clash = measured.groupby(keys, sort=False)[c].transform("nunique").to_numpy() > 1
        if clash.any():
            later = measured[clash & measured.duplicated(keys).to_numpy()].iloc[0]
            first = measured[(measured["shift"] == later["shift"]) & (measured["drawpoint"] == later["drawpoint"])].iloc[0]
            path = tables[int(later["_file"])][0]
            where = "" if first["_file"] == later["_file"] else f" of {tables[int(first['_file'])][0].name}"
            raise CaseError(path, f"{c} {later[c]:g} for drawpoint '{later['drawpoint']}' in shift {later['shift']} "
                            f"differs from {first[c]:g} in row {int(first[ROW])}{where}: one measurement per "
                            "(shift, drawpoint) is expected", row=int(later[ROW]),
                            column=source_column(tables[int(later["_file"])][1], c))
    merged = df.groupby(keys, sort=False, as_index=False).first()  # the first value each column has
    return merged.drop(columns="_file").sort_values("shift", kind="stable").reset_index(drop=True)


def check_references(path: Path, df: pd.DataFrame, column: str, known: set[str], what: str) -> None:
    """Every value of `df[column]` must be one of `known` (e.g. schedule rows name drawpoints)."""
    unknown = ~df[column].isin(known).to_numpy()
    if unknown.any():
        i = _first_bad(unknown)
        sample = ", ".join(sorted(known)[:6]) + (", ..." if len(known) > 6 else "")
        raise CaseError(path, f"unknown {what} '{df[column].iloc[i]}': expected one of the ids in "
                        f"the drawpoints table ({sample})", row=int(df[ROW].iloc[i]),
                        column=source_column(df, column))
