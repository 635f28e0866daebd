"""Writing a run's outputs (`draw.parquet`, `events.parquet`, `events.mcap`, `run.json`,
`drawpoints.parquet`, and FlowSim's mixing chart and recovery curves: `mixing.parquet`,
`recovery.parquet`, `recovery_curve.parquet`, see `recovery`, drawn as `mixing.png` and
`recovery.png`, see `charts`).

Files are written into a fresh folder beside the output folder and moved into it only when
all are complete, so a failed run leaves earlier outputs untouched. Parquet files are built
from explicit Arrow schemas without pandas metadata, so the same seed gives the same bytes.
The MCAP file carries the draw records on channel ``/draw`` (one message per shift holding
that shift's records) and each event kind on ``/events/<kind>``, all JSON with JSON-schema
schemas; log time is the shift's date when the
schedule has one, else shift x shift length from the Unix epoch.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from mcap.writer import Writer

from ..analysis.recovery import achieved_recovery, mixing_and_recovery
from ..errors import CaseError
from ..plugin.context import RunResult


def _unit(name: str, unit: str) -> pa.Field:
    return pa.field(name, pa.float64(), metadata={"unit": unit})


# every output is in caveflow's units whatever the case's [units]: tonnes, metres, t/m3, %
# (each float column's field metadata names its unit; the schema's says so once)
UNITS_NOTE = {b"caveflow.units": b"SI: tonnes (t), metres (m), t/m3; percentages as %; grade in the block model's units"}
DRAW_SCHEMA = pa.schema([
    ("shift", pa.int64()), ("drawpoint", pa.string()), _unit("tonnes", "t"),
    _unit("grade", "block model grade"), _unit("dilution_pct", "%"), _unit("cum_tonnes", "t"),
    _unit("pct_column", "%"), ("status", pa.string()), _unit("scheduled_tonnes", "t"), _unit("hod_m", "m"),
])
EVENT_SCHEMA = pa.schema([
    ("shift", pa.int64()), ("drawpoint", pa.string()), ("kind", pa.string()),
    ("value", pa.float64()), ("detail", pa.string()),
])
_JSON_TYPES = {pa.int64(): "integer", pa.float64(): "number", pa.string(): "string"}
PACKAGES = ("caveflow", "numpy", "numba", "pandas", "pyarrow", "mcap", "pluggy", "tqdm")


def _json_schema(title: str, schema: pa.Schema) -> bytes:
    props = {f.name: {"type": [_JSON_TYPES[f.type], "null"] if f.type == pa.float64()
                      else _JSON_TYPES[f.type]} for f in schema}
    return json.dumps({"title": title, "type": "object", "properties": props,
                       "required": [f.name for f in schema]}).encode()


def _arrow(df: pd.DataFrame, schema: pa.Schema) -> pa.Table:
    return pa.Table.from_pandas(df[schema.names], schema=schema, preserve_index=False) \
        .replace_schema_metadata(UNITS_NOTE)


def _plain_strings(table: pa.Table) -> pa.Table:
    """Text columns as Arrow `string` (pandas 3 hands pyarrow `large_string`): every output's
    ids are one type, so tables join in pyarrow, pandas and DuckDB alike."""
    schema = pa.schema([pa.field(f.name, pa.string(), metadata=f.metadata) if pa.types.is_large_string(f.type) else f
                        for f in table.schema], metadata=table.schema.metadata)
    return table.cast(schema) if schema != table.schema else table


def write_parquet(df: pd.DataFrame, schema: pa.Schema | None, path: Path) -> None:
    """Write `df` (columns as in `schema`, or as they are when it is None) without pandas
    metadata, text as Arrow `string`."""
    table = (_arrow(df, schema) if schema is not None
             else pa.Table.from_pandas(df, preserve_index=False).replace_schema_metadata(UNITS_NOTE))
    pq.write_table(_plain_strings(table), path, compression="zstd")


def _log_times(result: RunResult, shifts: np.ndarray) -> np.ndarray:
    draw = result.draw
    hours = result.context.config["shifts"]["hours"]
    ns = shifts.astype(np.int64) * int(hours * 3600e9)
    if "date" in draw:
        dates = draw.groupby("shift")["date"].first()
        if getattr(dates.dtype, "tz", None) is not None:  # log times are UTC instants
            dates = dates.dt.tz_convert("UTC").dt.tz_localize(None)
        known = pd.Series(shifts).map(dates)
        ok = known.notna().to_numpy()
        # explicit ns: pandas 3 parses dates at microsecond resolution by default
        as_ns = pd.to_datetime(known).to_numpy().astype("datetime64[ns]").astype(np.int64)
        ns = np.where(ok, as_ns, ns)
    return ns


def _json_lines(df: pd.DataFrame) -> list[str]:
    """One JSON object per row (pandas' C writer; NaN becomes null)."""
    if len(df) == 0:
        return []
    return df.to_json(orient="records", lines=True, double_precision=10).rstrip("\n").split("\n")


ROWS_PER_BATCH = 500_000  # rows formatted at once (Arrow strings have 32-bit offsets)
_CONTROL = r"[\x00-\x1f]"


def _json_objects(table: pa.Table) -> tuple[np.ndarray, bytes] | None:
    """Every row of `table` as a JSON object followed by a comma, in one buffer: (offsets of
    the rows, bytes). Arrow's kernels format the numbers (the shortest text that reads back
    to the same double); NaN, infinities and nulls become null. None when a string holds a
    control character (the caller falls back to pandas' writer, which escapes them)."""
    parts: list[Any] = []
    for n, name in enumerate(table.column_names):
        a = table.column(name)
        parts.append(pa.scalar(("{" if n == 0 else ",") + json.dumps(name) + ":"))
        if pa.types.is_floating(a.type):
            filled = pc.fill_null(a, float("nan"))
            text = pc.if_else(pc.is_finite(filled), pc.cast(filled, pa.string()), pa.scalar("null"))
        elif pa.types.is_integer(a.type):
            text = pc.cast(a, pa.string())
        else:
            a = pc.cast(a, pa.string())
            if pc.any(pc.match_substring_regex(a, _CONTROL)).as_py():
                return None
            escaped = pc.replace_substring(pc.replace_substring(a, "\\", "\\\\"), '"', '\\"')
            text = pc.binary_join_element_wise(pa.scalar('"'), escaped, pa.scalar('"'), pa.scalar(""))
        parts.append(pc.if_else(pc.is_null(a), pa.scalar("null"), text) if a.null_count else text)
    parts.append(pa.scalar("},"))
    rows = pc.binary_join_element_wise(*parts, pa.scalar("")).combine_chunks()  # one StringArray
    offsets = np.frombuffer(rows.buffers()[1], np.int32)[rows.offset:rows.offset + len(rows) + 1]
    data = rows.buffers()[2]
    return offsets.astype(np.int64), (data.to_pybytes() if data is not None else b"")


def _draw_messages(draw: pd.DataFrame) -> list[tuple[int, bytes]]:
    """(shift, message) per shift of the shift-sorted draw table: `{"shift": S, "records": [...]}`."""
    shifts = draw["shift"].to_numpy()
    if not len(shifts):
        return []
    starts = np.concatenate([[0], np.flatnonzero(np.diff(shifts)) + 1])
    ends = np.append(starts[1:], len(shifts))
    out: list[tuple[int, bytes]] = []
    g = 0
    while g < len(starts):  # whole shifts, about ROWS_PER_BATCH rows at a time
        last = max(g, int(np.searchsorted(ends, starts[g] + ROWS_PER_BATCH, side="right")) - 1)
        a0, b0 = int(starts[g]), int(ends[last])
        formatted = _json_objects(_arrow(draw.iloc[a0:b0], DRAW_SCHEMA))
        if formatted is None:
            lines = _json_lines(draw.iloc[a0:b0])
            for a, b in zip(starts[g:last + 1], ends[g:last + 1], strict=True):
                out.append((int(shifts[a]), f'{{"shift":{int(shifts[a])},"records":[{",".join(lines[a - a0:b - a0])}]}}'
                            .encode()))
        else:
            offsets, data = formatted
            for a, b in zip(starts[g:last + 1], ends[g:last + 1], strict=True):
                body = data[offsets[a - a0]:offsets[b - a0] - 1]  # without the last comma
                out.append((int(shifts[a]), b'{"shift":%d,"records":[%s]}' % (int(shifts[a]), body)))
        g = last + 1
    return out


def write_mcap(result: RunResult, path: Path) -> None:
    """Draw records batched one message per shift on ``/draw`` (schema `caveflow.DrawShift`:
    the shift and its `records`, each a `caveflow.DrawRecord`), events one message each on
    ``/events/<kind>`` (`caveflow.Event`). A multi-year panel cave has millions of draw
    records; a message per shift keeps the file quick to write and to play back."""
    draw, events = result.draw, result.events
    draw = draw[DRAW_SCHEMA.names]
    events = events[EVENT_SCHEMA.names]
    record_schema = json.loads(_json_schema("DrawRecord", DRAW_SCHEMA))
    shift_schema = json.dumps({"title": "DrawShift", "type": "object",
                               "properties": {"shift": {"type": "integer"},
                                              "records": {"type": "array", "items": record_schema}},
                               "required": ["shift", "records"]}).encode()
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="caveflow")
        draw_schema = w.register_schema("caveflow.DrawShift", "jsonschema", shift_schema)
        w.register_schema("caveflow.DrawRecord", "jsonschema", _json_schema("DrawRecord", DRAW_SCHEMA))
        event_schema = w.register_schema("caveflow.Event", "jsonschema", _json_schema("Event", EVENT_SCHEMA))
        draw_ch = w.register_channel("/draw", "json", draw_schema)
        kinds = sorted(events["kind"].unique())
        ev_ch = {k: w.register_channel(f"/events/{k}", "json", event_schema) for k in kinds}
        messages: list[tuple[int, int, int, bytes]] = []
        order = np.argsort(draw["shift"].to_numpy(), kind="stable")
        per_shift = _draw_messages(draw.iloc[order])
        times = _log_times(result, np.array([s for s, _ in per_shift], np.int64))
        for (_, body), t in zip(per_shift, times, strict=True):
            messages.append((int(t), 0, draw_ch, body))
        ev_times = _log_times(result, events["shift"].to_numpy())
        for kind, line, t in zip(events["kind"], _json_lines(events), ev_times, strict=True):
            messages.append((int(t), 1, ev_ch[kind], line.encode()))
        messages.sort(key=lambda m: (m[0], m[1]))
        for seq, (t, _, ch, data) in enumerate(messages):
            w.add_message(ch, log_time=t, data=data, publish_time=t, sequence=seq)
        w.finish()


def _date_tz(result: RunResult):
    """The time zone of the schedule's dates, if they carry one."""
    return getattr(result.draw["date"].dtype, "tz", None) if "date" in result.draw else None


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for p in PACKAGES:
        try:
            out[p] = version(p)
        except PackageNotFoundError:
            out[p] = "not installed"
    return out


def run_record(result: RunResult, argv: list[str] | None = None) -> dict[str, Any]:
    ctx = result.context
    g = ctx.grid.geometry
    return {
        "case": str(ctx.case.path),
        "command": argv if argv is not None else sys.argv,
        "seed": ctx.seed,
        "config": ctx.config,
        "grid": {"origin_m": g.origin, "cell_size_m": g.cell_size, "shape": g.shape, "cells": g.n_cells},
        # the case's tables were converted from these at reading; every output is in t, m, t/m3
        "units": {"input": dict(ctx.config["units"]), "outputs": {"length": "m", "density": "t/m3", "mass": "t"}},
        "timezone": ctx.config.get("timezone") or (str(tz) if (tz := _date_tz(result)) else None),
        "drawpoints": len(ctx.footprint.ids),
        "shifts": int(result.draw["shift"].nunique()),
        "rules": result.rules,
        "versions": package_versions(),
        "wall_time_s": round(result.wall_s, 3),
        "void_steps": int(result.void_steps),
        "timing_s": {k: round(v, 3) for k, v in result.timing.items()},
        "kernel": result.kernel,
    }


def drawpoint_table(result: RunResult) -> pd.DataFrame:
    """The drawpoints as the run laid them: id, cluster, x, y, z (m) and opening width (m, after
    any brow wear), so a run's outputs can be viewed without its case (`caveflow view`)."""
    fp = result.context.footprint
    dps = result.context.case.drawpoints.assign(id=lambda d: d["id"].astype(str)).set_index("id").loc[fp.ids]
    return pd.DataFrame({"id": fp.ids, "cluster": fp.clusters, "x": dps["x"].to_numpy(float),
                         "y": dps["y"].to_numpy(float), "z": dps["z"].to_numpy(float),
                         "width": np.asarray(fp.width, float)})


def write_charts(result: RunResult, tables: dict[str, pd.DataFrame], folder: Path) -> None:
    """`mixing.png` and `recovery.png` (FlowSim Figs. 7 and 8, `charts`); the recovery chart marks
    where the drawn grade falls below the case's cut-off, when it has one and the run drew past it."""
    from ..analysis.recovery import recovery_at_cutoff
    from .charts import mixing_chart, recovery_chart, save

    name = result.context.case.name
    save(mixing_chart(tables["mixing"], f"{name}: mixing chart (FlowSim Fig. 7)"), folder / "mixing.png")
    cutoff = (result.context.config.get("shut_off") or {}).get("cutoff_grade")
    height = None
    if cutoff:
        try:
            height = recovery_at_cutoff(tables["recovery_curve"], float(cutoff)).height_m
        except ValueError:
            pass  # the run never drew below the cut-off: no mark
    save(recovery_chart(tables["recovery"], tables["recovery_curve"], height,
                        f"{name}: recovery curves (FlowSim Fig. 8)"), folder / "recovery.png")


def write_outputs(result: RunResult, out_dir: str | Path, argv: list[str] | None = None,
                  plugin_problems: list[str] | None = None, extra=None,
                  record_extra: dict[str, Any] | None = None) -> Path:
    """Write all outputs into `out_dir`, replacing earlier ones only once all are written;
    `extra(folder)`, when given, writes more files into the same folder first, and
    `record_extra` adds keys to run.json.

    Each file is written whole in a work folder beside `out_dir`, then moved in by rename:
    the earlier run.json first removed, the new one moved in last, so an `out_dir` holding a
    run.json holds that run's outputs, all of them (a run killed while moving them in leaves
    no run.json beside a mix of old and new files, which its next run replaces)."""
    out = Path(out_dir)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        remove_stray_work(out)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.{os.getpid()}.", dir=out.parent))
    except OSError as exc:
        raise CaseError(out, f"cannot write the outputs here: {exc.strerror or exc}") from exc
    try:
        # the schedule's date of each shift goes along when it has one (`caveflow view`'s date time line)
        tz = getattr(result.draw["date"].dtype, "tz", None) if "date" in result.draw else None
        draw_schema = (DRAW_SCHEMA.append(pa.field("date", pa.timestamp("us", tz=str(tz) if tz else None)))
                       if "date" in result.draw else DRAW_SCHEMA)
        # the MCAP file on a second thread: its formatting (Arrow kernels) and compression
        # (zstd) run without the GIL, beside the tables and charts below (at mine scale,
        # one after the other, the outputs are a large share of a run's wall time)
        with ThreadPoolExecutor(1) as pool:
            mcap = pool.submit(write_mcap, result, tmp / "events.mcap")
            write_parquet(result.draw, draw_schema, tmp / "draw.parquet")
            write_parquet(result.events, EVENT_SCHEMA, tmp / "events.parquet")
            write_parquet(drawpoint_table(result), None, tmp / "drawpoints.parquet")
            tables = mixing_and_recovery(result)
            for name, table in tables.items():
                write_parquet(table, None, tmp / f"{name}.parquet")
            write_charts(result, tables, tmp)
            summary = drawpoint_summary(result)
            write_parquet(summary, None, tmp / "summary.parquet")
            from .run_report import write_run_report

            write_run_report(result, tables, summary, tmp)
            record = run_record(result, argv)
            record["recovery"] = achieved_recovery(result)
            mcap.result()
        record["plugin_problems"] = list(plugin_problems or [])
        if extra is not None:
            record["extra_outputs"] = list(extra(tmp))
        record |= record_extra or {}
        (tmp / "run.json").write_text(json.dumps(record, indent=2, default=str) + "\n")
        out.mkdir(parents=True, exist_ok=True)
        (out / "run.json").unlink(missing_ok=True)
        for f in sorted(tmp.iterdir(), key=lambda f: f.name == "run.json"):
            os.replace(f, out / f.name)
    except OSError as exc:  # a full disk, a folder made read-only meanwhile: the earlier outputs stay
        raise CaseError(out, f"cannot write the outputs here: {exc.strerror or exc}; the earlier outputs "
                        "are as they were") from exc
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def remove_stray_work(out: Path) -> list[Path]:
    """Remove the work folders (`.<out>.<pid>.<random>` beside `out`) of runs into `out`
    that were killed before they finished: those whose process is gone. A live run's folder
    is left alone."""
    removed = []
    for folder in out.parent.glob(f".{out.name}.*"):
        parts = folder.name[len(out.name) + 2:].split(".")
        if not folder.is_dir() or len(parts) != 2 or not parts[0].isdigit():
            continue
        pid = int(parts[0])
        try:
            os.kill(pid, 0)
            continue  # the run that owns it is still going
        except ProcessLookupError:
            pass
        except PermissionError:
            continue  # another user's live process
        shutil.rmtree(folder, ignore_errors=True)
        removed.append(folder)
    return removed


def drawpoint_summary(result: RunResult) -> pd.DataFrame:
    """Per drawpoint: tonnes (t), mean grade and dilution (mass-weighted, %), height of draw
    at the end (m), % of its ore column drawn, PED (% of column) and its shift, shut-off shift
    and reason, hang-ups, and the ore recovered: the ore tonnes drawn (tonnes less their
    dilution) as % of its in-situ ore column."""
    draw, ev = result.draw, result.events
    fp = result.context.footprint
    g = draw.groupby("drawpoint", sort=False)
    metal = (draw["tonnes"] * draw["grade"].fillna(0)).groupby(draw["drawpoint"]).sum()
    diluting = (draw["tonnes"] * draw["dilution_pct"].fillna(0) / 100).groupby(draw["drawpoint"]).sum()
    tonnes = g["tonnes"].sum()
    entry = ev[ev["kind"] == "dilution_entry"].set_index("drawpoint")
    shut = ev[ev["kind"] == "shut_off"].set_index("drawpoint")
    hang = ev[ev["kind"] == "hang_up"].groupby("drawpoint").size()
    drawn = tonnes.where(tonnes > 0)
    out = pd.DataFrame({"drawpoint": fp.ids, "cluster": fp.clusters})
    out["tonnes"] = out["drawpoint"].map(tonnes).fillna(0.0)
    out["mean_grade"] = out["drawpoint"].map(metal / drawn)
    out["mean_dilution_pct"] = out["drawpoint"].map(100 * diluting / drawn)
    out["hod_m"] = out["drawpoint"].map(g["hod_m"].max()).fillna(0.0)
    out["pct_column"] = out["drawpoint"].map(g["pct_column"].max())
    ore_column = pd.Series(np.asarray(fp.ore_column_t, float), index=fp.ids)
    ore_drawn = out["drawpoint"].map(tonnes - diluting).fillna(0.0).to_numpy()
    out["ore_recovery_pct"] = np.where(ore_column.to_numpy() > 0, 100 * ore_drawn / ore_column.to_numpy(), np.nan)
    out["ped_pct"] = out["drawpoint"].map(entry["value"])
    out["ped_shift"] = out["drawpoint"].map(entry["shift"]).astype("Int64")
    out["shut_shift"] = out["drawpoint"].map(shut["shift"]).astype("Int64")
    # "" where a drawpoint never shut (mapping no event gives float NaN, not text)
    out["shut_reason"] = [r if isinstance(r, str) else "" for r in out["drawpoint"].map(shut["detail"])]
    out["hang_ups"] = out["drawpoint"].map(hang).fillna(0).astype(int)
    return out
