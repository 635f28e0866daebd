"""Climb probabilities of a void: FlowSim's inverse-distance rule (Castro et al. 2009, eqs. 2-4).

A void in cell (i, j, k) swaps with one of the nine cells of the level above: straight up
(p_a), the four sides (p_l) and the four corners (p_c), with weights inversely proportional
to the centre-to-centre distance to the power n:

    p_a = d1^-n / S,  p_l = d2^-n / S,  p_c = d3^-n / S,  S = d1^-n + 4 d2^-n + 4 d3^-n

with d1 = dz, d2 = sqrt(dx^2 + dz^2), d3 = sqrt(dx^2 + dy^2 + dz^2). For anisotropic cells
(dx != dy) the sides along x and along y are at different distances, so there are two side
probabilities, p_lx and p_ly, each taken twice in S. Neighbours that cannot fall (void,
solid, outside the grid) drop out and the kernel renormalises over the rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ClimbProbabilities:
    """The probabilities of the nine upward moves, for a void surrounded by granular cells."""

    p_a: float
    p_lx: float
    p_ly: float
    p_c: float

    @property
    def p_l(self) -> float:
        """The side probability of FlowSim (isotropic cells: p_lx == p_ly)."""
        return 0.5 * (self.p_lx + self.p_ly)

    def table(self) -> np.ndarray:
        """3 x 3 weights indexed [di + 1, dj + 1] (di along x, dj along y); sums to 1."""
        t = np.array([[self.p_c, self.p_lx, self.p_c],
                      [self.p_ly, self.p_a, self.p_ly],
                      [self.p_c, self.p_lx, self.p_c]], dtype=np.float64)
        return t


def climb_probabilities(n: float, dx: float, dy: float, dz: float) -> ClimbProbabilities:
    """Seed eqs. 2-4 for cells of size dx, dy, dz (m) and exponent n (dimensionless, >= 0).

    Examples
    --------
    >>> p = climb_probabilities(2.0, 1.0, 1.0, 1.0)
    >>> round(p.p_a, 4), round(p.p_l, 4), round(p.p_c, 4)
    (0.2308, 0.1154, 0.0769)
    """
    if n < 0 or min(dx, dy, dz) <= 0:
        raise ValueError(f"need n >= 0 and positive cell sizes, got n={n}, cell=({dx}, {dy}, {dz})")
    d1 = dz
    d2x = np.hypot(dx, dz)
    d2y = np.hypot(dy, dz)
    d3 = np.sqrt(dx * dx + dy * dy + dz * dz)
    w = np.array([d1, d2x, d2y, d3], dtype=np.float64) ** -float(n)
    s = w[0] + 2 * w[1] + 2 * w[2] + 4 * w[3]
    return ClimbProbabilities(float(w[0] / s), float(w[1] / s), float(w[2] / s), float(w[3] / s))
