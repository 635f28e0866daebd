"""Shut-off and draw strategies on tiny cases: the economic shut-off, the three draw rules,
and `caveflow strategies` with its common random numbers."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from caveflow.core.cli import main
from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from caveflow.core.model.columns import tonnes_per_metre
from conftest import write_case

ECONOMICS = "[economics]\nmetal_price = 10000\nmetallurgical_recovery = 1.0\ncost_per_t = 50\n"  # break-even 0.5


def run(folder, **kw):
    return simulate(load_case(write_case(folder, **kw)))


def test_economic_shut_off_waits_for_its_tolerance_of_losing_shifts(tmp_path):
    results = {}
    for n in (1, 6):
        extra = f"[shut_off]\neconomic = true\ntolerance_shifts = {n}\n{ECONOMICS}"
        r = results[n] = run(tmp_path / f"t{n}", shifts=200, extra=extra)
        shut = r.events[r.events["kind"] == "shut_off"]
        assert len(shut) == 2 and all("negative for" in d for d in shut["detail"])
        for s in shut.itertuples():
            mine = r.draw[r.draw["drawpoint"] == s.drawpoint]
            drawn = mine[(mine["shift"] <= s.shift) & (mine["tonnes"] > 0)]
            value = drawn["tonnes"] * (drawn["grade"] * 0.01 * 10000 - 50)  # $ per shift
            assert (value.tail(n) < 0).all()  # the last n shifts of draw lost money ...
            if len(value) > n:
                assert value.iloc[-n - 1] >= 0  # ... and the one before did not
            assert (mine[mine["shift"] > s.shift]["tonnes"] == 0).all()
    first = {n: results[n].events.query("kind == 'shut_off'").set_index("drawpoint")["shift"] for n in results}
    assert (first[6].sort_index() > first[1].sort_index()).all()


def test_as_scheduled_is_the_default_and_changes_nothing(tmp_path):
    a = run(tmp_path / "a", shifts=40)
    b = run(tmp_path / "b", shifts=40, extra='[draw_control]\nmode = "scheduled"\n')
    pd.testing.assert_frame_equal(a.draw, b.draw)


def test_target_moves_a_shut_drawpoints_tonnes_to_the_open_ones(tmp_path):
    # DP1 is scheduled twice DP2's rate, so it reaches the 40 % of column limit first
    kw = dict(shifts=150, tonnes=[6.0, 3.0], extra="[shut_off]\nmax_pct_column = 40\n")
    base = run(tmp_path / "sched", **kw)
    kw["extra"] += '[draw_control]\nmode = "target"\nmax_rate_factor = 4\n'
    target = run(tmp_path / "target", **kw)
    shut_at = int(target.events.query("kind == 'shut_off' and drawpoint == 'DP1'")["shift"].iloc[0])
    dp2 = target.draw[(target.draw["drawpoint"] == "DP2") & (target.draw["shift"] > shut_at + 2)]
    dp2 = dp2[dp2["status"] != "shut"]
    assert len(dp2) > 10
    assert dp2["tonnes"].mean() == pytest.approx(9.0, rel=0.15)  # the shift's 9 t, all from DP2
    assert not (target.events["kind"] == "not_drawn").any()  # nothing lost while DP2 is open
    # as scheduled, DP2 keeps its 3 t and DP1's 6 t are reported not drawn
    b2 = base.draw[(base.draw["drawpoint"] == "DP2") & (base.draw["shift"] > shut_at + 2)]
    assert b2[b2["status"] != "shut"]["tonnes"].mean() == pytest.approx(3.0, rel=0.2)
    assert (base.events["kind"] == "not_drawn").any()
    # the cap: at most max_rate_factor x the scheduled 3 t
    kw["extra"] = kw["extra"].replace("max_rate_factor = 4", "max_rate_factor = 2")
    capped = run(tmp_path / "capped", **kw)
    c2 = capped.draw[(capped.draw["drawpoint"] == "DP2") & (capped.draw["shift"] > shut_at + 2)]
    assert c2[c2["status"] != "shut"]["tonnes"].mean() == pytest.approx(6.0, rel=0.15)


def _height_spread(result) -> np.ndarray:
    """Per shift: the range of the drawpoints' extracted heights (m)."""
    ctx = result.context
    fp = ctx.footprint
    t_per_m = pd.Series(tonnes_per_metre(ctx.grid, fp.influence, fp.level), index=fp.ids)
    d = result.draw.assign(h=lambda x: x["cum_tonnes"] / t_per_m.reindex(x["drawpoint"]).to_numpy())
    return d.pivot(index="shift", columns="drawpoint", values="h").ffill().pipe(lambda p: p.max(axis=1) - p.min(axis=1))


def test_even_draw_keeps_neighbours_level_and_the_shift_total(tmp_path):
    kw = dict(nx=18, drawpoints=((3.0, 4.0), (9.0, 4.0), (15.0, 4.0)), shifts=80, tonnes=[6.0, 2.0, 2.0])
    sched = run(tmp_path / "sched", **kw)
    even = run(tmp_path / "even", **kw, extra='[draw_control]\nmode = "even"\nheight_tolerance_m = 1\n'
                                              "max_rate_factor = 3\n")
    spread_s, spread_e = _height_spread(sched), _height_spread(even)
    assert spread_s.iloc[-1] > 3.0  # as scheduled DP1 runs far ahead ...
    assert spread_e.iloc[-1] < 0.4 * spread_s.iloc[-1]  # ... drawn evenly the heights stay together
    total = lambda r: r.draw["tonnes"].sum()  # noqa: E731
    assert total(even) == pytest.approx(total(sched), rel=0.05)  # the production is kept


STUDY = """reference = "cut-off 0.9"
realisations = 3
[economics]
metal_price = 10000
metallurgical_recovery = 1.0
cost_per_t = 50
[[strategy]]
name = "cut-off 0.9"
shut_off = { cutoff_grade = 0.9, window_shifts = 3 }
[[strategy]]
name = "same rule, other name"
shut_off = { cutoff_grade = 0.9, window_shifts = 3 }
[[strategy]]
name = "economic, even"
shut_off = { economic = true, tolerance_shifts = 3 }
draw = { mode = "even", height_tolerance_m = 1 }
"""


def test_strategies_side_by_side_with_common_random_numbers(tmp_path, capsys):
    case = write_case(tmp_path / "case", shifts=150)
    study = tmp_path / "study.toml"
    study.write_text(STUDY)
    out = tmp_path / "out"
    assert main(["strategies", str(case), "--strategies", str(study), "--out", str(out), "--workers", "1"]) == 0
    printed = capsys.readouterr().out
    assert "cut-off 0.9" in printed and "reference" in printed
    for f in ("strategies.parquet", "strategy_runs.parquet", "strategies.json", "strategies.png", "report.html"):
        assert (out / f).is_file(), f
    runs = pd.read_parquet(out / "strategy_runs.parquet")
    assert len(runs) == 9 and set(runs["strategy"]) == {"cut-off 0.9", "same rule, other name", "economic, even"}
    summary = pd.read_parquet(out / "strategies.parquet").set_index(["strategy", "metric"])
    # the same rule under another name, on the same seeds: bit for bit the same runs
    same = summary.loc[("same rule, other name", "value_musd")]
    assert same["diff_to_reference"] == 0 and same["var_paired"] == 0 and same["var_independent"] > 0
    assert not same["significant"]
    # drawing on to break-even (0.5) recovers more than shutting at 0.9, beyond the noise; the
    # interval is the Student t one over the paired realisations, recomputed here
    econ = summary.loc[("economic, even", "metal_recovery_pct")]
    pairs = runs.pivot(index="realisation", columns="strategy", values="metal_recovery_pct")
    diff = pairs["economic, even"] - pairs["cut-off 0.9"]
    half = stats.t.ppf(0.975, len(diff) - 1) * diff.std(ddof=1) / np.sqrt(len(diff))
    assert econ["diff_to_reference"] == pytest.approx(diff.mean())
    assert econ["ci95_low"] == pytest.approx(diff.mean() - half) and econ["ci95_high"] == pytest.approx(diff.mean() + half)
    assert econ["ci95_low"] > 0 and econ["significant"]
    assert 0 < summary.loc[("cut-off 0.9", "metal_recovery_pct")]["mean"] <= 100
    record = json.loads((out / "strategies.json").read_text())
    assert record["common_random_numbers"] and record["reference"] == "cut-off 0.9"
    assert "Common random numbers" in (out / "report.html").read_text()
    # independent seeds: the same rule no longer matches itself
    ind = tmp_path / "ind"
    assert main(["strategies", str(case), "--strategies", str(study), "--out", str(ind), "--workers", "1",
                 "--independent", "--realisations", "2"]) == 0
    s2 = pd.read_parquet(ind / "strategies.parquet").set_index(["strategy", "metric"])
    assert s2.loc[("same rule, other name", "tonnes_t")]["var_paired"] > 0


@pytest.mark.parametrize("text, column", [
    ('[[strategy]]\nname = "a"\nshut_off = { cutof_grade = 0.6 }\n', "strategy[1].shut_off"),
    ('[[strategy]]\nname = "a"\ndraw = "evenly"\n', "strategy[1].draw"),
    ('[[strategy]]\nname = "a"\nshut_off = { cutoff_grade = -1 }\n', "strategy[1]: shut_off.cutoff_grade"),
    ('reference = "b"\n[[strategy]]\nname = "a"\n', "reference"),
    ('realisations = 1\n[[strategy]]\nname = "a"\n', "realisations"),
    ('[[strategy]]\nname = "a"\n[[strategy]]\nname = "a"\n', "strategy[2].name"),
])
def test_a_bad_strategies_file_is_an_error_naming_the_key(tmp_path, capsys, text, column):
    case = write_case(tmp_path / "case", shifts=5)
    study = tmp_path / "study.toml"
    study.write_text(text)
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("earlier")
    assert main(["strategies", str(case), "--strategies", str(study), "--out", str(out), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert column in err
    assert (out / "keep.txt").read_text() == "earlier" and not (out / "strategies.parquet").exists()
