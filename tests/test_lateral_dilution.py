"""lateral_dilution: a side strip or polygon of broken waste beside the footprint."""

from __future__ import annotations

import numpy as np

from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from conftest import run_cli, write_case


def _run(tmp_path, name, rules):
    folder = write_case(tmp_path / name, nx=24, ny=8, nz=24, contact_k=20,
                        drawpoints=((3.0, 4.0), (9.0, 4.0), (15.0, 4.0), (21.0, 4.0)),
                        shifts=100, tonnes=3.0, rules=rules)
    return simulate(load_case(folder))


def _ped(r):
    """PED (% of column) per drawpoint; infinity where dilution never entered."""
    ev = r.events
    return ev[ev["kind"] == "dilution_entry"].set_index("drawpoint")["value"].reindex(
        ["DP1", "DP2", "DP3", "DP4"]).fillna(np.inf)


def test_west_sector_dilutes_the_west_drawpoints_first_and_the_ore_columns_are_recounted(tmp_path):
    base = _run(tmp_path, "base", "")
    lat = _run(tmp_path, "lat", '[rules.lateral_dilution]\nenabled = true\nside = "west"\nreach_m = 2\n')
    g = lat.context.grid
    waste = g.material_code("waste")
    assert (g.insitu_material.reshape(g.geometry.shape)[:2] == waste).all()
    assert lat.context.footprint.ore_column_t[0] < base.context.footprint.ore_column_t[0]
    np.testing.assert_allclose(lat.context.footprint.ore_column_t[1:], base.context.footprint.ore_column_t[1:])
    p0, p1 = _ped(base), _ped(lat)
    assert p1["DP1"] < 10.0 and not p0["DP1"] < 10.0   # early dilution beside the old sector ...
    d0, d1 = (r.draw[r.draw["drawpoint"] == "DP4"].reset_index(drop=True) for r in (base, lat))
    assert d0["grade"].equals(d1["grade"])              # ... none far from it


def test_polygon_sector_and_floor(tmp_path):
    lat = _run(tmp_path, "poly", "[rules.lateral_dilution]\nenabled = true\nfloor_m = 5\n"
               "polygon = [[20, 0], [24, 0], [24, 8], [20, 8]]\n")
    g = lat.context.grid
    mat = g.insitu_material.reshape(g.geometry.shape)
    waste = g.material_code("waste")
    assert (mat[20:, :, 10:] == waste).all() and (mat[20:, :, :10] != waste).all()
    assert (mat[:20, :, :20] != waste).all()


def test_bad_side_is_a_case_error(tmp_path):
    folder = write_case(tmp_path / "c", rules='[rules.lateral_dilution]\nenabled = true\nside = "up"\n')
    p = run_cli("check", str(folder))
    assert p.returncode == 2 and "side must be one of" in p.stderr and "rules.lateral_dilution" in p.stderr
    assert "south-west" in p.stderr


def test_a_sector_outside_the_block_model_extends_the_grid_and_leaves_the_users_cells(tmp_path):
    """`sector = "outside"`: the old sector lies beyond the grid's side; the grid is extended by
    reach_m (whole cells) of broken dilution over its whole height, and every cell of the
    user's model is as it was."""
    import numpy as np

    from caveflow.core.engine.simulate import simulate
    from caveflow.core.inputs.block_model import Padding, padded
    from caveflow.core.inputs.case import load_case
    from conftest import write_case

    case_dir = write_case(tmp_path / "case", shifts=120, drawpoints=((1.5, 4.0), (9.0, 4.0)))
    case = load_case(case_dir)
    bm = case.block_model
    west = padded(bm, (Padding("west", 3, "waste", 0.2),))
    assert west is padded(bm, (Padding("west", 3, "waste", 0.2),))  # one object: the footprint is kept
    nx, ny, nz = bm.geometry.shape
    assert west.geometry.shape == (nx + 3, ny, nz)
    assert west.geometry.origin[0] == bm.geometry.origin[0] - 3 * bm.geometry.cell_size[0]
    m3 = west.material.reshape(west.geometry.shape)
    assert (m3[:3] == bm.materials.index("waste")).all()
    assert (m3[3:] == bm.material.reshape(bm.geometry.shape)).all()
    assert np.allclose(west.grade.reshape(west.geometry.shape)[:3], 0.2)
    north = padded(bm, (Padding("north", 2, "waste", 0.0),))
    assert north.geometry.shape == (nx, ny + 2, nz) and north.geometry.origin == bm.geometry.origin

    on = ["rules.lateral_dilution.enabled=true", 'rules.lateral_dilution.side="west"', "rules.lateral_dilution.reach_m=2.5"]
    inside = simulate(load_case(case_dir, on), seed=1)
    outside = simulate(load_case(case_dir, on + ['rules.lateral_dilution.sector="outside"']), seed=1)
    base = simulate(load_case(case_dir), seed=1)
    assert outside.context.grid.geometry.shape == (nx + 3, ny, nz)   # 2.5 m on 1 m cells: 3 cells
    assert inside.context.grid.geometry.shape == bm.geometry.shape
    # the user's cells are untouched outside, turned to waste inside
    user = outside.context.grid.insitu_material.reshape(outside.context.grid.geometry.shape)[3:]
    assert (user == bm.material.reshape(bm.geometry.shape)).all()
    dil = {name: r.draw[r.draw["drawpoint"] == "DP1"]["dilution_pct"].mean()
           for name, r in (("base", base), ("inside", inside), ("outside", outside))}
    assert dil["outside"] > dil["base"] + 5, dil  # DP1, 1.5 m from the west edge, draws the old sector's waste


def test_a_corner_sector_is_both_sides_strips_inside_and_both_sides_padding_outside(tmp_path):
    """`side = "south-west"`: the strips along the south and the west side; beyond the grid,
    both sides are extended (north-south first, so the corner's square is held too)."""
    from caveflow.core.inputs.block_model import Padding, padded
    from caveflow.plugins.lateral_dilution import LateralDilution, sector_columns

    case_dir = write_case(tmp_path / "case", nx=12, ny=10, nz=12, contact_k=8, shifts=20,
                          drawpoints=((1.5, 1.5), (6.0, 1.5), (1.5, 6.0), (9.0, 8.0)))
    case = load_case(case_dir)
    geom = case.block_model.geometry
    sw = sector_columns(geom, "south-west", 2.0, None)
    assert (sw == (sector_columns(geom, "south", 2.0, None) | sector_columns(geom, "west", 2.0, None))).all()
    assert sw[:2].all() and sw[:, :2].all() and not sw[2:, 2:].any()
    assert LateralDilution.acts_on(case, {"side": "south-west"}) == ["DP1", "DP2", "DP3"]
    assert LateralDilution.acts_on(case, {"side": "north-east"}) == ["DP4"]

    on = ["rules.lateral_dilution.enabled=true", 'rules.lateral_dilution.side="south-west"',
          "rules.lateral_dilution.reach_m=2", 'rules.lateral_dilution.sector="outside"']
    run = simulate(load_case(case_dir, on), seed=1)
    nx, ny, nz = geom.shape
    g = run.context.grid
    assert g.geometry.shape == (nx + 2, ny + 2, nz)
    expected = padded(case.block_model, (Padding("south", 2, "waste", 0.0), Padding("west", 2, "waste", 0.0)))
    assert g.geometry.shape == expected.geometry.shape and g.geometry.origin == expected.geometry.origin
    mat = g.insitu_material.reshape(g.geometry.shape)
    waste = g.material_code("waste")
    assert (mat[:2] == waste).all() and (mat[:, :2] == waste).all()      # both strips and the corner square
    user = case.block_model.material.reshape(geom.shape)
    assert (mat[2:, 2:] == user).all()                                   # the user's cells as they were


def test_the_diagnosis_tries_a_corner_only_where_the_two_best_sides_meet():
    from caveflow.plugins.lateral_dilution import LateralDilution, corner_of

    assert corner_of("west", "south") == "south-west" and corner_of("north", "east") == "north-east"
    assert corner_of("west", "east") is None and corner_of("north", "north") is None
    tried = [({"side": "west", "sector": "outside"}, 10.0), ({"side": "west", "sector": "inside"}, 11.0),
             ({"side": "north", "sector": "inside"}, 12.0), ({"side": "east", "sector": "inside"}, 30.0)]
    assert LateralDilution.diagnosis_alternatives(tried) == [{"side": "north-west", "sector": "outside"}]
    opposite = [tried[0], ({"side": "east", "sector": "inside"}, 11.5), tried[2]]
    assert LateralDilution.diagnosis_alternatives(opposite) == []


def test_the_reach_is_searched_to_two_drawpoint_spacings_and_at_least_12_m(tmp_path):
    """A 6 m spacing (the shipped sectors, the trials) keeps the 1-12 m search; a panel's 25 m
    spacing lets the fit reach 50 m, where its old sectors lie."""
    from caveflow.core.diagnosis.diagnose import fit_parameters
    from caveflow.plugins.lateral_dilution import LateralDilution

    near = load_case(write_case(tmp_path / "near", nx=12, ny=12, drawpoints=((3.0, 3.0), (9.0, 3.0), (3.0, 9.0))))
    (reach,) = fit_parameters(LateralDilution, near)
    assert (reach.lower, reach.upper) == (1.0, 12.0)
    far = load_case(write_case(tmp_path / "far", nx=60, ny=60, drawpoints=((5.0, 5.0), (30.0, 5.0), (5.0, 30.0))))
    (reach,) = fit_parameters(LateralDilution, far)
    assert (reach.lower, reach.upper) == (1.0, 50.0)
