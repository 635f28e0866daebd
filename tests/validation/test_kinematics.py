"""Without arching the void walk is the kinematic model: zone width grows as sqrt(height)."""

from __future__ import annotations

import numpy as np

from caveflow.core.case import load_case
from caveflow.core.engine import simulate
from caveflow.core.zones import displacement_spread
from conftest import write_case

OFF = "[rules.arching]\nenabled = false\n[rules.surface_flow]\nenabled = false\n"


def test_movement_zone_width_grows_as_the_square_root_of_height(tmp_path, record):
    """Nedderman & Tuzun (1978): void diffusion is a discrete dP/dy = B d2P/dx2, so the lateral
    spread of the velocity (here: of the downward displacement, its time integral) grows as
    sqrt(height); REBOP's W = 3.42 sqrt(H) is the same law. Fit sigma ~ z^b over 5-70 cells."""
    exponents = []
    for seed in (1, 2):
        folder = write_case(tmp_path / f"k{seed}", nx=41, ny=41, nz=80, cell=(1.0, 1.0, 1.0), contact_k=79,
                            drawpoints=((20.5, 20.5),), width=1.0, shifts=10, tonnes=20.0, rules=OFF)
        r = simulate(load_case(folder), seed=seed)  # 100 cells drawn: displacements stay small
        levels = np.arange(5, 70)
        sigma = displacement_spread(r.context.grid, 20, 20, levels)
        exponents.append(np.polyfit(np.log(levels + 0.5), np.log(sigma), 1)[0])
    b = float(np.mean(exponents))
    record("IMZ width vs height exponent, no arching", f"{b:.3f} (seeds {exponents[0]:.3f}, {exponents[1]:.3f})",
           "0.5 +/- 0.1", "Nedderman & Tuzun 1978; REBOP W = 3.42 sqrt(H)")
    assert abs(b - 0.5) <= 0.1, exponents
