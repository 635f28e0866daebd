"""Movement and extraction zones measured from a run's own state (IMZ, IEZ; Castro et al. 2007).

Every cell carries the in-situ index of the rock in it (`GridState.origin`), so what moved
and where drawn rock came from are read off the grid, not tracked separately:

* the isolated movement zone (IMZ) is the set of cells whose rock is not its own in-situ
  rock any more (something moved through it), voids and air included;
* the isolated extraction zone (IEZ) is the set of in-situ cells whose rock was drawn;
* the downward displacement of each rock (in-situ level minus present level, cells) is the
  kinematic model's integrated velocity field; its lateral spread at each height is the
  width the kinematic model predicts to grow as sqrt(height) (Nedderman & Tuzun 1978).

Widths are in cells along the grid axes through a drawpoint's axis; heights in cells above
the extraction level. Multiply by the cell size for metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..model.grid import GridState
from ..plugin.hookspecs import hookimpl


def moved_mask(grid: GridState) -> np.ndarray:
    """Cells (nx, ny, nz) whose present rock is not their own in-situ rock."""
    own = np.arange(grid.geometry.n_cells, dtype=np.int64).reshape(grid.geometry.shape)
    return grid.origin.astype(np.int64) != own


@dataclass(frozen=True)
class ZoneSize:
    """Height (cells above the level) and greatest width (cells) of a zone, with the width per level."""

    height: int
    width: float
    width_by_level: np.ndarray


def _size(mask: np.ndarray, ci: int, cj: int, level: int) -> ZoneSize:
    """Size of a zone mask (nx, ny, nz) around the column (ci, cj): at each level the mean of
    its extents along x (through cj) and y (through ci)."""
    nz = mask.shape[2]
    widths = np.zeros(nz)
    for k in range(level, nz):
        ex = np.flatnonzero(mask[:, cj, k])
        ey = np.flatnonzero(mask[ci, :, k])
        wx = ex.max() - ex.min() + 1 if len(ex) else 0
        wy = ey.max() - ey.min() + 1 if len(ey) else 0
        widths[k] = 0.5 * (wx + wy)
    occupied = np.flatnonzero(mask.any(axis=(0, 1))[level:])
    height = int(occupied.max()) + 1 if len(occupied) else 0
    return ZoneSize(height, float(widths.max()), widths[level:])


def movement_zone(grid: GridState, ci: int, cj: int, level: int = 0) -> ZoneSize:
    """Size of the movement zone around column (ci, cj) above `level`."""
    return _size(moved_mask(grid), ci, cj, level)


def extraction_zone(grid: GridState, drawn_origins: np.ndarray, ci: int, cj: int,
                    level: int = 0) -> ZoneSize:
    """Size of the extraction zone: the in-situ cells whose rock is in `drawn_origins`."""
    mask = np.zeros(grid.geometry.n_cells, bool)
    mask[np.asarray(drawn_origins, np.int64)] = True
    return _size(mask.reshape(grid.geometry.shape), ci, cj, level)


def displacement_spread(grid: GridState, ci: int, cj: int, levels: np.ndarray) -> np.ndarray:
    """Lateral spread (cells) of the downward displacement at each level in `levels`.

    sigma(k)^2 = sum w r^2 / sum w over the cells of level k, w the downward displacement of
    the rock there (in-situ level minus k), r its horizontal distance from column (ci, cj).
    For void diffusion (the kinematic model) sigma^2 grows linearly with height."""
    nx, ny, nz = grid.geometry.shape
    origin = grid.origin.astype(np.int64)
    k_now = np.arange(nz)[None, None, :]
    disp = np.where(origin >= 0, origin % nz - k_now, 0).astype(float)
    ii, jj = np.meshgrid(np.arange(nx) - ci, np.arange(ny) - cj, indexing="ij")
    r2 = (ii**2 + jj**2).astype(float)
    out = np.full(len(levels), np.nan)
    for n, k in enumerate(levels):
        w = np.clip(disp[:, :, k], 0, None)
        if w.sum() > 0:
            out[n] = np.sqrt((w * r2).sum() / w.sum())
    return out


class ZoneWidthAtHeight:
    """Run observer: the movement zone's width (cells) the first time its height reaches
    `height` cells, around column (ci, cj); `width` stays None if it never does."""

    def __init__(self, ci: int, cj: int, height: int) -> None:
        self.ci, self.cj, self.height = ci, cj, height
        self.width: float | None = None

    @hookimpl
    def caveflow_shift_finished(self, run, tally):
        if self.width is None:
            z = movement_zone(run.grid, self.ci, self.cj)
            if z.height >= self.height:
                self.width = z.width


def flow_zone_ratio(folder: Path, *, n: float, threshold: int, seed: int, opening: int = 3,
                    stage: int = 6) -> float | None:
    """Flow-zone width over drawpoint width for isolated draw with exponent `n` and arching
    `threshold`, taken when the movement zone first reaches `stage` opening widths high (the
    validation's measure against Sanchez, Castro & Palma 2019); None if it never gets there."""
    from ..engine.simulate import simulate
    from ..inputs.case import load_case
    from ..inputs.layouts import isolated_case
    from ..plugin.registry import load_registry

    size = 41
    case = isolated_case(folder, size=size, nz=max(40, stage * opening + 10), width=float(opening), n=n,
                         rules=f"[rules.surface_flow]\nenabled = false\n[rules.arching]\nthreshold = {threshold}\n")
    registry = load_registry()
    probe = ZoneWidthAtHeight(size // 2, size // 2, stage * opening)
    registry.manager.register(probe)
    simulate(load_case(case), seed=seed, registry=registry)
    return None if probe.width is None else probe.width / opening


def kinematic_growth(folder: Path, *, seed: int, levels: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """Isolated draw of 100 cells from a one-cell opening with arching and surface flow off;
    return the exponent b of the fit sigma ~ height^b of `displacement_spread` over `levels`
    (default 5-69 cells) and the spreads. The kinematic model (Nedderman & Tuzun 1978) says 0.5.
    So little is drawn that displacements stay small against the heights measured."""
    from ..engine.simulate import simulate
    from ..inputs.case import load_case
    from ..inputs.layouts import isolated_case

    levels = np.arange(5, 70) if levels is None else np.asarray(levels)
    size = 41
    case = isolated_case(folder, size=size, nz=80, width=1.0, shifts=10, tonnes_per_shift=20.0,
                         rules="[rules.arching]\nenabled = false\n[rules.surface_flow]\nenabled = false\n")
    grid = simulate(load_case(case), seed=seed).context.grid
    sigma = displacement_spread(grid, size // 2, size // 2, levels)
    return float(np.polyfit(np.log(levels + 0.5), np.log(sigma), 1)[0]), sigma
