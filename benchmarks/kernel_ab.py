"""Void steps per second of two versions of the walk, back to back in one process.

For kernel work: machine load moves absolute speeds by a third between runs, so a change
is judged against the version before it, alternating, on the same grid and draws (150 x 75
x 80 cells, 100,000 draws from 2 x 2 openings, as `run.py`'s kernel figure), bare walk and
with FlowSim's arching at threshold 4. Give two copies of `core/engine/kernel_template.py`.

Usage: python benchmarks/kernel_ab.py BEFORE.py AFTER.py [--reps 4]
"""

from __future__ import annotations

import argparse
import importlib.util
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from caveflow.core.engine.kernel_builder import queue_bits
from caveflow.core.model.flow_probabilities import climb_probabilities

CELLS = (150, 75, 80)


def load(path: Path, name: str, folder: Path):
    """Import a copy of a kernel template under its own module name (numba caches per file)."""
    copy = folder / f"{name}.py"
    shutil.copy(path, copy)
    spec = importlib.util.spec_from_file_location(name, copy)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def walk(kernel, draws: int, threshold: int, seed: int = 1) -> tuple[int, float]:
    """`draws` draws at random drawpoints on a fresh benchmark grid: (void steps, seconds)."""
    nx, ny, nz = CELLS
    ii, jj = np.meshgrid(np.arange(1, nx - 1, 4), np.arange(1, ny - 1, 4), indexing="ij")
    ii, jj = ii.ravel(), jj.ravel()
    openings = np.stack([((ii + a) * ny + (jj + b)) * nz for a in (0, 1) for b in (0, 1)], axis=1).astype(np.int64)
    n_dp = len(openings)
    rng = np.random.default_rng(seed)
    state = np.zeros(CELLS, np.int8)
    origin = np.arange(state.size, dtype=np.int32).reshape(CELLS)
    order = rng.integers(0, n_dp, draws).astype(np.int64)
    owed = np.bincount(order, minlength=n_dp).astype(float)
    counts = np.zeros(state.size if threshold else 1, getattr(kernel, "COUNT_DTYPE", np.uint8))
    if threshold:
        kernel.void_counts(state, counts)
    log = np.empty(draws + 4 * n_dp + 64, np.int32)
    t = time.perf_counter()
    _, steps, *_ = kernel.draw_shift(state, origin, np.ones(1, np.float32), climb_probabilities(2.0, 1, 1, 1).table(),
                                     openings, order, owed, np.zeros(n_dp, np.int64), np.uint64(seed), (np.zeros(1),),
                                     queue_bits(state.size if threshold else 1), log, np.empty_like(log),
                                     np.zeros(n_dp, np.int64), np.zeros(n_dp, np.uint8), counts, threshold,
                                     np.ones(n_dp, np.uint8), -(1 << 40), 1 << 40, 0, np.zeros(1, np.uint8))
    return int(steps), time.perf_counter() - t


def steps_per_s(kernel, draws: int, threshold: int) -> float:
    steps, seconds = walk(kernel, draws, threshold)
    return steps / seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--reps", type=int, default=4)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        kernels = {"before": load(a.before, "kernel_ab_before", Path(d)),
                   "after": load(a.after, "kernel_ab_after", Path(d))}
        for k in kernels.values():  # compile
            steps_per_s(k, 500, 0)
            steps_per_s(k, 500, 4)
        speeds: dict[tuple[str, int], list[float]] = {}
        for _ in range(a.reps):
            for name, k in kernels.items():
                for thr in (0, 4):
                    speeds.setdefault((name, thr), []).append(steps_per_s(k, 100_000, thr))
    for thr in (0, 4):
        b, f = (float(np.median(speeds[(n, thr)])) for n in ("before", "after"))
        what = "bare walk" if thr == 0 else "arching, threshold 4"
        print(f"{what}: before {b / 1e6:.2f}, after {f / 1e6:.2f} M steps/s (median of {a.reps}); "
              f"after/before {f / b:.3f}")


if __name__ == "__main__":
    main()
