"""Configurations that replay alike (`RuleSet.replay_key`, `analysis.alike`): equal keys must
mean bit-identical replays, and a search that reuses them must take the same path."""

from __future__ import annotations

import numpy as np
import pytest

from caveflow.core.analysis.alike import AlikeReplays, ReplayKey
from caveflow.core.analysis.calibrate import FitParameter, search
from caveflow.core.analysis.ensemble import run_ensembles
from caveflow.core.analysis.executor import SerialExecutor
from caveflow.core.inputs.case import load_case
from caveflow.core.inputs.layouts import caving_case
from caveflow.core.model.grid import GridGeometry
from caveflow.core.model.openings import opening_cells, square_cells, widens
from caveflow.core.plugin.registry import load_registry

SHIFTS = 40  # replays of the first shifts only: enough for sectors and worn openings to show


@pytest.fixture(scope="module")
def sector(tmp_path_factory):
    return load_case(caving_case(tmp_path_factory.mktemp("alike") / "case", nx_dp=3, ny_dp=3, seed=3))


def _lateral(reach, side="east", sector_="inside"):
    return ("rules.lateral_dilution.enabled=true", f'rules.lateral_dilution.side="{side}"',
            f'rules.lateral_dilution.sector="{sector_}"', f"rules.lateral_dilution.reach_m={reach}")


def _brow(rate, width=9.0, scope='"all"'):
    return ("rules.brow_wear.enabled=true", f"rules.brow_wear.scope={scope}",
            f"rules.brow_wear.rate_m_per_kt={rate}", f"rules.brow_wear.max_width_m={width}")


def _draws(case, confs):
    ens = run_ensembles(str(case.path), 11, 1, confs, SerialExecutor(), SHIFTS)
    return [e.results[0].draw for e in ens]


def test_reaches_that_take_the_same_cells_replay_alike(sector):
    """Lateral dilution's key is the cells its sector takes: reaches that take the same
    columns (column centres 0.5, 1.5, ... m from the east side), or the same whole cells of
    padding beyond the grid, share it and replay to the bit alike; a reach that takes one
    column more does not share it, and draws otherwise."""
    key = ReplayKey(sector, load_registry(), SHIFTS)
    confs = [_lateral(r) for r in (2.6, 2.9, 3.3, 4.1)] + [_lateral(r, sector_="outside") for r in (1.2, 1.8, 2.4)]
    keys = [key(c) for c in confs]
    assert keys[0] == keys[1] == keys[2] != keys[3]              # 3 columns, then 4
    assert keys[4] == keys[5] != keys[6] and keys[4] != keys[0]  # 2 cells of padding, then 3
    draws = _draws(sector, confs)
    for i in range(len(confs)):
        for j in range(i + 1, len(confs)):
            if keys[i] == keys[j]:
                assert draws[i].equals(draws[j]), (confs[i], confs[j])
    assert not draws[0].equals(draws[3])


def test_a_brow_wear_that_widens_no_opening_replays_as_the_case_without_it(sector):
    """With the draw as scheduled, a rate too slow to take a cell centre beyond any opening in
    the shifts replayed keys as no rule at all, and replays to the bit as the case does; a
    faster one, or one over all shifts, keys as itself and widens openings."""
    key = ReplayKey(sector, load_registry(), SHIFTS)
    first = sector.schedule[sector.schedule["shift"] < np.sort(sector.schedule["shift"].unique())[SHIFTS]]
    most_kt = first.groupby("drawpoint")["tonnes"].sum().max() / 1000.0
    slow, fast = 0.4 / most_kt, 3.0 / most_kt  # a 2 m opening gains cells at 3 m
    assert key(_brow(slow)) == key(()) != key(_brow(fast))
    assert key(_brow(slow, scope='["P00"]')) == key(())
    assert ReplayKey(sector, load_registry(), None)(_brow(slow)) != key(())  # over the whole schedule it does
    base, slow_draw, fast_draw = _draws(sector, [(), _brow(slow), _brow(fast)])
    assert slow_draw.equals(base) and not fast_draw.equals(base)


def test_widens_agrees_with_the_cells_an_opening_gains():
    """`widens` against the cells themselves (the opening as laid and the square worn), on
    random positions and widths away from the grid's sides."""
    rng = np.random.default_rng(4)
    for cell in (1.0, 1.5, 2.5):
        geom = GridGeometry(origin=(cell / 2, cell / 2, 0.5), cell_size=(cell, cell, 1.0), shape=(40, 40, 2))
        for _ in range(300):
            x, y = rng.uniform(15.0, 25.0, 2) * cell
            laid_w = float(rng.choice([cell, 2.0, 2.0 * cell, 3.3, 4.0]))
            worn_w = laid_w + float(rng.uniform(0.0, 3.0 * cell))
            laid = opening_cells(geom, x, y, laid_w, 0)
            gains = len(np.union1d(laid, square_cells(geom, x, y, worn_w, 0))) > len(laid)
            assert widens(geom, x, y, laid_w, worn_w) == gains, (cell, x, y, laid_w, worn_w)


def test_a_search_that_reuses_alike_replays_takes_the_same_path_on_fewer(sector):
    """The reach of a lateral sector fitted twice on the same realisations, with and
    without `AlikeReplays`: the same evaluations in the same order with the same deviances,
    the same result, and fewer replays (the grid takes the reach a whole column at a time)."""
    from caveflow.core.analysis.residuals import Deviance, bin_residuals

    path, executor = str(sector.path), SerialExecutor()
    (base,) = run_ensembles(path, 11, 2, [()], executor, SHIFTS)
    recorded = base.results[0].draw[["shift", "drawpoint", "grade", "dilution_pct", "tonnes"]].iloc[::3]
    recorded = recorded.reset_index(drop=True)
    scaled, ref = bin_residuals(base, recorded)
    objective = Deviance(recorded, ref, scaled)
    params = [FitParameter("rules.lateral_dilution.reach_m", 0.5, 6.0, 3.0)]
    fixed = _lateral(3.0)[:3]
    plain = search(path, 11, 2, executor, params, objective, n_shifts=SHIFTS, base_overrides=fixed,
                   max_evaluations=12)
    alike = AlikeReplays(path, 11, executor, SHIFTS, objective, ReplayKey(sector, load_registry(), SHIFTS))
    reused = search(path, 11, 2, executor, params, objective, n_shifts=SHIFTS, base_overrides=fixed,
                    max_evaluations=12, alike=alike)
    assert plain[:2] == reused[:2]
    assert [(h["overrides"], h["objective"]) for h in plain[2]] == [(h["overrides"], h["objective"]) for h in reused[2]]
    replayed = sum(h["realisations"] for h in reused[2])
    assert alike.alike > 0 and replayed == sum(h["realisations"] for h in plain[2]) - 2 * alike.alike
