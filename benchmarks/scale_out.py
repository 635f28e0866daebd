"""A diagnosis scaled out: its replays on 1 and 2 local worker processes and on a Dask
`LocalCluster` of 2 processes, where the time goes, and the wall time projected for many
workers from what was measured.

For each executor, `diagnose` runs on a case (default: the shipped `concealed_demo`) with
every map of replays timed: each replay's start and end inside its worker, and each map's
size and wall time in the parent. Printed as one JSON object:

* per executor: `wall_s`, `replays`, `maps`, `speedup` over 1 worker, `replay_phase_s`
  (wall inside the maps), `serial_s` (the rest: locating, fitting surfaces, choosing, in the
  parent), `idle_pct` (the share of workers x replay-phase wall when a worker ran no
  replay), `overhead_s_per_replay` (replay-phase wall x workers less the replays' own time,
  per replay: dispatch, pickling, waiting on the slowest of a map), and the verdict (the same
  on every executor, or the benchmark fails);
* `width`: the search's parallel width, the replays of each map (it can run no more at once);
* `projection`: from the 1-worker run's replay times, map by map, the wall on W workers: each
  map's replays dealt longest first to the least loaded worker (LPT), plus the measured serial
  part, plus the per-replay overhead measured on the 2-process cluster; W = 1, 2, 8, 32, 128,
  with the speed-up and the workers' idle share. A projection on paper: it assumes replays
  cost on a cluster node what they cost here, and a scheduler that keeps up.

Usage: python benchmarks/scale_out.py [--case schedules/concealed_demo] [--realisations 4]
       [--max-evaluations 12]
"""

from __future__ import annotations

import argparse
import heapq
import json
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


class Timed:
    """`fn` wrapped to return (result, start, end, pid): the replay's own time, in its worker."""

    def __init__(self, fn) -> None:
        self.fn = fn

    def __call__(self, item):
        t0 = time.time()
        out = self.fn(item)
        return out, t0, time.time(), os.getpid()


class Recording:
    """An executor that times every map of `inner` (see the module docstring)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.name = inner.name
        self.maps: list[dict] = []

    def map(self, fn, items):
        t0 = time.time()
        done = self.inner.map(Timed(fn), items)
        t1 = time.time()
        self.maps.append({"wall_s": t1 - t0, "tasks": [(s, e, pid) for _, s, e, pid in done]})
        return [d[0] for d in done]

    def close(self) -> None:
        self.inner.close()


def diagnosed(case_dir: str, executor, workers: int, realisations: int, max_evaluations: int) -> dict:
    from caveflow.core.diagnosis.diagnose import diagnose
    from caveflow.core.inputs.case import load_case

    case = load_case(case_dir)
    rec = Recording(executor)
    t0 = time.perf_counter()
    try:
        d = diagnose(case, case.recorded, realisations=realisations, executor=rec, max_evaluations=max_evaluations)
    finally:
        rec.close()
    wall = time.perf_counter() - t0
    phase = sum(m["wall_s"] for m in rec.maps)
    busy = sum(e - s for m in rec.maps for s, e, _ in m["tasks"])
    replays = sum(len(m["tasks"]) for m in rec.maps)
    return {"workers": workers, "wall_s": round(wall, 1), "replays": replays, "maps": len(rec.maps),
            "replay_phase_s": round(phase, 1), "serial_s": round(wall - phase, 1),
            "idle_pct": round(100 * (1 - busy / (workers * phase)), 1) if phase else None,
            "overhead_s_per_replay": round((workers * phase - busy) / replays, 4) if replays else None,
            "verdict": d.report["verdict"],
            "_costs": [[e - s for s, e, _ in m["tasks"]] for m in rec.maps]}


def lpt_makespan(costs: list[float], workers: int, overhead: float) -> float:
    """The wall of one map on `workers`: longest first, each to the least loaded worker."""
    loads = [0.0] * min(workers, max(1, len(costs)))
    heapq.heapify(loads)
    for c in sorted(costs, reverse=True):
        heapq.heappush(loads, heapq.heappop(loads) + c + overhead)
    return max(loads)


def project(serial_s: float, maps: list[list[float]], overhead: float, workers: int) -> dict:
    phase = sum(lpt_makespan(m, workers, overhead) for m in maps)
    busy = sum(sum(m) for m in maps)
    wall = serial_s + phase
    return {"workers": workers, "wall_s": round(wall, 1), "idle_pct": round(100 * (1 - busy / (workers * phase)), 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", default=str(REPO / "schedules" / "concealed_demo"))
    ap.add_argument("--realisations", type=int, default=4)
    ap.add_argument("--max-evaluations", type=int, default=12)
    a = ap.parse_args()
    sys.path.insert(0, str(HERE))
    from run import cpu_times, steal_pct  # the other benchmarks' measure of a shared machine

    from caveflow.core.analysis.executor import DaskExecutor, LocalExecutor

    before = cpu_times()
    runs = {}
    runs["local_1"] = diagnosed(a.case, LocalExecutor(1), 1, a.realisations, a.max_evaluations)
    runs["local_2"] = diagnosed(a.case, LocalExecutor(2), 2, a.realisations, a.max_evaluations)
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as client:
        runs["dask_local_cluster_2"] = diagnosed(a.case, DaskExecutor(client), 2, a.realisations, a.max_evaluations)
    verdicts = {r["verdict"] for r in runs.values()}
    assert len(verdicts) == 1, f"the verdict depends on the executor: {runs}"
    one = runs["local_1"]
    for r in runs.values():
        r["speedup"] = round(one["wall_s"] / r["wall_s"], 2)
    costs = one.pop("_costs")
    for r in runs.values():
        r.pop("_costs", None)
    overhead = max(0.0, runs["dask_local_cluster_2"]["overhead_s_per_replay"] or 0.0)
    widths = [len(m) for m in costs]
    projection = [project(one["serial_s"], costs, overhead, w) for w in (1, 2, 8, 32, 128)]
    for p in projection:
        p["speedup"] = round(projection[0]["wall_s"] / p["wall_s"], 2)
    out = {"case": a.case, "realisations": a.realisations, "max_evaluations": a.max_evaluations,
           "cores": os.cpu_count(), "runs": runs,
           "width": {"maps": len(widths), "min": min(widths), "median": sorted(widths)[len(widths) // 2],
                     "max": max(widths), "replay_s_median": round(sorted(c for m in costs for c in m)[
                         sum(widths) // 2], 3)},
           "projection": {"overhead_s_per_replay": round(overhead, 4), "serial_s": one["serial_s"],
                          "by_workers": projection},
           "cpu_steal_pct": steal_pct(before, cpu_times())}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
