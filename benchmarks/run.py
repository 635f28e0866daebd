"""caveflow's speed and memory figures, printed as one JSON object.

Keys (all measured in this invocation, on this machine):

* ``kernel_ratio_to_probe``: void steps per second of caveflow's walk (the bare FlowSim walk,
  one realisation per core, as ensembles and calibration run it) over those of
  ``shared/bench/limit_probe.py`` (the simplest walk, on all cores), same grid size, the best
  of five runs of each (the probe's runs alone vary by up to 2x here). Also the ratio per
  thread of a single run, and with FlowSim's arching rule on;
* ``panel_cave_160mt_wall_s`` and ``panel_cave_160mt_peak_gb``: ``caveflow run`` on a
  generated 160 Mt panel cave (`scenarios.panel_cave`: 400 drawpoints, 2 m cells, 220 m
  column, five years of shifts), whole process: start-up, reading, replay, outputs;
* ``grid_240m_peak_gb``: peak resident memory of ``caveflow run --shifts 3`` on a generated
  240-million-cell block model (Parquet), read, laid on the grid and stepped;
* ``startup_s``: ``caveflow run`` on the shipped 16-drawpoint case for its first shift, with
  the compilation cache warm (imports, reading the case, loading the kernel, outputs);
* ``scaling``: replay wall time as cells, drawpoints and tonnes drawn grow (three sizes each);
* ``rerun_overhead_pct``: how much longer ``caveflow run --rerun-save FILE.rrd`` (default
  frame settings; the same logging as streaming to a viewer) takes than ``caveflow run``,
  whole process, median of 5 alternating repetitions (``--reps``; ABBA order), on the shipped cases
  and a generated 1/16 panel cave; the largest of them, and each case's replay-only figure too,
  the median of the paired overheads and its 95 % bootstrap interval.

Every group of figures carries ``cpu_steal_pct``: the share of the machine's CPU time the
hypervisor gave to other guests while it was measured (/proc/stat). On a shared VM it can
reach a quarter; compare figures taken at similar steal.

``--quick`` runs a small version of each (1/16 of the panel cave, a 2.4-million-cell grid)
in under a minute. Cases are generated into a temporary folder and deleted.

Usage: python benchmarks/run.py [--quick] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
PROBE = REPO.parent / "shared" / "bench" / "limit_probe.py"
sys.path.insert(0, str(HERE))

from kernel_ab import CELLS, walk  # noqa: E402
from scenarios import panel_cave  # noqa: E402

CHILD = """
import json, resource, sys, time
t = time.perf_counter()
from caveflow.core.cli import main
code = main({argv!r})
print(json.dumps({{"exit": code, "wall_s": time.perf_counter() - t,
                   "peak_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6}}))
"""


def cpu_times() -> list[int] | None:
    """The machine's CPU time counters (/proc/stat, jiffies), or None where there are none."""
    try:
        return [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None


def steal_pct(before: list[int] | None, after: list[int] | None) -> float | None:
    """% of the machine's CPU time the hypervisor gave to other guests between two readings:
    a figure measured while this is high is slow for reasons outside caveflow."""
    if not before or not after or len(before) < 8:
        return None
    d = [b - a for a, b in zip(before, after, strict=True)]
    total = sum(d[:8])
    return round(100.0 * d[7] / total, 1) if total else None


def measured(fn, *args) -> dict:
    """`fn(*args)` (a dict of figures) with the CPU steal during it added."""
    before = cpu_times()
    out = fn(*args)
    out["cpu_steal_pct"] = steal_pct(before, cpu_times())
    return out


def run_child(argv: list[str]) -> dict:
    """`caveflow ARGV` in a fresh Python process: its exit status, wall time and peak memory."""
    t = time.perf_counter()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    res = subprocess.run([sys.executable, "-c", CHILD.format(argv=argv)], capture_output=True, text=True)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)  # the run and its own children (rerun_log)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if res.returncode != 0:
        raise RuntimeError(f"caveflow {' '.join(argv)} failed:\n{res.stderr[-2000:]}")
    out = json.loads(res.stdout.strip().splitlines()[-1])
    out["process_wall_s"] = wall  # interpreter start-up included
    out["process_cpu_s"] = cpu
    return out


# ---- kernel against the probe --------------------------------------------------------------

def walk_throughput(cells: tuple[int, int, int], voids: int, threshold: int, threads: int) -> dict:
    """Void steps per second of `draw_shift`, `threads` independent realisations at once."""
    from caveflow.core.engine.kernel_builder import load_kernel

    assert tuple(cells) == CELLS
    kernel = load_kernel([])
    walk(kernel, 1000, threshold)  # load from the cache (or compile)
    results: list = []
    t = time.perf_counter()
    workers = [threading.Thread(target=lambda s: results.append(walk(kernel, voids, threshold, s)), args=(1 + w,))
               for w in range(threads)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    wall = time.perf_counter() - t
    steps = sum(r[0] for r in results)
    return {"void_steps_per_s": steps / wall, "steps": int(steps), "seconds": wall, "threads": threads}


REPEATS = 5  # runs of the probe and of each walk; the best of each is compared


def kernel_figures(quick: bool) -> dict:
    import numba

    cells = CELLS
    voids = 100_000 if quick else 400_000
    threads = numba.config.NUMBA_NUM_THREADS
    out: dict = {"cells": list(cells), "voids": voids}
    # the probe's half-second runs vary by up to 2x from one to the next on this machine:
    # the ceiling is the best of several, and each walk is its best of as many
    probes = [json.loads(subprocess.run([sys.executable, str(PROBE), "--cells", *map(str, cells), "--voids",
                                         str(voids)], capture_output=True, text=True, check=True).stdout)
              for _ in range(REPEATS)]
    probe = max(probes, key=lambda p: p["void_steps_per_s"])
    out["probe"] = probe | {"runs_void_steps_per_s": [round(p["void_steps_per_s"]) for p in probes]}

    def best(threshold: int, n_threads: int) -> dict:
        runs = [walk_throughput(cells, voids, threshold, n_threads) for _ in range(REPEATS)]
        return max(runs, key=lambda r: r["void_steps_per_s"]) | {
            "runs_void_steps_per_s": [round(r["void_steps_per_s"]) for r in runs]}

    out["bare_all_threads"] = best(0, threads)
    out["bare_one_thread"] = best(0, 1)
    out["arching_all_threads"] = best(4, threads)
    p = probe["void_steps_per_s"]
    out["kernel_ratio_to_probe"] = out["bare_all_threads"]["void_steps_per_s"] / p
    out["kernel_ratio_per_thread"] = out["bare_one_thread"]["void_steps_per_s"] / (p / probe["threads"])
    out["arching_ratio_to_probe"] = out["arching_all_threads"]["void_steps_per_s"] / p
    # against the probe's median run too: the ratios above are to its best, the conservative reading
    median = float(np.median(out["probe"]["runs_void_steps_per_s"]))
    out["to_probe_median"] = {"kernel": out["bare_all_threads"]["void_steps_per_s"] / median,
                              "arching": out["arching_all_threads"]["void_steps_per_s"] / median}
    return out


# ---- whole runs ----------------------------------------------------------------------------

def panel_figures(tmp: Path, quick: bool) -> dict:
    kw = dict(n_drifts=5, per_drift=5, draw_mt=10.0) if quick else {}
    folder = panel_cave(tmp / "panel", **kw)
    run = run_child(["run", str(folder), "--out", str(tmp / "panel_out"), "--quiet"])
    rec = json.loads((tmp / "panel_out" / "run.json").read_text())
    return {"case": "1/16 of the panel cave (25 drawpoints, 10 Mt)" if quick else
            "400 drawpoints, 2 m cells, 220 m column, 160 Mt, 5 years",
            "wall_s": run["process_wall_s"], "peak_gb": run["peak_gb"], "replay_s": rec["wall_time_s"],
            "timing_s": rec.get("timing_s"), "void_steps": rec["void_steps"]}


def write_big_block_model(path: Path, shape: tuple[int, int, int], cell_m: float = 2.0) -> None:
    """A block model of nx x ny x nz cells (ore under waste), written a slab at a time."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    nx, ny, nz = shape
    ys = cell_m * (0.5 + np.arange(ny))
    zs = cell_m * (0.5 + np.arange(nz))
    ore = zs < 0.75 * zs[-1]
    slab_y = np.repeat(ys, nz)
    slab_z = np.tile(zs, ny)
    slab_grade = np.tile(np.where(ore, 1.0, 0.0), ny).astype(np.float32)
    slab_mat = pa.DictionaryArray.from_arrays(pa.array(np.tile(np.where(ore, 0, 1), ny).astype(np.int8)),
                                              pa.array(["ore", "waste"]))
    schema = pa.schema([("x", pa.float64()), ("y", pa.float64()), ("z", pa.float64()),
                        ("grade", pa.float32()), ("material", pa.dictionary(pa.int8(), pa.string()))])
    with pq.ParquetWriter(path, schema, compression="zstd") as w:
        per = max(1, 2_000_000 // (ny * nz))
        for i0 in range(0, nx, per):
            i1 = min(nx, i0 + per)
            k = i1 - i0
            xs = np.repeat(cell_m * (0.5 + np.arange(i0, i1)), ny * nz)
            w.write_table(pa.table([xs, np.tile(slab_y, k), np.tile(slab_z, k), np.tile(slab_grade, k),
                                    pa.concat_arrays([slab_mat] * k)], schema=schema))


def big_grid_figures(tmp: Path, quick: bool) -> dict:
    shape = (100, 60, 40) if quick else (1000, 600, 400)
    folder = tmp / "big"
    folder.mkdir()
    t = time.perf_counter()
    write_big_block_model(folder / "block_model.parquet", shape)
    gen_s = time.perf_counter() - t
    nx, ny, nz = shape
    ids, xs, ys = [], [], []
    for a in range(nx // 15):
        for b in range(ny // 10):
            ids.append(f"B{a:03d}{b:03d}")
            xs.append(2.0 * (15 * a + 7.5))
            ys.append(2.0 * (10 * b + 5))
    import pandas as pd

    pd.DataFrame({"id": ids, "x": xs, "y": ys, "z": 0.0, "width": 5.0}).to_csv(folder / "drawpoints.csv", index=False)
    pd.DataFrame([(s, d, 60.0) for s in range(3) for d in ids], columns=["shift", "drawpoint", "tonnes"]) \
        .to_csv(folder / "schedule.csv", index=False)
    (folder / "case.toml").write_text('name = "big"\ndilution_materials = ["waste"]\n[tables]\n'
                                      'block_model = "block_model.parquet"\ndrawpoints = "drawpoints.csv"\n'
                                      'schedule = "schedule.csv"\n[grid]\ndefault_density = 2.7\n')
    run = run_child(["run", str(folder), "--out", str(tmp / "big_out"), "--quiet", "--shifts", "3"])
    rec = json.loads((tmp / "big_out" / "run.json").read_text())
    return {"cells": int(np.prod(shape)), "shape": list(shape), "drawpoints": len(ids),
            "parquet_mb": (folder / "block_model.parquet").stat().st_size / 1e6, "generate_s": gen_s,
            "peak_gb": run["peak_gb"], "wall_s": run["process_wall_s"], "timing_s": rec.get("timing_s")}


def startup_figure(tmp: Path) -> dict:
    case = REPO / "schedules" / "teniente_30x15"
    argv = ["run", str(case), "--out", str(tmp / "small_out"), "--quiet", "--shifts", "1"]
    run_child(argv)  # warm the compilation cache
    runs = [run_child(argv)["process_wall_s"] for _ in range(3)]
    return {"startup_s": min(runs), "runs_s": runs}


def scaling(quick: bool) -> dict:
    """Replay wall time (simulate only) as each of cells, drawpoints and tonnes grows."""
    from caveflow.core.engine.simulate import simulate
    from caveflow.core.inputs.case import load_case

    base = dict(n_drifts=4, per_drift=4, draw_mt=0.5, years=0.25) if quick else \
        dict(n_drifts=6, per_drift=6, draw_mt=3.0, years=1.0)
    sweeps = {
        "cells": [dict(column_m=c, contact_m=0.75 * c) for c in ((40, 80, 160) if quick else (60, 120, 220))],
        "drawpoints": [dict(n_drifts=n, per_drift=n, draw_mt=base["draw_mt"] * n * n / base["n_drifts"] ** 2)
                       for n in ((2, 4, 6) if quick else (4, 8, 12))],
        "tonnes": [dict(draw_mt=base["draw_mt"] * f) for f in (1, 2, 4)],
    }
    out = {}
    with tempfile.TemporaryDirectory() as d:
        for name, variants in sweeps.items():
            rows = []
            for v in variants:
                folder = panel_cave(Path(d) / f"{name}{len(rows)}", **{**base, **v})
                case = load_case(folder)
                r = simulate(case)
                rows.append({"cells": case.geometry.n_cells, "drawpoints": len(case.drawpoints),
                             "mt_drawn": float(r.draw["tonnes"].sum() / 1e6), "void_steps": r.void_steps,
                             "replay_s": r.wall_s, "void_walk_s": r.timing["void_walk"]})
            out[name] = rows
    return out


# ---- live streaming to Rerun ---------------------------------------------------------------

def paired_interval(plain: list[float], live: list[float], draws: int = 10_000) -> list[float]:
    """95 % bootstrap interval (percentile, pairs resampled) of the median of the paired
    overheads, 100 (live / plain - 1), in %: how far the noise of a shared machine leaves
    the figure uncertain."""
    ratio = 100 * (np.asarray(live) / np.asarray(plain) - 1)
    rng = np.random.default_rng(0)
    medians = np.median(ratio[rng.integers(0, len(ratio), (draws, len(ratio)))], axis=1)
    return [float(np.percentile(medians, 2.5)), float(np.percentile(medians, 97.5))]


def rerun_overhead(tmp: Path, quick: bool, reps: int | None = None) -> dict:
    """Whole-process wall time of `caveflow run` with and without `--rerun-save`, alternating."""
    cases = {"teniente_30x15": REPO / "schedules" / "teniente_30x15"}
    if not quick:
        cases["salvador_55"] = REPO / "schedules" / "salvador_55"
        cases["panel_1_16"] = panel_cave(tmp / "panel_rerun", n_drifts=5, per_drift=5, draw_mt=10.0)
    reps = reps or (1 if quick else 5)
    out: dict = {"reps": reps, "cases": {}}
    for name, folder in cases.items():
        plain, live, replay_plain, replay_live, logging, cpu_plain, cpu_live = [], [], [], [], [], [], []
        run_child(["run", str(folder), "--out", str(tmp / "warm"), "--quiet", "--shifts", "2",
                   "--rerun-save", str(tmp / "warm.rrd")])  # compile caches warm
        for rep in range(reps):
            # ABBA order: a run's after-effects (its written files flushed to disk, a warmer
            # page cache) fall on the other kind of run as often as on its own
            for streamed in ((False, True) if rep % 2 == 0 else (True, False)):
                o = tmp / f"{name}_{streamed}"
                argv = ["run", str(folder), "--out", str(o), "--quiet"]
                if streamed:
                    argv += ["--rerun-save", str(tmp / f"{name}.rrd")]
                r = run_child(argv)
                rec = json.loads((o / "run.json").read_text())
                (live if streamed else plain).append(r["process_wall_s"])
                (cpu_live if streamed else cpu_plain).append(r["process_cpu_s"])
                (replay_live if streamed else replay_plain).append(rec["wall_time_s"])
                if streamed:
                    logging.append(rec["timing_s"].get("rerun_logging", float("nan")))
        size = (tmp / f"{name}.rrd").stat().st_size
        med = {k: float(np.median(v)) for k, v in
               {"plain": plain, "live": live, "replay_plain": replay_plain, "replay_live": replay_live}.items()}
        out["cases"][name] = {"wall_s": med["plain"], "wall_with_rerun_s": med["live"],
                              "overhead_pct": 100 * (med["live"] / med["plain"] - 1),
                              "replay_overhead_pct": 100 * (med["replay_live"] / med["replay_plain"] - 1),
                              "cpu_s": float(np.median(cpu_plain)), "cpu_with_rerun_s": float(np.median(cpu_live)),
                              "cpu_overhead_pct": 100 * (np.median(cpu_live) / np.median(cpu_plain) - 1),
                              "paired_overhead_pct": float(np.median(100 * (np.array(live) / np.array(plain) - 1))),
                              "paired_overhead_ci95_pct": paired_interval(plain, live),
                              "rrd_mb": size / 1e6,
                              "logging_s": float(np.median(logging))}
    out["rerun_overhead_pct"] = max(c["overhead_pct"] for c in out["cases"].values())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small versions of each figure, under a minute")
    ap.add_argument("--keep", type=Path, default=None, help="keep the generated cases in this folder")
    ap.add_argument("--only", choices=("startup", "kernel", "panel", "grid", "scaling", "rerun"), action="append",
                    help="measure only these groups (repeatable); default all")
    ap.add_argument("--reps", type=int, default=None,
                    help="alternating repetitions of each case in the rerun group (default 5; 1 with --quick)")
    a = ap.parse_args()
    want = set(a.only or ("startup", "kernel", "panel", "grid", "scaling", "rerun"))
    t0 = time.perf_counter()
    out: dict = {"quick": a.quick, "cpu_count": os.cpu_count()}
    tmp_ctx = tempfile.TemporaryDirectory() if a.keep is None else None
    tmp = Path(tmp_ctx.name) if tmp_ctx else a.keep
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        if "startup" in want:
            out["startup"] = measured(startup_figure, tmp)
            out["startup_s"] = out["startup"]["startup_s"]
        if "kernel" in want:
            out["kernel"] = measured(kernel_figures, a.quick)
            out["kernel_ratio_to_probe"] = out["kernel"]["kernel_ratio_to_probe"]
        if "panel" in want:
            out["panel_cave"] = measured(panel_figures, tmp, a.quick)
            out["panel_cave_160mt_wall_s"] = out["panel_cave"]["wall_s"]
            out["panel_cave_160mt_peak_gb"] = out["panel_cave"]["peak_gb"]
        if "grid" in want:
            out["grid_240m"] = measured(big_grid_figures, tmp, a.quick)
            out["grid_240m_peak_gb"] = out["grid_240m"]["peak_gb"]
        if "scaling" in want:
            out["scaling"] = measured(scaling, a.quick)
        if "rerun" in want:
            out["rerun"] = measured(rerun_overhead, tmp, a.quick, a.reps)
            out["rerun_overhead_pct"] = out["rerun"]["rerun_overhead_pct"]
    finally:
        if tmp_ctx:
            tmp_ctx.cleanup()
    out["benchmark_s"] = time.perf_counter() - t0
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
