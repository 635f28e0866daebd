"""Without arching the void walk is the kinematic model: zone width grows as sqrt(height)."""

from __future__ import annotations

import numpy as np

from caveflow.core.analysis.zones import kinematic_growth


def test_movement_zone_width_grows_as_the_square_root_of_height(tmp_path, record):
    """Nedderman & Tuzun (1978): void diffusion is a discrete dP/dy = B d2P/dx2, so the lateral
    spread of the velocity (here: of the downward displacement, its time integral) grows as
    sqrt(height); REBOP's W = 3.42 sqrt(H) is the same law. Fit sigma ~ z^b over 5-70 cells
    (`zones.kinematic_growth`)."""
    exponents = [kinematic_growth(tmp_path / f"k{seed}", seed=seed)[0] for seed in (1, 2)]
    b = float(np.mean(exponents))
    record("IMZ width vs height exponent, no arching", f"{b:.3f} (seeds {exponents[0]:.3f}, {exponents[1]:.3f})",
           "0.5 +/- 0.1", "Nedderman & Tuzun 1978; REBOP W = 3.42 sqrt(H)")
    assert abs(b - 0.5) <= 0.1, exponents
