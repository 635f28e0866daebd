"""Tonnes in the columns above drawpoints: in-situ ore at or above each opening's level in its
area of influence (t), and broken tonnes per metre of extracted height (t/m). Whole-grid sums
in numpy, used by the engine's tallies and by rules that scale with height drawn."""

from __future__ import annotations

import numpy as np

from .grid import AIR_MATERIAL, GridState


def _tonnes_at_or_above_level(grid: GridState, influence: np.ndarray, level: np.ndarray,
                              slice_tonnes) -> np.ndarray:
    """Per drawpoint: the sum over its area of influence of a cell tonnage at or above its
    level (t). `slice_tonnes(i)` gives the (ny, nz) tonnages of x-slice i; one slice at a
    time, so no whole-grid temporary is made."""
    nx, _, nz = grid.geometry.shape
    k = np.arange(nz)
    total = np.zeros(len(level))
    for i in range(nx):
        owner = influence[i]
        valid = owner >= 0
        above = k[None, :] >= level[np.where(valid, owner, 0)][:, None]
        col_t = np.where(above, slice_tonnes(i), 0.0).sum(axis=1, dtype=np.float64)
        np.add.at(total, owner[valid], col_t[valid])
    return total


def ore_columns(grid: GridState, dilution_codes: np.ndarray, influence: np.ndarray,
                level: np.ndarray) -> np.ndarray:
    """In-situ ore tonnes at or above each drawpoint's level in its area of influence (t).

    Ore is every material that is neither dilution nor air (solid rock counts: it is ore that
    has not caved yet). Rules that change the in-situ rock at set-up (e.g. an exhausted
    sector of broken waste) are followed by a recount."""
    geom = grid.geometry
    not_ore = np.zeros(len(grid.materials), bool)
    not_ore[dilution_codes] = True
    if AIR_MATERIAL in grid.materials:
        not_ore[grid.material_code(AIR_MATERIAL)] = True
    material = grid.insitu_material.reshape(geom.shape)
    mass = grid.insitu_mass.reshape(geom.shape)
    return _tonnes_at_or_above_level(grid, influence, level,
                                     lambda i: np.where(not_ore[material[i]], 0.0, mass[i].astype(np.float64)))


def tonnes_per_metre(grid: GridState, influence: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Broken tonnes per metre of extracted height of each drawpoint's column (t/m).

    The in-situ mass at or above the drawpoint's level in its area of influence, over the
    height of that column: area x mean broken density. Extracted height (m) is cumulative
    tonnes over this (FlowSim, "FlowSim: a tool for determining drawpoint spacing")."""
    geom = grid.geometry
    nz = geom.shape[2]
    cells = grid.insitu_mass.reshape(geom.shape)
    mass = _tonnes_at_or_above_level(grid, influence, level, lambda i: cells[i])
    owner = influence[influence >= 0]
    height = (nz - level) * geom.cell_size[2]
    return np.where(np.bincount(owner, minlength=len(level)) > 0, mass / height, 0.0)


def column_tonnes(grid: GridState, influence: np.ndarray, level: np.ndarray) -> np.ndarray:
    """In-situ tonnes of every material at or above each drawpoint's level in its area of
    influence (t): all its column holds to be drawn."""
    cells = grid.insitu_mass.reshape(grid.geometry.shape)
    return _tonnes_at_or_above_level(grid, influence, level, lambda i: cells[i])
