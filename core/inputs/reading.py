"""How a case's tables are read: date layouts, the time zone, and the units of lengths,
densities and masses. Everything is converted once, at reading, to caveflow's own: metres,
t/m3, tonnes, and dates as ISO 8601 in the case's time zone.

* **Dates** (the schedule's `date` column) are ISO 8601 unless `[tables] date_format` gives
  another layout: a strptime format such as "%d/%m/%Y", or `{ schedule = "%d/%m/%Y" }`. A date that is not in the expected layout is an
  error naming its row and column: `01/02/2024` may be the 1st of February or the 2nd of
  January, and caveflow never guesses.
* **Time zones**: dates that carry an offset (`2024-01-02T08:00-03:00`) are converted to the
  case's `timezone` (an IANA name, e.g. "America/Santiago"), or to UTC when the case names
  none; dates without one are taken as the case's local time (naive when it names none).
  run.json states the time zone.
* **Units** (`[units]`): `length` (x, y, z, widths, `grid.cell_size`), `density` (the
  block model's density column and `grid.default_density`) and `mass` (the schedule's and the
  recordings' tonnes), each any unit of the right dimension that pint knows, with the mining
  spellings `t/m3`, `kg/m3`, `lb/ft3`, `kt` and `short ton` accepted. Other settings keep
  the units their names state (`_m` metres, `_t` tonnes).
"""

from __future__ import annotations

import functools
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np
import pandas as pd

from ..errors import CaseError

UNIT_KINDS = {"length": ("m", "[length]"), "density": ("t/m3", "[mass] / [length] ** 3"), "mass": ("t", "[mass]")}
# mining spellings pint would read otherwise (`kt` is a knot to pint) or not at all (`m3`)
ALIASES = {"t": "tonne", "kt": "kilotonne", "mt": "megatonne", "short ton": "short_ton", "short tons": "short_ton",
           "st": "short_ton", "ton": None, "tons": None}
PLAUSIBLE_DENSITY = (0.5, 6.0)   # t/m3: broken and in-situ rock, air excluded
OFFSET = re.compile(r"\d{2}:\d{2}(?::\d{2}(?:\.\d+)?)?\s*(?:Z|[+-]\d{2}(?::?\d{2})?)$")  # a time, then its offset


@functools.lru_cache(maxsize=1)
def _registry():
    import pint

    return pint.UnitRegistry()


def _pint_name(text: str) -> str:
    t = text.strip()
    low = t.lower()
    if low in ALIASES:
        if ALIASES[low] is None:
            raise ValueError(f"'{t}' is ambiguous (short or long ton?): write 'short ton', 'long_ton' or 't'")
        return ALIASES[low]
    # m3, ft3, cm3 ... as cubes; t/m3 etc.
    t = re.sub(r"\b(m|ft|cm|yd|in)3\b", r"\1**3", t)
    t = re.sub(r"(?<![A-Za-z_])t(?=\s*/)", "tonne", t)
    return t


def unit_factor(text: str, kind: str) -> float:
    """The factor that converts a value in unit `text` to caveflow's unit of `kind`
    (ValueError with a plain message if pint cannot read it or it measures something else)."""
    import pint

    target, dimension = UNIT_KINDS[kind]
    try:
        q = _registry().Quantity(1.0, _pint_name(text))
        return float(q.to(_pint_name(target)).magnitude)
    except pint.errors.DimensionalityError:
        raise ValueError(f"'{text}' is not a unit of {kind} ({dimension})") from None
    except (pint.errors.UndefinedUnitError, AttributeError, TypeError, ValueError) as exc:
        if isinstance(exc, ValueError) and "ambiguous" in str(exc):
            raise
        raise ValueError(f"'{text}' is not a unit caveflow can read (e.g. {target})") from None


@dataclass(frozen=True)
class Reading:
    """The reading rules of one case (see the module docstring)."""

    date_formats: Mapping[str, str | None] = field(default_factory=dict)
    timezone: str | None = None
    units: Mapping[str, str] = field(default_factory=lambda: {k: v[0] for k, v in UNIT_KINDS.items()})
    factors: Mapping[str, float] = field(default_factory=lambda: dict.fromkeys(UNIT_KINDS, 1.0))
    # cells that mean "not measured" in this mine's exports (e.g. "-99"), as written
    missing_values: frozenset[str] = frozenset()

    def date_format(self, table: str) -> str | None:
        return self.date_formats.get(table)

    def factor(self, kind: str) -> float:
        return self.factors[kind]


def reading_of(path: Path, config: Mapping[str, Any]) -> Reading:
    """The `Reading` a case's config asks for, its keys checked (CaseError naming the key)."""
    fmt = config["tables"].get("date_format")
    tables = ("schedule",)
    if fmt is None:
        formats: dict[str, str | None] = {}
    elif isinstance(fmt, str):
        formats = dict.fromkeys(tables, fmt)
    elif isinstance(fmt, dict) and all(k in tables and isinstance(v, str) for k, v in fmt.items()):
        formats = dict(fmt)
    else:
        raise CaseError(path, f"tables.date_format must be a strptime layout such as \"%d/%m/%Y\", or a table of "
                        f"them by table ({', '.join(tables)}); got {fmt!r}", column="tables.date_format")
    tz = config.get("timezone")
    if tz is not None:
        try:
            ZoneInfo(str(tz))
        except (ZoneInfoNotFoundError, ValueError):
            raise CaseError(path, f"timezone {tz!r} is not an IANA time zone name (e.g. \"America/Santiago\", "
                            "\"UTC\")", column="timezone") from None
    units, factors = {}, {}
    given = config.get("units") or {}
    for kind, (default, _) in UNIT_KINDS.items():
        text = given.get(kind, default)
        if not isinstance(text, str):
            raise CaseError(path, f"units.{kind} must name a unit, got {text!r}", column=f"units.{kind}")
        try:
            factors[kind] = unit_factor(text, kind)
        except ValueError as exc:
            raise CaseError(path, f"units.{kind}: {exc}", column=f"units.{kind}") from None
        units[kind] = text
    miss = config["tables"].get("missing_values")
    if miss is None:
        missing: frozenset[str] = frozenset()
    elif isinstance(miss, list) and all(isinstance(v, str | int | float) and not isinstance(v, bool) for v in miss):
        missing = frozenset(_as_written(v) for v in miss)
    else:
        raise CaseError(path, f"tables.missing_values must list the values that mean 'not measured', e.g. "
                        f"[-99] or [\"-99\", \"-\"]; got {miss!r}", column="tables.missing_values")
    return Reading(formats, str(tz) if tz is not None else None, units, factors, missing)


def _as_written(v) -> str:
    """-99, -99.0 and "-99" all as the text a file holds: "-99"."""
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    return str(v).strip()


def parse_dates(path: Path, raw: pd.Series, shown: str, fmt: str | None, tz: str | None) -> pd.Series:
    """A date column: ISO 8601 (or `fmt`), offsets converted to `tz` (else UTC), naive dates
    taken as `tz`'s local time. Empty cells are missing dates; anything else that does not
    parse is a CaseError naming its row and column."""
    text = raw.astype(str).str.strip()
    empty = raw.isna().to_numpy() | text.isin(["", "nan", "NaT", "None"]).to_numpy()
    has_offset = text.str.contains(OFFSET) & ~pd.Series(empty, index=text.index)
    if fmt is None and has_offset.any() and not has_offset[~empty].all():
        i = int(np.flatnonzero((~has_offset.to_numpy()) & ~empty)[0])
        raise CaseError(path, f"'{raw.iloc[i]}' has no time zone offset while other dates in the column have one: "
                        "give every date an offset, or none", row=i + 1, column=shown)
    aware = bool(has_offset.any()) or (fmt is not None and "%z" in fmt)
    kw = {"format": fmt} if fmt is not None else {"format": "ISO8601"}
    values = pd.to_datetime(text.where(~pd.Series(empty, index=text.index)), errors="coerce", utc=aware, **kw)
    bad = values.isna().to_numpy() & ~empty
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        if fmt is None:
            hint = ("dates are read as ISO 8601 (2024-02-01, 2024-02-01T08:00, 2024-02-01T08:00-03:00); for "
                    "another layout set tables.date_format in case.toml, e.g. \"%d/%m/%Y\" for day first: "
                    "caveflow does not guess whether 01/02/2024 is the 1st of February or the 2nd of January")
        else:
            hint = f"expected the layout tables.date_format = {fmt!r}"
        raise CaseError(path, f"'{raw.iloc[i]}' is not a date: {hint}", row=i + 1, column=shown)
    if aware:
        return values.dt.tz_convert(tz or "UTC")
    if tz is not None:
        local = values.dt.tz_localize(tz, ambiguous="NaT", nonexistent="NaT")
        lost = local.isna().to_numpy() & ~values.isna().to_numpy()
        if lost.any():
            i = int(np.flatnonzero(lost)[0])
            raise CaseError(path, f"'{raw.iloc[i]}' does not name one instant in {tz} (a daylight-saving "
                            "change); write it with its offset", row=i + 1, column=shown)
        return local
    return values


def density_problem(given: float, reading: Reading) -> str | None:
    """None if `given` (in the case's density unit) is a plausible rock density; else what is
    wrong with it, and the unit it may be in ("125 t/m3 is 125 t/m3, not a rock density
    (0.5-6 t/m3): is this lb/ft3? set units.density = ...")."""
    lo, hi = PLAUSIBLE_DENSITY
    t_m3 = given * reading.factor("density")
    if lo <= t_m3 <= hi:
        return None
    return (f"{given:g} {reading.units['density']} is {t_m3:g} t/m3, not a rock density ({lo:g}-{hi:g} t/m3)"
            + density_hint(given, reading))


def density_hint(given: float, reading: Reading) -> str:
    """", is this lb/ft3? set units.density" when `given` is plausible in another unit."""
    lo, hi = PLAUSIBLE_DENSITY
    for unit in ("lb/ft3", "kg/m3", "t/m3"):
        if unit != reading.units["density"] and lo <= given * unit_factor(unit, "density") <= hi:
            return f": is this {unit}? set units.density = \"{unit}\""
    return ""
