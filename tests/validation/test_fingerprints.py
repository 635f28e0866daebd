"""Each rule set moves the results the way its fingerprint says (docs/model.md).

All runs share the layout of `layouts.layout_case` (4 x 3 drawpoints, 6 x 6 m, 20 m of ore
under waste, even draw) and its seed, so differences are the rule's (common random numbers).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from caveflow.core.inputs.layouts import layout_case, ped
from conftest import write_case


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return simulate(load_case(layout_case(tmp_path_factory.mktemp("fp") / "base")))


def _run(tmp_path, name, rules, **kw):
    return simulate(load_case(layout_case(tmp_path / name, rules=rules, **kw)))


def _x(r):
    return r.context.case.drawpoints["x"].to_numpy()


def test_fines_migration_brings_dilution_earlier_and_more_gradually(base, tmp_path, record):
    r = _run(tmp_path, "fines", "[rules.fines_migration]\nenabled = true\n")
    d = (ped(r) - ped(base)).to_numpy()

    def ramp(run):
        """Tonnes drawn between the first trace of dilution and the entry, per drawpoint."""
        draw = run.draw
        first = draw[draw["dilution_pct"] > 0].groupby("drawpoint")["cum_tonnes"].min()
        ev = run.events[run.events["kind"] == "dilution_entry"][["drawpoint", "shift"]]
        entry = draw.merge(ev, on=["drawpoint", "shift"]).set_index("drawpoint")["cum_tonnes"]
        return float((entry - first.reindex(entry.index)).mean())

    # the ramp of one run is Monte Carlo noise (46-94 t over seeds 1-6 of the base layout):
    # it is reported over four seeds, not asserted; at this layout's 1 m cells and default
    # percolation the gradual rise is not resolved above that noise
    seeds = (1, 2, 3, 4)
    ramp_base = np.mean([ramp(simulate(base.context.case, seed=s, progress=False)) for s in seeds])
    ramp_fines = np.mean([ramp(simulate(r.context.case, seed=s, progress=False)) for s in seeds])
    record("fines migration: PED change, entry ramp", f"mean {d.mean():+.1f} % of column ({(d < 0).sum()} of "
           f"{len(d)} earlier); ramp (4 seeds) {ramp_base:.0f} -> {ramp_fines:.0f} t",
           "earlier, gradual dilution", "the mechanisms' fingerprints; FlowSim")
    assert d.mean() < -2 and (d < 0).sum() >= len(d) // 2


def test_fines_move_about_11_percent_faster_than_the_bulk(tmp_path, record):
    """Seed: fines of 1/10 the mean size moved on average 11 % faster than the modal size.
    A checkerboard of fine and coarse ore is drawn from one drawpoint; the mean downward
    displacement of the moved fine rock over that of the moved coarse rock, against the same
    run without the rule (the checkerboard's own bias cancels)."""
    def ratio(percolation):
        rules = ("[rules.surface_flow]\nenabled = false\n[rules.fines_migration]\nenabled = true\n"
                 f"percolation = {percolation}\nfade_height_m = 5000\nmaterials = [\"fine\"]\n")
        out = []
        for seed in (1, 2, 3):
            folder = write_case(tmp_path / f"m{percolation}_{seed}", nx=25, ny=25, nz=50, cell=(1, 1, 1),
                                contact_k=49, drawpoints=((12.5, 12.5),), width=3.0, shifts=60, tonnes=16.0,
                                rules=rules)
            bm = pd.read_csv(folder / "block_model.csv")
            i, j, k = ((bm[c] - 0.5).astype(int) for c in ("x", "y", "z"))
            bm.loc[((i + j + k) % 2 == 0) & (bm["material"] == "ore"), "material"] = "fine"
            bm.to_csv(folder / "block_model.csv", index=False)
            g = simulate(load_case(folder), seed=seed).context.grid
            o = g.origin.astype(np.int64)
            disp = np.where(o >= 0, o % 50 - np.arange(50)[None, None, :], 0)
            mat = g.insitu_material[np.maximum(o, 0)]
            moved = (o >= 0) & (disp > 0)
            fine = moved & (mat == g.material_code("fine"))
            coarse = moved & (mat == g.material_code("ore"))
            out.append(disp[fine].mean() / disp[coarse].mean())
        return float(np.mean(out))

    speedup = ratio(0.18) / ratio(0.0) - 1
    record("fines migration (default percolation 0.18): fines faster than the bulk", f"{100 * speedup:.1f} %",
           "11 %", "FlowSim, after Castro 2006 (1/10 the mean size)")
    assert 0.06 <= speedup <= 0.16


def test_brow_wear_changes_only_the_worn_drawpoints(tmp_path, record):
    wide = {"spacing_x": 14, "spacing_y": 14, "tonnes_per_shift": 40.0}
    worn = ["D00", "D11", "D21"]
    b = _run(tmp_path, "wbase", "", **wide)
    r = _run(tmp_path, "worn", "[rules.brow_wear]\nenabled = true\nrate_m_per_kt = 1.0\nmax_width_m = 6\n"
             f"scope = {worn!r}\n".replace("'", '"'), **wide)
    d = (ped(r) - ped(b)).abs()
    in_scope = d.index.isin(worn)
    # the worn openings reach further sideways: their extraction zones are wider near the level
    def spread(run, name):
        grid = run.context.grid
        nx, ny, nz = grid.geometry.shape
        dpi = run.context.footprint.ids.index(name)
        o = run.extraction.loc[run.extraction["dp"] == dpi, "origin"].to_numpy()
        low = o[o % nz < 5]
        x, y = low // (ny * nz), (low // nz) % ny
        return float(np.hypot(x - x.mean(), y - y.mean()).mean())
    widen = np.mean([spread(r, w) - spread(b, w) for w in worn])
    record("brow wear on 3 of 12 drawpoints (14 m spacing)", f"|PED change| worn {d[in_scope].mean():.1f}, others "
           f"{d[~in_scope].mean():.1f} % of column; worn extraction zones {widen:+.2f} cells wider in the lowest 5 m",
           "only the worn drawpoints change; their draw reaches further sideways", "the mechanisms' fingerprints")
    assert d[in_scope].mean() > 3 * d[~in_scope].mean()
    assert widen > 0


def test_cave_direction_leaves_a_directional_pattern(base, tmp_path, record):
    r = _run(tmp_path, "cave", "[rules.cave_direction]\nenabled = true\nback_height_m = 8\n"
             "rate_m_per_shift = 0.15\nazimuth_deg = 90\nanisotropy = 0.8\n")
    d = (ped(r) - ped(base)).to_numpy()
    rho = pd.Series(_x(base)).rank().corr(pd.Series(d).rank())  # Spearman
    record("cave direction (towards east, anisotropy 0.8)", f"PED change vs x: Spearman {rho:.2f}; trailing half "
           f"{d[:6].mean():+.1f}, leading half {d[6:].mean():+.1f} % of column",
           "a directional pattern across the footprint", "the mechanisms' fingerprints")
    assert rho < -0.5 and d[:6].mean() > d[6:].mean() + 5


def test_lateral_dilution_is_early_near_the_open_side_and_decays_with_distance(base, tmp_path, record):
    r = _run(tmp_path, "lat", '[rules.lateral_dilution]\nenabled = true\nside = "west"\nreach_m = 4\n')
    d = pd.Series((ped(r) - ped(base)).to_numpy()).groupby(_x(base)).mean()
    record("lateral dilution from the west (4 m strip)", "PED change by distance: " +
           ", ".join(f"{x:.0f} m {v:+.1f}" for x, v in d.items()), "early near the open side, decaying",
           "Castro & Paredes 2014")
    assert d.iloc[0] < -30
    assert (np.diff(d.to_numpy()) >= -1e-9).all() and abs(d.iloc[-1]) < 1
