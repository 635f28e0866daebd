"""With the shipped defaults the flow zone is 2.7-3 times the drawpoint width."""

from __future__ import annotations

import numpy as np

from caveflow.core.case import DEFAULTS, load_case
from caveflow.core.engine import simulate
from caveflow.core.hookspecs import hookimpl
from caveflow.core.registry import load_registry
from caveflow.core.zones import movement_zone
from caveflow.plugins.arching import Arching
from conftest import write_case

OPENING_CELLS = 3
STAGE = 6  # measured when the movement zone first reaches 6 opening widths high


class _FirstReach:
    """Observer: the movement zone's width when its height first reaches the stage."""

    def __init__(self, centre: int, height: int) -> None:
        self.centre, self.height, self.width = centre, height, None

    @hookimpl
    def caveflow_shift_finished(self, run, tally):
        if self.width is None:
            z = movement_zone(run.grid, self.centre, self.centre)
            if z.height >= self.height:
                self.width = z.width


def test_flow_zone_is_2_7_to_3_drawpoint_widths_with_the_default_n_and_threshold(tmp_path, record):
    """Sanchez, Castro & Palma (2019, IJRMMS 114): flow-zone width 2.7-3 x the drawpoint
    width in a physical model. caveflow's zones keep widening with mass drawn (as Castro et
    al. 2007 found for the IMZ), so the ratio is taken at a stated stage: when the isolated
    movement zone first reaches 6 drawpoint widths high. Calibration (benchmarks/validation.py
    sweeps n 2-4 and threshold 2-5) chose the shipped defaults n = 2, threshold = 4."""
    n, threshold = DEFAULTS["flow"]["n"], next(p.default for p in Arching.parameters)
    assert (n, threshold) == (2.0, 4)
    ratios = []
    for seed in range(1, 9):
        folder = write_case(tmp_path / f"f{seed}", nx=41, ny=41, nz=40, cell=(1.0, 1.0, 1.0), contact_k=39,
                            drawpoints=((20.5, 20.5),), width=float(OPENING_CELLS), shifts=70, tonnes=8.0,
                            rules="[rules.surface_flow]\nenabled = false\n")
        registry = load_registry()
        probe = _FirstReach(20, STAGE * OPENING_CELLS)
        registry.manager.register(probe)
        simulate(load_case(folder), seed=seed, registry=registry)
        assert probe.width is not None
        ratios.append(probe.width / OPENING_CELLS)
    mean = float(np.mean(ratios))
    record("flow-zone width / drawpoint width (n 2, threshold 4)",
           f"{mean:.2f} (8 seeds, {min(ratios):.2f}-{max(ratios):.2f})", "2.7-3", "Sanchez, Castro & Palma 2019")
    assert 2.7 <= mean <= 3.0, ratios
