"""Void steps per second of caveflow's kernel, as a ratio to the shared limit probe.

Runs `shared/bench/limit_probe.py` (the simplest possible void walk: the ceiling) and
caveflow's `draw_shift` on the same grid size in the same invocation, and prints one JSON
line. caveflow's walk does more per step than the probe: it renormalises the nine weights
over the neighbours that can fall, keeps the grid's state and origin fields, and with arching
counts the 3x3x2 neighbourhood and wakes stalled voids. The probe runs on all threads;
caveflow's kernel is single-threaded (results must not depend on thread count), so the
ratio is also reported per thread.

Usage: python benchmarks/kernel_speed.py [--cells NX NY NZ] [--voids N]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numba
import numpy as np

from caveflow.core.flow_probabilities import climb_probabilities
from caveflow.core.kernel_builder import load_kernel

REPO = Path(__file__).resolve().parents[1]
PROBE = REPO.parent / "shared" / "bench" / "limit_probe.py"


def caveflow_steps_per_s(cells, voids: int, gates: list[str], threshold: float) -> dict:
    nx, ny, nz = cells
    kernel = load_kernel(gates)
    rng = np.random.default_rng(0)
    # drawpoints with 2 x 2 openings on a 4-cell grid over the footprint
    ii, jj = np.meshgrid(np.arange(1, nx - 1, 4), np.arange(1, ny - 1, 4), indexing="ij")
    ii, jj = ii.ravel(), jj.ravel()
    openings = np.stack([((ii + a) * ny + (jj + b)) * nz for a in (0, 1) for b in (0, 1)], axis=1).astype(np.int64)
    n_dp = len(openings)
    weights = climb_probabilities(2.0, 1.0, 1.0, 1.0).table()
    params = (np.array([threshold]),)

    def run(n):
        state = np.zeros((nx, ny, nz), np.int8)
        origin = np.arange(nx * ny * nz, dtype=np.int32).reshape(nx, ny, nz)
        mass = np.ones(nx * ny * nz, np.float32)
        order = rng.integers(0, n_dp, n).astype(np.int64)
        owed = np.bincount(order, minlength=n_dp).astype(float)
        queued = np.zeros((nx, ny, nz) if gates else (1, 1, 1), np.uint8)
        log_dp = np.empty(n + 4 * n_dp + 64, np.int32)
        log_o = np.empty_like(log_dp)
        t = time.perf_counter()
        _, steps, _ = kernel.draw_shift(state, origin, mass, weights, openings, order, owed,
                                        np.zeros(n_dp, np.int64), np.uint64(1), params, queued,
                                        log_dp, log_o, np.zeros(n_dp, np.int64), np.zeros(n_dp, np.uint8))
        return steps, time.perf_counter() - t

    run(1000)  # compile / load from cache
    steps, dt = run(voids)
    return {"void_steps_per_s": steps / dt, "steps": int(steps), "seconds": dt}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, nargs=3, default=[150, 75, 80])
    ap.add_argument("--voids", type=int, default=100_000)
    a = ap.parse_args()
    out: dict = {"cells": a.cells, "voids": a.voids, "threads": numba.config.NUMBA_NUM_THREADS}
    if PROBE.exists():
        res = subprocess.run([sys.executable, str(PROBE), "--cells", *map(str, a.cells), "--voids", str(a.voids)],
                             capture_output=True, text=True, check=True)
        out["probe"] = json.loads(res.stdout)
    bare = caveflow_steps_per_s(a.cells, a.voids, [], 1)
    arching = caveflow_steps_per_s(a.cells, a.voids, ["caveflow.plugins.arching:void_may_climb"], 3)
    out["caveflow_bare"] = bare
    out["caveflow_arching_3"] = arching
    if "probe" in out:
        p = out["probe"]["void_steps_per_s"]
        out["kernel_ratio_to_probe"] = bare["void_steps_per_s"] / p
        out["kernel_ratio_to_probe_per_thread"] = bare["void_steps_per_s"] / (p / out["probe"]["threads"])
        out["arching_ratio_to_probe"] = arching["void_steps_per_s"] / p
    print(json.dumps(out))


if __name__ == "__main__":
    main()
