"""With the shipped defaults the flow zone is 2.7-3 times the drawpoint width."""

from __future__ import annotations

import numpy as np
import pytest

from caveflow.core.analysis.zones import flow_zone_ratio
from caveflow.core.inputs.case import DEFAULTS
from caveflow.plugins.arching import Arching


@pytest.mark.long(17)
def test_flow_zone_is_2_7_to_3_drawpoint_widths_with_the_default_n_and_threshold(tmp_path, record):
    """Sanchez, Castro & Palma (2019, IJRMMS 114): flow-zone width 2.7-3 x the drawpoint
    width in a physical model. caveflow's zones keep widening with mass drawn (as Castro et
    al. 2007 found for the IMZ), so the ratio is taken at a stated stage: when the isolated
    movement zone first reaches 6 drawpoint widths high (`zones.flow_zone_ratio`). Calibration
    (benchmarks/validation.py sweeps n 2-4 and threshold 2-5) chose the shipped defaults
    n = 2, threshold = 4. Sixteen seeds: the widths come in steps of 1/6 of the opening and
    eight seeds put the mean within 0.1 of the band's edge (seeds 1-32: 2.89 +/- 0.04)."""
    n, threshold = DEFAULTS["flow"]["n"], next(p.default for p in Arching.parameters)
    assert (n, threshold) == (2.0, 4)
    ratios = [flow_zone_ratio(tmp_path / f"f{seed}", n=n, threshold=threshold, seed=seed) for seed in range(1, 17)]
    assert None not in ratios
    mean = float(np.mean(ratios))
    record("flow-zone width / drawpoint width (n 2, threshold 4)",
           f"{mean:.2f} ({len(ratios)} seeds, {min(ratios):.2f}-{max(ratios):.2f})", "2.7-3", "Sanchez, Castro & Palma 2019")
    assert 2.7 <= mean <= 3.0, ratios
