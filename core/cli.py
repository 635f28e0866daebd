"""The `caveflow` command line: `run`, `compare`, `calibrate`, `diagnose`, `synth`, `check`, `plugins`.

Bad input prints one paragraph naming the file, row and column at fault and exits with
status 2, leaving earlier outputs untouched; a rule that fails mid-run exits with status 3.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
import warnings
from pathlib import Path

from .errors import EXIT_BAD_INPUT, CaseError, PluginError, SchedulerError

EXIT_PLUGIN = 3


def load_case_noting(path, overrides=None):
    """`load_case`, with what the case reads right but a planner should hear about
    (`inputs.notices`) printed to stderr as warnings."""
    from .inputs.case import load_case
    from .inputs.notices import drawpoint_notices

    case = load_case(path, overrides)
    grid = case.config["grid"]
    if grid["regularise"]:
        print(f"caveflow: note: {case.path}: the block model is regularised to parent cells of {grid['cell_size']} "
              f"({case.config['units']['length']}): mass-weighted grade, majority material by mass, mean density "
              "of each cell's blocks", file=sys.stderr)
    _warn(case.path, drawpoint_notices(case), "drawpoints laid more than a third of a cell off")
    return case


SHOWN_WARNINGS = 5  # of one kind, then a count of the rest


def _warn(path, lines: list[str], kind: str) -> None:
    for line in lines[:SHOWN_WARNINGS]:
        print(f"caveflow: warning: {path}: {line}", file=sys.stderr)
    if len(lines) > SHOWN_WARNINGS:
        print(f"caveflow: warning: {path}: ... and {len(lines) - SHOWN_WARNINGS} more {kind}", file=sys.stderr)


def _print_summary(result, stream=sys.stdout) -> None:
    import pandas as pd

    from .analysis.recovery import achieved_recovery
    from .reporting.outputs import drawpoint_summary

    s = drawpoint_summary(result)
    ctx = result.context
    print(f"\n{ctx.case.name}: {len(s)} drawpoints, {result.draw['shift'].nunique()} shifts, "
          f"{s['tonnes'].sum() / 1e3:,.1f} kt drawn, {result.wall_s:.1f} s", file=stream)
    print(f"{'drawpoint':>9} {'cluster':>7} {'kt drawn':>9} {'grade':>6} {'HOD m':>6} {'PED %':>6} "
          f"{'PED shift':>9} {'shut shift':>10} {'% column':>8}  shut-off", file=stream)
    def shown(v, fmt):
        return "-" if pd.isna(v) else format(v, fmt)

    for r in s.itertuples():
        print(f"{r.drawpoint:>9} {r.cluster:>7} {r.tonnes / 1e3:9.1f} {shown(r.mean_grade, '6.3f'):>6} "
              f"{shown(r.hod_m, '6.1f'):>6} {shown(r.ped_pct, '6.1f'):>6} {shown(r.ped_shift, 'd'):>9} {shown(r.shut_shift, 'd'):>10} "
              f"{shown(r.pct_column, '8.1f'):>8}  {r.shut_reason}", file=stream)
    peds = s["ped_pct"].dropna()
    if len(peds):
        print(f"PED: {len(peds)} of {len(s)} drawpoints diluted; mean {peds.mean():.1f} %, "
              f"std {peds.std(ddof=1) if len(peds) > 1 else 0:.1f} %, range {peds.min():.1f}-{peds.max():.1f} %",
              file=stream)
    events = result.events
    not_drawn = events.loc[events["kind"] == "not_drawn", "value"].sum()
    n_shut = int((s["shut_shift"].notna()).sum())
    print(f"shut off: {n_shut} of {len(s)} drawpoints" + (f"; {not_drawn / 1e3:,.1f} kt scheduled after shut-off "
          "not drawn" if n_shut else ""), file=stream)
    hung = events[events["kind"] == "hang_up"]
    if len(hung):
        print(f"hung up: {hung['drawpoint'].nunique()} of {len(s)} drawpoints on {len(hung):,} drawpoint-shifts; "
              f"{hung['value'].sum() / 1e3:,.1f} kt scheduled not drawn for want of rock that could flow "
              "(a schedule beyond the column, or arches; `caveflow check` compares schedule and columns)",
              file=stream)
    rec = achieved_recovery(result)
    shut_part = (f"; at shut-off: dilution {rec['dilution_at_shutoff_pct']:.1f} %, extracted height "
                 f"{rec['height_at_shutoff_m']:.1f} m (mean over shut drawpoints)" if n_shut else "")
    print(f"recovery: {rec['metal_recovery_pct']:.1f} % of the in-situ metal, {rec['ore_recovery_pct']:.1f} % of "
          f"the ore tonnes{shut_part}", file=stream)


def cmd_run(args: argparse.Namespace) -> int:
    # the Rerun logging process starts first: its import and set-up run while the case loads
    early = _early_rerun_writer(args)
    try:
        return _run(args, early)
    finally:
        if early is not None and not early.opened:
            early.cancel()


def _early_rerun_writer(args: argparse.Namespace):
    """The child logging process of --rerun-save / --rerun-connect, started before anything
    is read (`rerun_log.ProcessWriter`), or None."""
    if args.rerun or not (args.rerun_save or args.rerun_connect):
        return None
    from .live.rerun_log import ProcessWriter

    return ProcessWriter()


def _check_checkpoint_args(args: argparse.Namespace) -> None:
    """--checkpoint-every and --resume checked before anything is read."""
    if args.checkpoint_every is not None and args.checkpoint_every < 1:
        raise CaseError(Path(args.case), f"--checkpoint-every {args.checkpoint_every}: expected a whole "
                        "number of shifts >= 1", column="--checkpoint-every")
    if args.resume and (args.rerun_save or args.rerun_connect):
        raise CaseError(Path(args.case), "--resume with --rerun-save/--rerun-connect: a Rerun recording "
                        "cannot be resumed; resume without it, then `caveflow view OUT --save FILE.rrd` "
                        "records the finished run", column="--resume")


def _run(args: argparse.Namespace, early) -> int:
    from .engine.simulate import simulate
    from .plugin.registry import load_registry
    from .reporting.outputs import write_outputs

    _check_checkpoint_args(args)
    case = load_case_noting(args.case, args.set)
    if args.shifts is not None:
        from .inputs.tables import first_shifts

        if args.shifts < 1:
            raise CaseError(case.path, f"--shifts {args.shifts}: expected a whole number >= 1")
        case.schedule = first_shifts(case.schedule, args.shifts)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CaseError(out, "--out names a file; expected a folder for the run's outputs")
    registry = load_registry()
    per_day, states = _run_extras(args, case)
    saver = None
    if states:
        from .reporting.state import StateSaver

        saver = StateSaver(states)
        registry.register(saver, name="caveflow-state")
    sink = _rerun_sink(args, case.name, early)
    if sink is not None:
        registry.register(sink, name="caveflow-rerun")
    progress = False if args.quiet else None

    def extra(folder: Path) -> list[str]:
        from .reporting.outputs import write_parquet
        from .reporting.periods import write_periods
        from .reporting.state import residual_block_model

        names = write_periods(result.draw, args.period, per_day, folder) if args.period else []
        for shift, (state, origin) in sorted((saver.saved if saver else {}).items()):
            write_parquet(residual_block_model(saver.grid, state, origin), None, folder / f"state_shift_{shift}.parquet")
            names.append(f"state_shift_{shift}.parquet")
        return names

    checkpoints = _checkpoints(args, out, {"state_saver": saver} if saver else None)
    try:
        result = simulate(case, seed=args.seed, registry=registry, progress=progress, checkpoints=checkpoints)
        if sink is not None:
            sink.finish()  # a logging process ends the recording while the outputs are written
        out = write_outputs(result, args.out, sys.argv, registry.problems, extra=extra,
                            record_extra=_checkpoint_record(checkpoints))
    finally:
        if sink is not None:
            sink.close()  # the recording is complete (footer written) even if the run failed
    checkpoints.finish()  # the outputs are whole: the checkpoint is no longer needed
    if not args.quiet:
        _print_summary(result)
        print(f"outputs in {out}/: report.html, summary.parquet, draw.parquet, events.parquet, events.mcap, "
              "run.json, drawpoints.parquet, mixing.parquet, recovery.parquet, recovery_curve.parquet, mixing.png, "
              "recovery.png")
        if sink is not None:
            where = args.rerun_save or args.rerun_connect or "the viewer"
            print(f"rerun: {len(sink.frames)} frames to {where} ({sink.seconds:.2f} s of logging)")
    return 0


def _checkpoints(args: argparse.Namespace, out: Path, keep: dict | None):
    """The run's checkpoints in --out/.caveflow-checkpoint (`engine.checkpoint`)."""
    from .engine.checkpoint import FOLDER, Checkpoints

    checkpoints = Checkpoints(out / FOLDER, args.checkpoint_every or 0, resume=args.resume, keep=keep)
    if args.resume and not checkpoints.resume:
        print(f"--resume: no checkpoint in {out / FOLDER}; the run starts from its first shift", file=sys.stderr)
    return checkpoints


def _checkpoint_record(checkpoints) -> dict:
    """run.json's account of the run's checkpoints."""
    rec = {"checkpoints_written": checkpoints.written, "checkpoint_every_shifts": checkpoints.every or None}
    if checkpoints.resumed_after is not None:
        rec["resumed_after_shift"] = checkpoints.resumed_after
    return {"checkpoints": rec}


def _run_extras(args: argparse.Namespace, case) -> tuple[int, list[int]]:
    """`--period` and `--save-state` checked before the run (exit 2 on a bad one): the shifts
    of a day, and the shifts whose state to save."""
    from .inputs.periods import dated, shifts_per_day
    from .reporting.periods import check_period

    per_day = shifts_per_day(case.path, case.config)
    if args.period:
        try:
            check_period(args.period, dated(case.schedule))
        except ValueError as exc:
            raise CaseError(case.path, str(exc), column="--period") from None
    states: list[int] = []
    if args.save_state:
        known = set(case.schedule["shift"].unique().tolist())
        for text in args.save_state.split(","):
            try:
                shift = int(text)
            except ValueError:
                raise CaseError(case.path, f"--save-state {args.save_state!r}: expected shifts, e.g. 500,1000",
                                column="--save-state") from None
            if shift not in known:
                raise CaseError(case.path, f"--save-state: shift {shift} is not in the schedule (its shifts run "
                                f"{min(known)}-{max(known)})", column="--save-state")
            states.append(shift)
    return per_day, states


def cmd_export(args: argparse.Namespace) -> int:
    """`caveflow export DIR`: periods and VTK from a finished run's outputs."""
    import json

    from .model.grid import GridGeometry
    from .reporting.periods import write_periods
    from .reporting.state import write_vtk

    out = Path(args.dir)
    if not (out / "draw.parquet").is_file() or not (out / "run.json").is_file():
        raise CaseError(out, "not the outputs of a run: draw.parquet and run.json are needed")
    run = json.loads((out / "run.json").read_text())
    written: list[str] = []
    if args.period:
        import pandas as pd

        from .inputs.periods import shifts_per_day

        per_day = shifts_per_day(out / "run.json", run["config"])
        try:
            written += write_periods(pd.read_parquet(out / "draw.parquet"), args.period, per_day, out)
        except ValueError as exc:
            raise CaseError(out / "draw.parquet", str(exc), column="--period") from None
    if args.vtk:
        import pandas as pd

        g = run["grid"]
        geom = GridGeometry(tuple(g["origin_m"]), tuple(g["cell_size_m"]), tuple(g["shape"]))
        states = sorted(out.glob("state_shift_*.parquet"))
        if not states:
            raise CaseError(out, "no saved state to export: run with --save-state SHIFT[,SHIFT...] first")
        for p in states:
            written.append(write_vtk(pd.read_parquet(p), geom, p.with_suffix(".vtk")).name)
    if not written:
        raise CaseError(out, "nothing to export: give --period and/or --vtk")
    print(f"wrote in {out}/: {', '.join(written)}")
    return 0


def _rerun_sink(args: argparse.Namespace, name: str, early):
    """The Rerun observer asked for by --rerun / --rerun-save / --rerun-connect, else None;
    `early`: the logging process `_early_rerun_writer` started for the last two."""
    if not (args.rerun or args.rerun_save or args.rerun_connect):
        return None
    from .live.rerun_log import FrameWriter, open_stream
    from .live.viewer import RerunSink

    if args.rerun_every is not None and args.rerun_every < 1:
        raise CaseError("--rerun-every", f"{args.rerun_every}: expected a whole number of shifts >= 1")
    if args.rerun_points < 1:
        raise CaseError("--rerun-points", f"{args.rerun_points}: expected a whole number >= 1")
    if args.rerun_save:
        save = Path(args.rerun_save)
        if save.is_dir():
            raise CaseError(save, "--rerun-save names a folder; expected a file such as run.rrd")
        try:  # a recording that cannot be written stops the run before it starts
            save.parent.mkdir(parents=True, exist_ok=True)
            save.touch()
        except OSError as exc:
            raise CaseError(save, f"--rerun-save: cannot write here ({exc.strerror or exc})") from exc
    if args.rerun:  # a viewer to spawn: opened here, so a missing display or viewer stops the run first
        writer = FrameWriter(open_stream(name, spawn=True, save=args.rerun_save, connect=args.rerun_connect))
    else:  # the SDK is imported, and frames logged, by a child process on the other core
        writer = early
        writer.open(name, save=args.rerun_save, connect=args.rerun_connect)
    return RerunSink(writer, every=args.rerun_every, max_points=args.rerun_points)


def cmd_view(args: argparse.Namespace) -> int:
    from .live.rerun_log import open_stream
    from .live.viewer import run_tables, view_run

    tables = run_tables(args.out_dir)  # read once, and before a viewer opens: bad input fails first
    name = (tables.record.get("config") or {}).get("name") or Path(args.out_dir).name
    if args.save and Path(args.save).is_dir():
        raise CaseError(args.save, "--save names a folder; expected a file such as run.rrd")
    stream = open_stream(name, spawn=not (args.save or args.connect), save=args.save,
                         connect=args.connect)
    try:
        n = view_run(tables, stream)
    finally:
        stream.disconnect()
    where = args.save or args.connect or "the viewer"
    states = f" and {n['states']} saved states" if n['states'] else ""
    print(f"{args.out_dir}: {n['shifts']} shifts of {n['drawpoints']} drawpoints, {n['events']} events{states} to {where}")
    return 0


def _recorded(case, paths: list[str] | None):
    """The recordings named by --recorded (one or more files, merged), else the case's own
    `tables.recorded`."""
    from .inputs.tables import read_recordings

    if not paths:
        if case.recorded is None:
            raise CaseError(case.path, "no recordings: give --recorded FILE or set tables.recorded in case.toml",
                            column="tables.recorded")
        named = case.config["tables"]["recorded"]
        return case.recorded, ", ".join(str(case.folder / n) for n in (named if isinstance(named, list) else [named]))
    files = [Path(p) for p in paths]
    for p in files:
        if not p.is_file():
            raise CaseError(p, "--recorded: no such file")
    rec = read_recordings(files, case.config["columns"]["recorded"], set(case.drawpoints["id"]))
    if not ({"grade", "dilution_pct"} & set(rec.columns)):
        raise CaseError(files[0], "recordings need a grade or a dilution_pct column to compare with")
    return rec, ", ".join(str(p) for p in files)


def _executor(args: argparse.Namespace):
    """The command's executor; with an --out folder, journalled there (`JournalExecutor`), so
    that `--resume` continues a search that was killed."""
    from .analysis.executor import JOURNAL, JournalExecutor, make_executor

    inner = make_executor(getattr(args, "scheduler", None), getattr(args, "workers", None))
    out = getattr(args, "out", None)
    if not out:
        return inner
    return JournalExecutor(inner, Path(out) / JOURNAL, resume=getattr(args, "resume", False))


def _finish(executor) -> None:
    """A command completed: drop its replay journal."""
    if hasattr(executor, "finish"):
        executor.finish()
        if executor.reused:
            print(f"resumed: {executor.reused} replays taken from the journal of the interrupted run")


def cmd_compare(args: argparse.Namespace) -> int:
    from .analysis.compare import compare_case
    from .analysis.ensemble import run_ensemble
    from .reporting.compare_report import print_summary, write_comparison

    case = load_case_noting(args.case, args.set)
    recorded, rec_name = _recorded(case, args.recorded)
    if args.realisations < 1:
        raise CaseError(case.path, f"--realisations {args.realisations}: expected a whole number >= 1")
    seed = case.config["seed"] if args.seed is None else args.seed
    t = time.perf_counter()
    executor = _executor(args)
    try:
        ens = run_ensemble(str(case.path), seed, args.realisations, executor, tuple(args.set))
    finally:
        executor.close()
    c = compare_case(ens, recorded, case)
    files = write_comparison(c, ens, case.drawpoints, case.name, rec_name, Path(args.out))
    _finish(executor)
    print_summary(c, case.name, sys.stdout)
    print(f"{args.realisations} realisations on {executor.name} in {time.perf_counter() - t:.1f} s; "
          f"outputs in {args.out}/: {', '.join(files)}")
    return 0


def cmd_strategies(args: argparse.Namespace) -> int:
    from .planning.strategies import read_study, run_study, summarise
    from .reporting.strategies_report import print_summary, write_study

    out = _out_folder(args.out)
    case = load_case_noting(args.case, args.set)
    study = read_study(args.strategies, case.config)
    if args.realisations is not None:
        if args.realisations < 2:
            raise CaseError(args.strategies, f"--realisations {args.realisations}: expected 2 or more (the "
                            "intervals need pairs)")
        study.realisations = args.realisations
    if args.set:  # the user's overrides apply under every strategy's
        for s in study.strategies:
            s.overrides = tuple(args.set) + s.overrides
    seed = case.config["seed"] if args.seed is None else args.seed
    t = time.perf_counter()
    executor = _executor(args)
    try:
        runs = run_study(str(case.path), study, executor, independent=args.independent, seed=seed)
    finally:
        executor.close()
    wall = time.perf_counter() - t
    summary = summarise(runs, study)
    files = write_study(summary, runs, study, case.name, out, wall, args.independent)
    _finish(executor)
    print_summary(summary, study, sys.stdout)
    print(f"{len(study.strategies)} strategies x {study.realisations} realisations on {executor.name} in "
          f"{wall:.1f} s; outputs in {args.out}/: {', '.join(files)}")
    return 0


def _out_folder(path: str) -> Path:
    """--out as a folder to write into: checked before any work is done."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise CaseError(out, "--out names a file; expected a folder for the outputs")
    return out


def _numbers(text: str, option: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values or any(not v > 0 for v in values):
        raise CaseError(option, f"{text!r}: expected positive numbers separated by commas, e.g. 26,30,34")
    return values


def cmd_design(args: argparse.Namespace) -> int:
    from .planning.design import Layout, run_design, summary, sweep
    from .reporting.design_report import print_summary, write_design

    out = _out_folder(args.out)
    dc = _numbers(args.drift_spacing, "--drift-spacing")
    de = _numbers(args.drawpoint_spacing, "--drawpoint-spacing")
    heights = _numbers(args.ore_column, "--ore-column")
    cell = _numbers(args.cell, "--cell")
    if len(cell) == 1:
        cell = cell * 2 + [cell[0] / 2]
    if len(cell) != 3:
        raise CaseError("--cell", f"{args.cell!r}: expected one size (m) or three, dx,dy,dz")
    if min(de + dc) < 2 * max(cell[:2]) or min(de + dc) < args.width:
        raise CaseError("--drawpoint-spacing", "spacings must be at least two cells and one opening wide")
    for option, values, size in (("--drift-spacing", dc, cell[0]), ("--drawpoint-spacing", de, cell[1])):
        odd = [v for v in values if abs(v / size - round(v / size)) > 1e-6]
        if odd:  # drawpoints off the cell grid are unevenly spaced: their PED would be the grid's
            raise CaseError(option, f"{', '.join(f'{v:g}' for v in odd)} m is not a whole number of {size:g} m "
                            "cells: the drawpoints would be unevenly spaced. Use multiples of the cell size, or "
                            "a --cell that divides them")
    if args.realisations < 1:
        raise CaseError("--realisations", f"{args.realisations}: expected a whole number >= 1")
    base = Layout(dc[len(dc) // 2], de[len(de) // 2], heights[0])
    layouts = sweep(dc, de, heights, base)
    t = time.perf_counter()
    executor = _executor(args)
    try:
        runs, curves = run_design(out, layouts, args.realisations, args.cutoff, executor,
                                  seed=args.seed if args.seed is not None else 2009, cell=tuple(cell),
                                  n_drifts=args.drifts, per_drift=args.per_drift, width=args.width,
                                  draw_pct=args.draw_pct)
    finally:
        executor.close()
    wall = time.perf_counter() - t
    table = summary(runs)
    files = write_design(runs, table, curves, args.cutoff, out, wall, executor.name)
    _finish(executor)
    print_summary(table, runs, sys.stdout)
    print(f"{len(layouts)} layouts x {args.realisations} realisations on {executor.name} in {wall:.1f} s; "
          f"outputs in {args.out}/: {', '.join(files)} (the layouts' cases in layouts/)")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    import json

    from .analysis.calibrate import calibrate, fittable_parameters
    from .plugin.registry import load_registry

    case = load_case_noting(args.case, args.set)
    recorded, rec_name = _recorded(case, args.recorded)
    try:
        params = fittable_parameters(case, load_registry(), args.params.split(",") if args.params else None)
    except ValueError as exc:
        raise CaseError(case.path, f"--params: {exc}", column="params") from exc
    if not 0.2 <= args.fit_fraction <= 0.95:
        raise CaseError(case.path, f"--fit-fraction {args.fit_fraction}: expected 0.2 to 0.95")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"calibrating {', '.join(p.key for p in params)} of {case.name} on {rec_name}: "
          f"{args.realisations} realisations a candidate (common random numbers)")
    t = time.perf_counter()
    executor = _executor(args)
    try:
        cal = calibrate(case, recorded, params, realisations=args.realisations, seed=args.seed, executor=executor,
                        fit_fraction=args.fit_fraction, max_evaluations=args.max_evaluations,
                        base_overrides=tuple(args.set), hold_out=args.hold_out, log=None if args.quiet else print)
    except ValueError as exc:
        raise CaseError(Path(rec_name), str(exc)) from exc
    finally:
        executor.close()
    held_before, held_after = cal.holdout["before"]["misfit"], cal.holdout["after"]["misfit"]
    improved = bool(held_after < held_before)
    # the fit is offered as calibrated only where the shifts it did not see got better
    fragment_name = "calibrated.toml" if improved else "not_improved.toml"
    record = {"case": str(case.path), "recorded": rec_name, "realisations": args.realisations,
              "improved": improved, "fragment": fragment_name,
              "fit_shifts_to": cal.split.fit_until, "hold_out": {"by": cal.split.by, "text": cal.split.text()},
              "evaluations": cal.evaluations,
              "parameters": [{"key": p.key, "before": p.value, "after": v, "lower": p.lower, "upper": p.upper}
                             for p, v in zip(cal.parameters, cal.fitted, strict=True)],
              "calibration": cal.calibration, "holdout": cal.holdout, "history": cal.history,
              "wall_s": time.perf_counter() - t}
    fragment = cal.fragment() if improved else (
        f"# NOT AN IMPROVEMENT: on the held-out shifts the misfit rose from {held_before:.3f} to {held_after:.3f}.\n"
        "# These are the values the calibration shifts preferred; the case as given does better on later ones.\n"
        + cal.fragment())
    for name, text in (("calibration.json", json.dumps(record, indent=2)), (fragment_name, fragment)):
        tmp = out / f".{name}.tmp"
        tmp.write_text(text)
        tmp.replace(out / name)
    _finish(executor)
    stale = out / ("not_improved.toml" if improved else "calibrated.toml")
    if stale.exists():  # an earlier calibration's: it would be read as this one's
        stale.unlink()
    for p, v in zip(cal.parameters, cal.fitted, strict=True):
        print(f"{p.key}: {p.value:g} -> {v:g}")
    for period, d in (("calibration", cal.calibration), ("held out", cal.holdout)):
        b, a = d["before"], d["after"]
        print(f"{period} shifts: misfit {b['misfit']:.3f} -> {a['misfit']:.3f}; grade RMSE "
              f"{b.get('grade_rmse') or float('nan'):.3f} -> {a.get('grade_rmse') or float('nan'):.3f}; dilution RMSE "
              f"{b.get('dilution_rmse') or float('nan'):.1f} -> {a.get('dilution_rmse') or float('nan'):.1f}")
    if not improved:
        print(f"the fit is not an improvement: on the held-out shifts the misfit rose from {held_before:.3f} to "
              f"{held_after:.3f}; keep the case as it is (the fitted values are in {out}/not_improved.toml)")
    print(f"{cal.evaluations} candidates in {time.perf_counter() - t:.0f} s; wrote {out}/calibration.json, "
          f"{fragment_name}")
    return 0


def cmd_diagnose(args: argparse.Namespace) -> int:
    from .diagnosis.diagnose import diagnose
    from .reporting.diagnose_report import print_diagnosis, write_diagnosis

    case = load_case_noting(args.case, args.set)
    recorded, rec_name = _recorded(case, args.recorded)
    if args.realisations < 2:
        raise CaseError(case.path, f"--realisations {args.realisations}: the diagnosis needs 2 or more (it measures "
                        "the model's spread from them)")
    if not 0.2 <= args.fit_fraction <= 0.95:
        raise CaseError(case.path, f"--fit-fraction {args.fit_fraction}: expected 0.2 to 0.95")
    print(f"diagnosing {case.name} against {rec_name}: {args.realisations} realisations a configuration")
    t = time.perf_counter()
    executor = _executor(args)
    try:
        d = diagnose(case, recorded, realisations=args.realisations, seed=args.seed, executor=executor,
                     fit_fraction=args.fit_fraction, max_evaluations=args.max_evaluations,
                     hold_out=args.hold_out, log=None if args.quiet else print)
    except ValueError as exc:
        raise CaseError(Path(rec_name), str(exc)) from exc
    finally:
        executor.close()
    files = write_diagnosis(d, case.name, Path(args.out))
    _finish(executor)
    print_diagnosis(d, sys.stdout)
    print(f"{d.report['replays']} replays on {executor.name} in {time.perf_counter() - t:.0f} s; outputs in "
          f"{args.out}/: {', '.join(files)}")
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    import json

    import numpy as np

    from .diagnosis.synth import Sampling, concealable, random_concealment, synthesize
    from .inputs.case import load_case
    from .plugin.registry import load_registry

    case = load_case(args.case, ['tables.recorded=""'])  # validates the case first: exit 2 on bad input
    rng = np.random.default_rng(args.noise_seed)
    registry = load_registry()
    offered = [*concealable(registry), "none"]
    if args.mechanism not in offered:
        raise CaseError(case.path, f"--mechanism {args.mechanism!r}: expected one of "
                        f"{', '.join(offered)}", column="mechanism")
    fixed = {}
    for kv in args.set:
        key, _, value = kv.partition("=")
        try:
            fixed[key] = json.loads(value)
        except json.JSONDecodeError:
            fixed[key] = value
    conc = random_concealment(case.path, args.mechanism, rng, fixed, registry=registry)
    out = Path(args.out)
    truth = Path(args.truth) if args.truth else out.parent / "truth"
    sampling = Sampling(sampled_fraction=args.sampled_fraction, grade_noise=args.grade_noise,
                        dilution_noise_pct=args.dilution_noise, tonnes_every_shift=args.tonnes_every_shift)
    rec = synthesize(case.path, conc, out, truth, noise_seed=args.noise_seed, sampling=sampling)
    print(f"wrote {out} ({len(rec)} recorded rows) with {conc.mechanism} concealed; the truth is in {truth}/ "
          "(the diagnosis never reads it)")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    import numpy as np

    from .engine.footprint import footprint_of
    from .engine.simulate import instantiate_rules
    from .model.columns import column_tonnes
    from .model.grid import GridState
    from .plugin.registry import load_registry

    t = time.perf_counter()
    case = load_case_noting(args.case, args.set)
    rules = instantiate_rules(case, load_registry())
    nx, ny, nz = case.geometry.shape
    # a schedule that asks a drawpoint for more than its column holds will hang it up
    grid = GridState.from_block_model(case.block_model)
    codes = np.array([grid.material_code(m) for m in case.config["dilution_materials"]], np.int64)
    fp = footprint_of(case, grid, codes)
    holds = dict(zip(fp.ids, column_tonnes(grid, fp.influence, fp.level), strict=True))
    asked = case.schedule.groupby("drawpoint")["tonnes"].sum()
    over = [f"drawpoint '{dp}': the schedule asks for {t_asked:,.0f} t, more than its column holds "
            f"({holds[str(dp)]:,.0f} t above its level in its area of influence); it will hang up unless "
            "its neighbours' rock comes to it" for dp, t_asked in asked.items()
            if t_asked > holds.get(str(dp), np.inf) * (1 + 1e-9)]
    _warn(case.path, over, "drawpoints asked for more than their columns hold")
    if over:
        total = sum(holds.values())
        print(f"caveflow: warning: {case.path}: the schedule asks for {asked.sum():,.0f} t in all; the "
              f"drawpoints' columns hold {total:,.0f} t", file=sys.stderr)
    print(f"{case.path}: valid. Grid {nx} x {ny} x {nz} cells of {case.geometry.cell_size} m; "
          f"{len(case.drawpoints)} drawpoints; {len(case.schedule)} schedule rows over "
          f"{case.schedule['shift'].nunique()} shifts; rules: {', '.join(r.name for r in rules) or 'none'} "
          f"({time.perf_counter() - t:.2f} s)")
    return 0


def cmd_plugins(args: argparse.Namespace) -> int:
    from .diagnosis.diagnose import is_candidate
    from .diagnosis.synth import concealable
    from .plugin.registry import load_registry

    registry = load_registry()
    hidden = set(concealable(registry))
    for name, cls in registry.rule_sets.items():
        state = "on by default" if cls.enabled_by_default else "off by default"
        where = " (in the void kernel)" if cls.kernel_gate else ""
        roles = (["base model, refitted by diagnose"] if cls.diagnosis.baseline else
                 [("a diagnose candidate" if cls.mechanism_name() == name else
                   f"a diagnose candidate, a form of {cls.mechanism_name()}")] if is_candidate(cls) else [])
        roles += ["synth can conceal it"] if name in hidden else []
        role = f"; {', '.join(roles)}" if roles else ""
        print(f"{name}  [{registry.origins[name]}, {state}{role}]{where}\n    {cls.summary}\n    source: {cls.source}")
        for p in cls.parameters:
            fit = ", fittable" if p.fittable else ""
            print(f"    - {p.name} = {p.default:g} {p.units} in [{p.lower:g}, {p.upper:g}]{fit}: {p.doc}")
        for o in cls.options:
            print(f"    - {o.name} = {o.default!r}: {o.doc}")
    for problem in registry.problems:
        print(f"skipped: {problem}")
    return 0


EXIT_CODES = """exit status: 0 done; 2 bad input (the message names the file, row and column) or a
scheduler that cannot be reached; 3 a rule set failed during the run; 130 interrupted (Ctrl-C,
SIGTERM), earlier outputs untouched"""
EXAMPLES = {
    "run": "caveflow run schedules/teniente_30x15 --out out/t --period week --save-state 600,1200",
    "view": "caveflow view out/t --save out/t/run.rrd",
    "compare": "caveflow compare schedules/salvador_55 --out out/s --realisations 8 --workers 2",
    "strategies": "caveflow strategies schedules/teniente_30x15 --strategies schedules/teniente_30x15/strategies.toml --out out/st",
    "design": "caveflow design --out out/d --drift-spacing 25,30 --drawpoint-spacing 15,20",
    "calibrate": "caveflow calibrate schedules/salvador_55 --out out/c --params flow.n,rules.arching.threshold",
    "diagnose": "caveflow diagnose schedules/concealed_demo --out out/dg",
    "synth": "caveflow synth schedules/teniente_30x15 --mechanism brow_wear --out rec/recorded.csv",
    "check": "caveflow check schedules/teniente_30x15",
    "export": "caveflow export out/t --period week --vtk",
    "plugins": "caveflow plugins",
}


def _finish_help(sub) -> None:
    """Every command's --help ends with an example and the exit codes."""
    for name, p in sub.choices.items():
        p.formatter_class = argparse.RawDescriptionHelpFormatter
        p.epilog = f"example:\n  {EXAMPLES[name]}\n\n{EXIT_CODES}"
        if name in QUIETED:
            p.add_argument("--quiet", action="store_true", help="print nothing but errors and warnings")


def build_parser() -> argparse.ArgumentParser:
    from importlib.metadata import PackageNotFoundError, version

    try:
        release = version("caveflow")
    except PackageNotFoundError:  # pragma: no cover
        release = "unknown"
    ap = argparse.ArgumentParser(prog="caveflow", description="Draw-control simulator for block and panel caving.",
                                 epilog=EXIT_CODES)
    ap.add_argument("--version", action="version", version=f"caveflow {release}")
    ap.add_argument("--no-plugins", action="store_true",
                    help="built-in rule sets only: no third-party plugin is imported (here and in worker processes; "
                         "also $CAVEFLOW_NO_PLUGINS=1)")
    sub = ap.add_subparsers(dest="command", required=True)

    def case_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("case", help="case folder or its case.toml")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a case.toml value, e.g. --set rules.arching.threshold=4")

    p = sub.add_parser("run", help="replay the case's schedule and write outputs")
    case_args(p)
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: the case's)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    p.add_argument("--period", choices=("day", "week", "month"), default=None,
                   help="also write the draw table by period and drawpoint (draw_by_PERIOD.parquet and .csv)")
    p.add_argument("--save-state", default=None, metavar="SHIFT[,SHIFT...]",
                   help="write the cave's state at the end of these shifts (state_shift_N.parquet, block model "
                        "columns: the residual block model)")
    p.add_argument("--shifts", type=int, default=None, metavar="N",
                   help="replay only the schedule's first N shifts (e.g. to try a case quickly)")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="N",
                   help="every N shifts, save the replay's whole state in --out/.caveflow-checkpoint "
                        "(removed when the outputs are written)")
    p.add_argument("--resume", action="store_true",
                   help="continue a killed run into the same --out from its last checkpoint; the outputs are "
                        "byte for byte those of the run uninterrupted")
    live = p.add_argument_group("live view in Rerun (needs caveflow[rerun])")
    live.add_argument("--rerun", action="store_true", help="spawn the Rerun viewer and stream the replay to it")
    live.add_argument("--rerun-save", default=None, metavar="FILE.rrd", help="record the stream to a file (headless)")
    live.add_argument("--rerun-connect", default=None, metavar="URL",
                      help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    live.add_argument("--rerun-every", type=int, default=None, metavar="N",
                      help="a frame every N shifts (default: about 400 a run at most, and never more than "
                           "logging in 2 %% of the run's time allows)")
    live.add_argument("--rerun-points", type=int, default=20_000, metavar="N",
                      help="most moved cells shown per frame (default 20000)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("view", help="open a finished run's outputs in the Rerun viewer (or save them as .rrd)")
    p.add_argument("out_dir", help="the --out folder of `caveflow run`")
    p.add_argument("--save", default=None, metavar="FILE.rrd", help="write a recording instead of opening a viewer")
    p.add_argument("--connect", default=None, metavar="URL", help="stream to a running viewer")
    p.set_defaults(func=cmd_view)

    def hold_out_arg(p: argparse.ArgumentParser) -> None:
        p.add_argument("--hold-out", choices=("time", "drawpoint"), default="time",
                       help="time: hold out the last recorded shifts (a forecast; default); drawpoint: hold out "
                            "each drawpoint's own last shifts, the top of its column (where drawpoints close "
                            "before the record ends, the last shifts hold few of them)")

    def many_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--realisations", type=int, default=8, metavar="K",
                       help="independent random streams to run (ensemble mean and band; default 8)")
        p.add_argument("--seed", type=int, default=None, help="seed of the first realisation (default: the case's)")
        p.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per core)")
        p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="run on a Dask distributed cluster, e.g. tcp://host:8786 (needs caveflow[dask])")
        p.add_argument("--resume", action="store_true",
                       help="continue an interrupted run into the same --out: replays it finished are taken "
                            "from its journal (--out/.caveflow-journal), the result is the same")

    p = sub.add_parser("compare", help="replay an ensemble and compare it with the mine's recordings")
    case_args(p)
    p.add_argument("--recorded", action="append", default=None, metavar="FILE",
                   help="recordings CSV/Parquet (default: the case's); give it again for more files "
                        "(e.g. assays and dilution readings), merged by shift and drawpoint")
    p.add_argument("--out", required=True, help="output folder")
    many_args(p)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("strategies", help="run shut-off and draw strategies side by side (common random numbers)")
    case_args(p)
    p.add_argument("--strategies", required=True, metavar="FILE.toml", help="the strategies to compare (see docs/strategies.md)")
    p.add_argument("--out", required=True, help="output folder (strategies.parquet, strategies.png, report.html)")
    many_args(p)
    p.add_argument("--independent", action="store_true",
                   help="give each strategy seeds of its own instead of common random numbers (to measure them)")
    p.set_defaults(func=cmd_strategies, realisations=None)

    p = sub.add_parser("design", help="sweep drift spacing, drawpoint spacing and ore column height; draw the "
                       "FlowSim's PED-vs-spacing and recovery-at-cut-off charts")
    p.add_argument("--out", required=True, help="output folder (design.parquet, ped_spacing.png, report.html, layouts/)")
    p.add_argument("--drift-spacing", default="25,30,35", metavar="M,M,...",
                   help="production drift spacings (m), whole numbers of cells")
    p.add_argument("--drawpoint-spacing", default="10,15,20,25,30", metavar="M,M,...",
                   help="drawpoint spacings along the drifts (m)")
    p.add_argument("--ore-column", default="150", metavar="M,M,...",
                   help="ore column heights (m); the first is the spacing sweep's, the others are run at the "
                        "middle spacing")
    p.add_argument("--cutoff", type=float, default=0.6, help="cut-off grade read off the recovery curves (ore 1.0)")
    p.add_argument("--cell", default="2.5,2.5,1.25", help="cell size (m): dx,dy,dz, or one size for dx = dy = 2 dz")
    p.add_argument("--drifts", type=int, default=4, help="production drifts in the unit (default 4)")
    p.add_argument("--per-drift", type=int, default=4, help="drawpoints per drift (default 4)")
    p.add_argument("--width", type=float, default=5.0, help="drawpoint opening width (m)")
    p.add_argument("--draw-pct", type=float, default=130.0, help="draw each drawpoint to this %% of its ore column")
    many_args(p)
    p.set_defaults(func=cmd_design, realisations=4)

    p = sub.add_parser("calibrate", help="fit the base model's parameters to the recordings, judged on later shifts")
    case_args(p)
    p.add_argument("--recorded", action="append", default=None, metavar="FILE",
                   help="recordings CSV/Parquet (default: the case's); give it again for more files "
                        "(e.g. assays and dilution readings), merged by shift and drawpoint")
    p.add_argument("--out", required=True, help="output folder (calibration.json, calibrated.toml)")
    p.add_argument("--params", default=None, help="comma-separated keys to fit (default: flow.n and the "
                   "fittable parameters of the rules in use), e.g. flow.n,rules.arching.threshold")
    p.add_argument("--fit-fraction", type=float, default=0.7,
                   help="fraction of the recorded shifts, earliest first, to fit on; the rest are held out")
    hold_out_arg(p)
    p.add_argument("--max-evaluations", type=int, default=40, help="candidates to replay, at most about this many (a search round is finished; default 40)")
    p.add_argument("--quiet", action="store_true", help="do not list the candidates")
    many_args(p)
    p.set_defaults(func=cmd_calibrate, realisations=4)

    p = sub.add_parser("diagnose", help="locate the mismatch with the recordings, name the left-out mechanism, "
                       "fit it and show the held-out error fall")
    case_args(p)
    p.add_argument("--recorded", action="append", default=None, metavar="FILE",
                   help="recordings CSV/Parquet (default: the case's); give it again for more files "
                        "(e.g. assays and dilution readings), merged by shift and drawpoint")
    p.add_argument("--out", required=True, help="output folder (diagnosis.json, diagnosis_case.toml, report.html)")
    p.add_argument("--fit-fraction", type=float, default=0.7,
                   help="fraction of the recorded shifts, earliest first, to fit on; the rest are held out")
    hold_out_arg(p)
    p.add_argument("--max-evaluations", type=int, default=12,
                   help="candidates to replay per parameter fit, about this many (default 12)")
    p.add_argument("--quiet", action="store_true", help="do not list each step")
    many_args(p)
    p.set_defaults(func=cmd_diagnose, realisations=4)

    p = sub.add_parser("synth", help="make recordings from the case with a mechanism concealed, to prove the diagnosis")
    p.add_argument("case", help="case folder or its case.toml")
    p.add_argument("--mechanism", required=True,
                   help="a rule set that says how to conceal itself (the plugins command lists them), or none")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="fix one of the mechanism's settings (default: random, from --noise-seed), "
                        "e.g. --set side=\"east\" --set reach_m=4")
    p.add_argument("--out", required=True, help="recordings file to write (CSV)")
    p.add_argument("--truth", default=None, help="folder for what was concealed (default: truth/ beside --out)")
    p.add_argument("--noise-seed", type=int, default=0, help="seed of the random settings, sampling and noise")
    p.add_argument("--sampled-fraction", type=float, default=0.35, help="fraction of drawn shifts sampled")
    p.add_argument("--grade-noise", type=float, default=0.12, help="lognormal sigma of the assays")
    p.add_argument("--dilution-noise", type=float, default=4.0, help="points of %% of the eye reading")
    p.add_argument("--tonnes-every-shift", action="store_true",
                   help="record the tonnes of every scheduled shift, as a production record (0 where a "
                        "drawpoint drew nothing), grade and dilution only on the sampled ones")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("export", help="from a finished run's outputs: the draw by period, saved states as VTK")
    p.add_argument("dir", help="the run's --out folder")
    p.add_argument("--period", choices=("day", "week", "month"), default=None,
                   help="write draw_by_PERIOD.parquet and .csv")
    p.add_argument("--vtk", action="store_true", help="write each state_shift_N.parquet as state_shift_N.vtk")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("check", help="validate a case without running it")
    case_args(p)
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("plugins", help="list the rule sets available and any plugin that was skipped")
    p.set_defaults(func=cmd_plugins)
    _finish_help(sub)
    return ap


def interrupt_on_sigterm() -> None:
    """Make SIGTERM (`kill`, a batch system's time limit) raise KeyboardInterrupt in the main
    thread, as Ctrl-C does, so that `finally` blocks close worker pools and recordings:
    killed outright, a run would leave its `LocalExecutor`'s workers behind, orphaned and
    idle."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_interrupt)


def _raise_interrupt(signum: int, _frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"caveflow: warning: {message}", file=sys.stderr)


QUIETED = ("compare", "strategies", "design")  # their --quiet silences the printed summary


def main(argv: list[str] | None = None) -> int:
    import contextlib
    import io

    args = build_parser().parse_args(argv)
    if args.no_plugins:
        from .plugin.registry import NO_PLUGINS_ENV

        os.environ[NO_PLUGINS_ENV] = "1"  # inherited by the executor's worker processes
    interrupt_on_sigterm()
    try:
        with warnings.catch_warnings():
            # caveflow's own warnings, in words; a library's (numpy, pandas, ...) never changes a
            # result caveflow reports, and would only confuse the reader
            warnings.simplefilter("ignore")
            warnings.filterwarnings("default", module=r"caveflow(\.|$)")
            warnings.showwarning = _show_warning
            if args.command in QUIETED and args.quiet:
                with contextlib.redirect_stdout(io.StringIO()):
                    return args.func(args)
            return args.func(args)
    except CaseError as exc:
        print(f"caveflow: error: {exc.describe()}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except PluginError as exc:
        print(f"caveflow: error: {exc}", file=sys.stderr)
        return EXIT_PLUGIN
    except SchedulerError as exc:
        print(f"caveflow: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        again = " (run it again with --resume to continue)" if hasattr(args, "resume") else ""
        print(f"caveflow: interrupted; earlier outputs are untouched{again}", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader of our output went away (e.g. `| head`); outputs are already written
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - stop Python's exit-time flush error
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


