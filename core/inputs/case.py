"""A case: its `case.toml`, resolved against defaults, and its validated tables.

`load_case(path)` reads the TOML, rejects unknown keys (a typo must not silently fall back to
a default), reads and validates the tables through `tables`, infers the grid through `grid`,
and checks references across tables (schedule rows naming drawpoints, drawpoints inside the
block model, dilution materials present in it). Every problem is a `CaseError` naming the
file, row and column. `Case.config` is the resolved configuration that `run.json` records.

The keys of `case.toml` (all optional except `[tables]`)::

    name, description, seed
    dilution_materials = ["waste"]         # materials that count as dilution
    [tables]      block_model, drawpoints, schedule, recorded   (relative paths; recorded may be a list)
    [columns.block_model]  x = "XC", grade = "CU", ...           (contract name = file column)
    [grid]        cell_size = [dx, dy, dz] (m), default_density (t/m3)
    [flow]        n (exponent of the climb weights), drawpoint_width (m), influence_radius (m)
    [shifts]      hours (length of a shift, for time stamps when the schedule has no date)
    [dilution_entry]  threshold_pct, window_shifts
    [shut_off]    cutoff_grade, dilution_limit_pct, max_pct_column, window_shifts, min_pct_column,
                  economic (true: shut when the shift's value is negative), tolerance_shifts
    [economics]   metal_price ($/t of metal), metallurgical_recovery (0-1), cost_per_t ($/t drawn),
                  metal_per_grade_unit (t of metal per t of rock per unit of grade: 0.01 for %)
    [draw_control] mode = "scheduled" | "even" | "target", max_rate_factor, height_tolerance_m,
                  target_t_per_shift, neighbour_radius_m   (see draw_control)
    [rules.NAME]  enabled = true/false, and the rule's parameters
"""

from __future__ import annotations

import copy
import json
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..errors import CaseError
from ..model.grid import AIR_MATERIAL, SOLID_MATERIAL, GridGeometry
from .block_model import BlockModel, Rotation, read_block_model
from .periods import check_schedule_config, expand_periods
from .reading import Reading, density_problem, reading_of
from .regularise import regularised
from .tables import (
    ROW,
    check_references,
    read_drawpoints,
    read_recordings,
    read_schedule,
    source_column,
)

DEFAULTS: dict[str, Any] = {
    "name": "",
    "description": "",
    "seed": 0,
    "timezone": None,
    "dilution_materials": [],
    "tables": {"block_model": None, "drawpoints": None, "schedule": None, "recorded": None, "date_format": None,
               "missing_values": None},
    "units": {"length": "m", "density": "t/m3", "mass": "t"},
    "columns": {"block_model": {}, "drawpoints": {}, "schedule": {}, "recorded": {}},
    "grid": {"cell_size": None, "default_density": 2.0, "fill_missing": None, "origin": None, "rotation_deg": None,
             "regularise": False, "lower_corner": None},
    "flow": {"n": 2.0, "drawpoint_width": None, "influence_radius": None},
    "shifts": {"hours": 8.0},
    "schedule": {"period": "shift", "shifts_per_day": None, "profile": None},
    "dilution_entry": {"threshold_pct": 10.0, "window_shifts": 1},
    "shut_off": {"cutoff_grade": None, "dilution_limit_pct": None, "max_pct_column": None,
                 "window_shifts": 1, "min_pct_column": 0.0, "economic": False, "tolerance_shifts": 1},
    "economics": {"metal_price": 8000.0, "metallurgical_recovery": 0.85, "cost_per_t": 25.0,
                  "metal_per_grade_unit": 0.01},
    "draw_control": {"mode": "scheduled", "max_rate_factor": 2.0, "height_tolerance_m": 2.0,
                     "target_t_per_shift": None, "neighbour_radius_m": None},
    "rules": {},
}
REQUIRED_TABLES = ("block_model", "drawpoints", "schedule")


@dataclass
class Case:
    """A validated case: configuration, tables (contract column names) and grid geometry."""

    path: Path
    config: dict[str, Any]
    block_model: BlockModel  # the in-situ fields on the grid (read in chunks, see block_model)
    drawpoints: pd.DataFrame
    schedule: pd.DataFrame
    recorded: pd.DataFrame | None

    @property
    def geometry(self) -> GridGeometry:
        return self.block_model.geometry

    @property
    def folder(self) -> Path:
        return self.path.parent

    @property
    def name(self) -> str:
        return self.config["name"] or self.folder.name

    @classmethod
    def from_frames(cls, *, block_model: pd.DataFrame, drawpoints: pd.DataFrame, schedule: pd.DataFrame,
                    recorded: pd.DataFrame | None = None, config: Mapping[str, Any] | None = None,
                    folder: str | Path | None = None) -> Case:
        """A case from DataFrames in memory (the contract's columns) and a configuration
        (case.toml's keys as nested dicts, e.g. {"rules": {"arching": {"threshold": 4}}}),
        read and checked exactly as a case on disk: the tables are written as Parquet, with a
        case.toml, into `folder` (default: a new temporary folder, which the case then names;
        ensembles and diagnoses replay it from there)."""
        import tempfile

        where = Path(folder) if folder is not None else Path(tempfile.mkdtemp(prefix="caveflow-case-"))
        where.mkdir(parents=True, exist_ok=True)
        tables = {"block_model": block_model, "drawpoints": drawpoints, "schedule": schedule}
        if recorded is not None:
            tables["recorded"] = recorded
        given = copy.deepcopy(dict(config or {}))
        given.setdefault("tables", {})
        for name, df in tables.items():
            df.drop(columns=[ROW], errors="ignore").to_parquet(where / f"{name}.parquet", index=False)
            given["tables"][name] = f"{name}.parquet"
        (where / "case.toml").write_text(toml_text(given))
        return load_case(where)


FREE_FORM = ("columns", "rules")  # checked later: by the table readers and by the rule registry


def _merge(path: Path, given: Mapping[str, Any]) -> dict[str, Any]:
    """`DEFAULTS` updated with `given`; an unknown key anywhere but under FREE_FORM is an error."""
    out = copy.deepcopy(DEFAULTS)
    for key, value in given.items():
        if key not in DEFAULTS:
            raise CaseError(path, f"unknown key '{key}'; known keys: {sorted(DEFAULTS)}", column=key)
        if not isinstance(DEFAULTS[key], dict):
            out[key] = value
            continue
        if not isinstance(value, dict):
            raise CaseError(path, f"'{key}' must be a table ([{key}])", column=key)
        for sub, v in value.items():
            if key != "rules" and sub not in DEFAULTS[key]:
                raise CaseError(path, f"unknown key '{key}.{sub}'; known keys of [{key}]: "
                                f"{sorted(DEFAULTS[key])}", column=f"{key}.{sub}")
            if key in FREE_FORM and not isinstance(v, dict):
                raise CaseError(path, f"'{key}.{sub}' must be a table ([{key}.{sub}])",
                                column=f"{key}.{sub}")
            out[key][sub] = dict(v) if key in FREE_FORM else v
    return out


def apply_overrides(path: Path, raw: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply `section.key=value` overrides (TOML values; `none` unsets an optional key) from the
    command line to the raw TOML."""
    raw = copy.deepcopy(raw)
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise CaseError(path, f"override '{item}' must look like section.key=value")
        try:
            parsed = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            parsed = None if value.strip() == "none" else value.strip()  # none: unset an optional key
        node = raw
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise CaseError(path, f"override '{item}': '{p}' is not a table")
        node[parts[-1]] = parsed
    return raw


def resolve_config(path: Path, raw: Mapping[str, Any]) -> dict[str, Any]:
    """Merge the TOML with `DEFAULTS`, checking keys and value types."""
    config = _merge(path, raw)
    for key in REQUIRED_TABLES:
        if not config["tables"].get(key):
            raise CaseError(path, f"[tables] must name the {key} file, e.g. {key} = \"{key}.csv\"",
                            column=f"tables.{key}")
    for key in REQUIRED_TABLES:
        if not isinstance(config["tables"][key], str):
            raise CaseError(path, f"tables.{key} must name one file, got {config['tables'][key]!r}",
                            column=f"tables.{key}")
    rec = config["tables"]["recorded"]
    if rec is not None and not (isinstance(rec, str) or (isinstance(rec, list) and rec
                                                         and all(isinstance(n, str) and n for n in rec))):
        raise CaseError(path, f"tables.recorded must name a file or a list of files, got {rec!r}",
                        column="tables.recorded")

    def number(section: str, key: str, lo: float | None = None, hi: float | None = None,
               optional: bool = False, integer: bool = False) -> None:
        v = config[section][key]
        if v is None and optional:
            return
        if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
            raise CaseError(path, f"{section}.{key} must be a number, got {v!r}", column=f"{section}.{key}")
        if integer and v != int(v):
            raise CaseError(path, f"{section}.{key} must be a whole number, got {v!r}",
                            column=f"{section}.{key}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise CaseError(path, f"{section}.{key} = {v} is outside [{lo}, {hi}]", column=f"{section}.{key}")

    number("grid", "default_density", 0, None)
    if not isinstance(config["grid"]["regularise"], bool):
        raise CaseError(path, f"grid.regularise must be true or false, got {config['grid']['regularise']!r}",
                        column="grid.regularise")
    lc = config["grid"]["lower_corner"]
    if lc is not None and not (isinstance(lc, list) and len(lc) == 3 and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in lc)):
        raise CaseError(path, f"grid.lower_corner must be [x, y, z], got {lc!r}", column="grid.lower_corner")
    fill = config["grid"]["fill_missing"]
    if fill is not None and (not isinstance(fill, str) or not fill.strip()):
        raise CaseError(path, f"grid.fill_missing must name a material (e.g. \"air\"), got {fill!r}",
                        column="grid.fill_missing")
    number("flow", "n", 0, 50)
    number("flow", "drawpoint_width", 0.01, 1e4, optional=True)
    number("flow", "influence_radius", 0.01, 1e6, optional=True)
    number("shifts", "hours", 0.01, 1e4)
    check_schedule_config(path, config)
    number("dilution_entry", "threshold_pct", 0, 100)
    number("dilution_entry", "window_shifts", 1, 1e6, integer=True)
    number("shut_off", "cutoff_grade", 0, None, optional=True)
    number("shut_off", "dilution_limit_pct", 0, 100, optional=True)
    number("shut_off", "max_pct_column", 0, None, optional=True)
    number("shut_off", "window_shifts", 1, 1e6, integer=True)
    number("shut_off", "min_pct_column", 0, None)
    number("shut_off", "tolerance_shifts", 1, 1e6, integer=True)
    if not isinstance(config["shut_off"]["economic"], bool):
        raise CaseError(path, f"shut_off.economic must be true or false, got {config['shut_off']['economic']!r}",
                        column="shut_off.economic")
    number("economics", "metal_price", 0, None)
    number("economics", "metallurgical_recovery", 0, 1)
    number("economics", "cost_per_t", 0, None)
    number("economics", "metal_per_grade_unit", 0, None)
    modes = ("scheduled", "even", "target")
    if config["draw_control"]["mode"] not in modes:
        raise CaseError(path, f"draw_control.mode = {config['draw_control']['mode']!r}; expected one of {list(modes)}",
                        column="draw_control.mode")
    number("draw_control", "max_rate_factor", 1, 1e3)
    number("draw_control", "height_tolerance_m", 0.01, 1e4)
    number("draw_control", "target_t_per_shift", 0, None, optional=True)
    number("draw_control", "neighbour_radius_m", 0.01, 1e5, optional=True)
    cs = config["grid"]["cell_size"]
    if cs is not None and (not isinstance(cs, list) or len(cs) != 3
                           or not all(isinstance(c, int | float) and c > 0 for c in cs)):
        raise CaseError(path, f"grid.cell_size must be [dx, dy, dz] in metres, got {cs!r}",
                        column="grid.cell_size")
    if not isinstance(config["seed"], int) or isinstance(config["seed"], bool) or config["seed"] < 0:
        raise CaseError(path, f"seed must be a whole number >= 0, got {config['seed']!r}", column="seed")
    dm = config["dilution_materials"]
    if not isinstance(dm, list) or not all(isinstance(m, str) for m in dm):
        raise CaseError(path, f"dilution_materials must be a list of material names, got {dm!r}",
                        column="dilution_materials")
    return config


def find_case_file(path: str | Path) -> Path:
    p = Path(path)
    if p.is_dir():
        p = p / "case.toml"
    if not p.exists():
        raise CaseError(p, "no case here: expected a case folder holding case.toml, or the case.toml itself")
    return p


def read_config(path: str | Path, overrides: list[str] | None = None) -> tuple[Path, dict[str, Any]]:
    """The case file at `path` (a folder or its case.toml) and its configuration: read, with
    `overrides` applied, resolved and validated. No table is read."""
    toml_path = find_case_file(path)
    try:
        raw = tomllib.loads(toml_path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise CaseError(toml_path, f"not valid TOML: {exc}") from exc
    raw = apply_overrides(toml_path, raw, overrides or [])
    return toml_path, resolve_config(toml_path, raw)


# the parts of a configuration that the tables are read with: where two configurations agree
# on these, their tables are the same (`CaseTables.key`)
TABLE_INPUTS = ("tables", "columns", "units", "timezone", "schedule", "shifts")
GRID_TABLE_INPUTS = ("cell_size", "default_density", "fill_missing", "origin", "rotation_deg", "regularise",
                     "lower_corner")


@dataclass
class CaseTables:
    """A case's tables, read and checked against each other: what a configuration's flow and
    rule settings do not change, so a worker replaying many configurations of one case reads
    them once (`executor._load`)."""

    block_model: BlockModel
    drawpoints: pd.DataFrame
    schedule: pd.DataFrame
    recorded: pd.DataFrame | None

    @staticmethod
    def key(toml_path: Path, config: dict[str, Any]) -> str:
        """What the tables depend on: the configuration's table inputs and each named file's
        size and modification time (so an edited file is read again)."""
        files = {}
        for name in sorted(k for k in config["tables"] if k not in ("date_format", "missing_values")):
            named = config["tables"][name]
            for i, n in enumerate(named if isinstance(named, list) else [named]):
                f = toml_path.parent / str(n)
                files[f"{name}.{i}"] = (str(f), *((st.st_size, st.st_mtime_ns)
                                                  if (st := f.stat() if f.is_file() else None) else ()))
        inputs = {k: config[k] for k in TABLE_INPUTS} | {k: config["grid"][k] for k in GRID_TABLE_INPUTS}
        return json.dumps([str(toml_path), inputs, files], sort_keys=True, default=str)


def read_tables(toml_path: Path, config: dict[str, Any]) -> CaseTables:
    """Read the tables `config` names (relative to the case file) and check them against each
    other: drawpoints inside the block model, schedule and recordings naming known drawpoints
    (the dilution materials are checked by `assemble_case`, as they are configuration)."""
    folder = toml_path.parent
    cols = config["columns"]
    reading = reading_of(toml_path, config)
    length, density = reading.factor("length"), reading.factor("density")
    bm_path = folder / config["tables"]["block_model"]
    cell_size = tuple(c * length for c in config["grid"]["cell_size"]) if config["grid"]["cell_size"] else None
    default_density = check_density(toml_path, reading, "grid.default_density", config["grid"]["default_density"])
    rotation = rotation_of(toml_path, config, length)
    grid = config["grid"]
    if grid["regularise"]:
        if cell_size is None:
            raise CaseError(toml_path, "grid.regularise needs grid.cell_size, the parent cells [dx, dy, dz]",
                            column="grid.cell_size")
        if rotation is not None:
            raise CaseError(toml_path, "grid.regularise and grid.rotation_deg together are not supported yet",
                            column="grid.regularise")
        table = regularised(bm_path, cols["block_model"], cell_size, grid["lower_corner"], length, density,
                            default_density)
        mapping = {}
        bm = read_block_model(bm_path, mapping, cell_size, default_density, fill_missing=grid["fill_missing"],
                              table=table)
    else:
        bm = read_block_model(bm_path, cols["block_model"], cell_size, default_density, reading=reading,
                              fill_missing=grid["fill_missing"], rotation=rotation)

    dp_path = folder / config["tables"]["drawpoints"]
    dps = read_drawpoints(dp_path, cols["drawpoints"], reading)
    if rotation is not None:  # given in the mine's coordinates, as the block model
        dps["x_mine"], dps["y_mine"] = dps["x"], dps["y"]
        dps["x"], dps["y"] = rotation.to_model(dps["x"].to_numpy(), dps["y"].to_numpy())
    check_drawpoints_inside(dp_path, dps, bm.geometry)

    sched_path = folder / config["tables"]["schedule"]
    schedule = expand_periods(sched_path, read_schedule(sched_path, cols["schedule"], reading), config)
    check_references(sched_path, schedule, "drawpoint", set(dps["id"]), "drawpoint")

    recorded = None
    if config["tables"].get("recorded"):
        named = config["tables"]["recorded"]
        recorded = read_recordings([folder / str(n) for n in (named if isinstance(named, list) else [named])],
                                   cols["recorded"], set(dps["id"]), reading)
    # the tables' row numbers served the checks' messages; a case holds the contract's columns only
    dps, schedule = (df.drop(columns=[ROW], errors="ignore") for df in (dps, schedule))
    if recorded is not None:
        recorded = recorded.drop(columns=[ROW], errors="ignore")
    return CaseTables(bm, dps, schedule, recorded)


def rotation_of(path: Path, config: dict[str, Any], length: float) -> Rotation | None:
    """The block model's turn from the mine's coordinates (`grid.origin` in the case's length
    unit, `grid.rotation_deg`), or None when the case gives neither."""
    origin, deg = config["grid"]["origin"], config["grid"]["rotation_deg"]
    if origin is None and deg is None:
        return None
    if deg is None or isinstance(deg, bool) or not isinstance(deg, int | float):
        raise CaseError(path, f"grid.rotation_deg must be a number of degrees, got {deg!r}", column="grid.rotation_deg")
    origin = origin if origin is not None else [0.0, 0.0]
    if not (isinstance(origin, list) and len(origin) == 2 and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in origin)):
        raise CaseError(path, f"grid.origin must be [x, y], the point the model turns about, got {origin!r}",
                        column="grid.origin")
    return Rotation((float(origin[0]) * length, float(origin[1]) * length), float(deg))


def toml_text(config: Mapping[str, Any]) -> str:
    """case.toml's text for nested dicts of numbers, text, booleans and lists of them."""
    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list | tuple):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{json.dumps(str(k))} = {value(x)}" for k, x in v.items()) + "}"
        raise ValueError(f"cannot write {v!r} to case.toml")

    lines: list[str] = []

    def section(prefix: str, d: Mapping[str, Any]) -> None:
        # a nested dict is a [section] of its own; inline tables only inside lists
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        tables = {k: v for k, v in d.items() if isinstance(v, dict)}
        if prefix and scalars:
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            if v is not None:
                lines.append(f"{k} = {value(v)}")
        for k, v in tables.items():
            section(f"{prefix}.{k}" if prefix else k, v)

    section("", config)
    return "\n".join(lines) + "\n"


def check_density(path: Path, reading: Reading, key: str, given: float) -> float:
    """`given` (in the case's density unit) in t/m3 if it is a plausible rock density, else a
    CaseError naming `key`, with a hint at the unit the number may be in."""
    problem = density_problem(given, reading)
    if problem:
        raise CaseError(path, f"{key} = {problem}", column=key)
    return given * reading.factor("density")


def check_dilution_materials(toml_path: Path, config: dict[str, Any], bm: BlockModel) -> None:
    """Every dilution material occurs in the block model and is a material, not a cell state."""
    materials = set(bm.materials)
    for m in config["dilution_materials"]:
        if m not in materials:
            raise CaseError(toml_path, f"dilution material '{m}' does not occur in the block model "
                            f"(its materials: {sorted(materials)})", column="dilution_materials")
        if m in (AIR_MATERIAL, SOLID_MATERIAL):
            raise CaseError(toml_path, f"'{m}' is a cell state, not a dilution material",
                            column="dilution_materials")


def assemble_case(toml_path: Path, config: dict[str, Any], tables: CaseTables) -> Case:
    """The case of `config` on `tables` (read with the same table inputs, `CaseTables.key`)."""
    check_dilution_materials(toml_path, config, tables.block_model)
    return Case(toml_path, config, tables.block_model, tables.drawpoints, tables.schedule, tables.recorded)


def load_case(path: str | Path, overrides: list[str] | None = None) -> Case:
    """Read, resolve and validate the case at `path` (a folder or its case.toml)."""
    toml_path, config = read_config(path, overrides)
    return assemble_case(toml_path, config, read_tables(toml_path, config))


def check_drawpoints_inside(path: Path, dps: pd.DataFrame, geometry: GridGeometry) -> None:
    """Each drawpoint's centre lies in the block model's plan extent, its level within its height."""
    for axis, name in enumerate("xyz"):
        lo, hi = geometry.lower_edge(axis), geometry.upper_edge(axis)
        v = dps[name].to_numpy(float)
        tol = 1e-6 * geometry.cell_size[axis]
        outside = (v < lo - tol) | (v > hi - (geometry.cell_size[axis] if axis == 2 else 0) + tol)
        if outside.any():
            r = int(np.flatnonzero(outside)[0])
            span = f"[{lo:g}, {hi:g}]" if axis < 2 else f"[{lo:g}, {hi - geometry.cell_size[2]:g}] (the " \
                   "extraction level is the bottom of a cell)"
            raise CaseError(path, f"drawpoint '{dps['id'].iloc[r]}' at {name} = {v[r]:g} is outside the "
                            f"block model, which spans {name} in {span}",
                            row=int(dps[ROW].iloc[r]), column=source_column(dps, name))
