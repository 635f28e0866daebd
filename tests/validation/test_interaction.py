"""Neighbouring zones interact only once they overlap (Castro, Trueman & Halim 2007)."""

from __future__ import annotations

import numpy as np

from caveflow.core.analysis.zones import moved_mask, movement_zone
from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from conftest import write_case

NX, NY, NZ = 64, 21, 60
X0 = 12.5


def _run(tmp_path, name, xs):
    folder = write_case(tmp_path / name, nx=NX, ny=NY, nz=NZ, cell=(1.0, 1.0, 1.0), contact_k=40,
                        drawpoints=tuple((x, 10.5) for x in xs), width=2.0, shifts=60, tonnes=10.0,
                        rules="[rules.surface_flow]\nrepose_angle = 45.0\n")
    return simulate(load_case(folder))


def _drawn(r, d):
    return r.extraction.loc[r.extraction["dp"] == d, "origin"].to_numpy()


def test_drawpoints_further_apart_than_the_isolated_zone_draw_independently(tmp_path, record):
    iso = _run(tmp_path, "iso", (X0,))
    zone = movement_zone(iso.context.grid, int(X0), 10)
    assert zone.height < NZ                       # the zone stays inside the broken mass
    wide_gap = zone.width + 4
    far = _run(tmp_path, "far", (X0, X0 + wide_gap))
    near = _run(tmp_path, "near", (X0, X0 + 0.4 * zone.width))

    # far apart: the first drawpoint drew exactly the same rock, in the same order, as alone
    assert np.array_equal(_drawn(far, 0), _drawn(iso, 0))
    assert not (moved_mask(iso.context.grid) & _shifted(moved_mask(iso.context.grid), int(wide_gap))).any()
    # overlapping zones: the neighbour changes what the first drawpoint draws
    same = np.intersect1d(_drawn(near, 0), _drawn(iso, 0)).size / _drawn(iso, 0).size
    record("isolated zones wider apart than their width", "identical extraction (bit for bit); "
           f"at 0.4 x the width {100 * same:.0f} % of the rock drawn is the same",
           "independent unless the zones overlap", "Castro, Trueman & Halim 2007")
    assert same < 0.9


def _shifted(mask, dx):
    """`mask` moved dx cells along x (the isolated zone copied to the neighbour's place)."""
    out = np.zeros_like(mask)
    out[dx:] = mask[:-dx]
    return out
