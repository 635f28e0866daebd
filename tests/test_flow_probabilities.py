"""Climb probabilities against FlowSim's formula (Castro et al. 2009, eqs. 2-4)."""

import math

import numpy as np
import pytest

from caveflow.core.model.flow_probabilities import climb_probabilities


@pytest.mark.parametrize("n", [0.0, 1.0, 2.0, 4.5])
@pytest.mark.parametrize("cell", [(1.0, 1.0, 1.0), (2.5, 2.5, 1.25), (5.0, 5.0, 5.0)])
def test_isotropic_matches_seed_formula(n, cell):
    dx, dy, dz = cell
    d1, d2, d3 = dz, math.hypot(dx, dz), math.sqrt(dx * dx + dy * dy + dz * dz)
    s = d1 ** -n + 4 * d2 ** -n + 4 * d3 ** -n
    p = climb_probabilities(n, dx, dy, dz)
    assert p.p_a == pytest.approx(d1 ** -n / s, rel=1e-12)
    assert p.p_l == pytest.approx(d2 ** -n / s, rel=1e-12)
    assert p.p_c == pytest.approx(d3 ** -n / s, rel=1e-12)
    assert p.p_lx == pytest.approx(p.p_ly)


def test_unit_cube_n2_reference_values():
    # d = 1, sqrt 2, sqrt 3 -> weights 1, 1/2, 1/3; S = 1 + 2 + 4/3 = 13/3
    p = climb_probabilities(2.0, 1.0, 1.0, 1.0)
    assert (p.p_a, p.p_l, p.p_c) == pytest.approx((3 / 13, 1.5 / 13, 1 / 13))


def test_anisotropic_cells_weight_the_nearer_side_more():
    dx, dy, dz, n = 2.0, 4.0, 1.0, 3.0
    p = climb_probabilities(n, dx, dy, dz)
    w = np.array([dz, math.hypot(dx, dz), math.hypot(dy, dz), math.sqrt(dx * dx + dy * dy + dz * dz)]) ** -n
    s = w[0] + 2 * w[1] + 2 * w[2] + 4 * w[3]
    assert (p.p_a, p.p_lx, p.p_ly, p.p_c) == pytest.approx(tuple(w / s))
    assert p.p_lx > p.p_ly  # the x-sides are nearer
    t = p.table()
    assert t.sum() == pytest.approx(1.0)
    assert t[0, 1] == t[2, 1] == pytest.approx(p.p_lx)  # (di = +-1, dj = 0): sides along x
    assert t[1, 0] == t[1, 2] == pytest.approx(p.p_ly)


def test_n_zero_is_uniform_and_large_n_goes_straight_up():
    assert climb_probabilities(0.0, 1, 1, 1).table() == pytest.approx(np.full((3, 3), 1 / 9))
    assert climb_probabilities(40.0, 1, 1, 1).p_a > 0.999


def test_rejects_bad_input():
    with pytest.raises(ValueError):
        climb_probabilities(-1.0, 1, 1, 1)
    with pytest.raises(ValueError):
        climb_probabilities(2.0, 0.0, 1, 1)
