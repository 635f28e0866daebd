"""Shut-off rules and hang-ups on tiny cases: a shut drawpoint draws no more, and what the
schedule still asked of it is reported as not drawn."""

from __future__ import annotations

import pytest

from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from conftest import write_case


def run(tmp_path, extra, **kw):
    return simulate(load_case(write_case(tmp_path / "c", extra=extra, **kw)))


@pytest.mark.parametrize("rule, reason", [
    ("cutoff_grade = 0.6\nwindow_shifts = 3", "below cut-off 0.6"),
    ("dilution_limit_pct = 40\nwindow_shifts = 3", "above limit 40 %"),
    ("max_pct_column = 50", "of its column, limit 50 %"),
])
def test_each_shut_off_rule(tmp_path, rule, reason):
    r = run(tmp_path, f"[shut_off]\n{rule}\n", shifts=200)
    ev = r.events
    shut = ev[ev["kind"] == "shut_off"]
    assert len(shut) == 2 and all(reason in d for d in shut["detail"])
    for s in shut.itertuples():
        after = r.draw[(r.draw["drawpoint"] == s.drawpoint) & (r.draw["shift"] > s.shift)]
        assert len(after) > 0 and (after["tonnes"] == 0).all() and (after["status"] == "shut").all()
        nd = ev[(ev["kind"] == "not_drawn") & (ev["drawpoint"] == s.drawpoint)]
        assert nd["value"].iloc[0] == pytest.approx(after["scheduled_tonnes"].sum())
    if "max_pct_column" in rule:
        assert shut["value"].min() >= 50


def test_min_pct_column_delays_grade_shut_off(tmp_path):
    early = run(tmp_path / "a", "[shut_off]\ncutoff_grade = 0.99\n", shifts=300)
    late = run(tmp_path / "b", "[shut_off]\ncutoff_grade = 0.99\nmin_pct_column = 60\n", shifts=300)
    e = early.events.query("kind == 'shut_off'")["value"]
    l_ = late.events.query("kind == 'shut_off'")["value"]
    assert len(l_) and l_.min() >= 60 and (len(e) == 0 or e.min() < l_.min())


def test_a_drawpoint_under_air_hangs_up_and_draws_nothing(tmp_path):
    # the column over DP2 (x > 6) is empty: nothing to draw (surface flow off, or rock from
    # DP1's side would avalanche into the hole and feed it)
    r = run(tmp_path, "[rules.surface_flow]\nenabled = false\n", shifts=5,
            surface_k=lambda i, j: 0 if i >= 6 else 24)
    hang = r.events[(r.events["kind"] == "hang_up") & (r.events["drawpoint"] == "DP2")]
    assert len(hang) == 5 and hang["value"].iloc[0] == pytest.approx(3.0)
    dp2 = r.draw[r.draw["drawpoint"] == "DP2"]
    assert (dp2["tonnes"] == 0).all() and (dp2["status"] == "hung_up").all()
    assert r.draw[r.draw["drawpoint"] == "DP1"]["tonnes"].sum() > 0


def test_compiled_windows_sum_as_numpy_did():
    """`DrawRules` keeps its windows in a ring and sums them compiled; the sums are numpy's
    `sum(axis=1)` of the ring to the last bit (in order along the window; pairwise with one
    drawpoint, where numpy's inner loop runs along it), so runs stay bit-identical with the
    numpy version (the committed recordings test checks the rest)."""
    import numpy as np

    from caveflow.core.engine.shutoff import _window_sum

    r = np.random.default_rng(3)
    for n_dp in (1, 2, 9):
        for length in (*range(1, 140), 1000, 4099):
            buf = r.random((3, length, n_dp)) * 1e3
            ours = np.array([[_window_sum(buf, k, d) for d in range(n_dp)] for k in range(3)])
            assert np.array_equal(ours, buf.sum(axis=1)), (n_dp, length)


def test_compiled_rules_decide_as_the_numpy_rules(tmp_path):
    """The shut-off and entry decisions of `DrawRules.close_shift` against a plain numpy
    statement of the module docstring's rules, shift by shift, with every test switched on:
    windows of 3 and 4 shifts of draw, economic tolerance 2."""
    import numpy as np

    from caveflow.core.engine.shutoff import SHUT, DrawRules, shift_value

    econ = {"metal_price": 8000.0, "metallurgical_recovery": 0.85, "cost_per_t": 25.0, "metal_per_grade_unit": 0.01}
    cfg = {"dilution_entry": {"threshold_pct": 10.0, "window_shifts": 3},
           "shut_off": {"cutoff_grade": 0.28, "dilution_limit_pct": 30.0, "max_pct_column": 95.0, "window_shifts": 4,
                        "min_pct_column": 20.0, "economic": True, "tolerance_shifts": 2}, "economics": econ}
    n, rng = 40, np.random.default_rng(11)
    rules = DrawRules(cfg, n)
    status, entered = np.zeros(n, np.int64), np.zeros(n, bool)
    hist = [[] for _ in range(n)]  # (tonnes, metal, dilution t) of each shift it drew
    losing, ref_status, ref_entered = np.zeros(n, int), np.zeros(n, np.int64), np.zeros(n, bool)
    seen = set()
    for shift in range(120):
        drew = rng.random(n) < 0.7
        tonnes = np.where(drew, rng.uniform(50, 150, n), 0.0)
        # four kinds of drawpoint, so each test is the first to shut some: low grade, high
        # dilution, clean and rich (drawn to its column limit), just below break-even grade
        kind = np.arange(n) % 4
        lo, hi = np.array([0.1, 0.6, 0.6, 0.29])[kind], np.array([0.3, 0.8, 0.8, 0.36])[kind]
        metal = tonnes * rng.uniform(lo, hi)
        dil = tonnes * rng.uniform(0, np.array([0.2, 0.6, 0.1, 0.1])[kind])
        pct = np.minimum(shift * rng.uniform(0.5, 1.2, n), 100.0)
        got = rules.close_shift(drew, tonnes, metal, dil, pct, status, entered)
        value = shift_value(tonnes, metal, econ)
        for d in range(n):
            if drew[d]:
                hist[d].append((tonnes[d], metal[d], dil[d]))
                losing[d] = losing[d] + 1 if value[d] < 0 else 0
            e = np.array(hist[d][-3:]).reshape(-1, 3).sum(0)
            new = drew[d] and not ref_entered[d] and e[0] > 0 and 100 * e[2] / e[0] >= 10.0
            ref_entered[d] |= new
            assert got.new_entry[d] == new
            if ref_status[d] != SHUT and ref_entered[d]:
                ref_status[d] = 1
            w = np.array(hist[d][-4:]).reshape(-1, 3).sum(0)
            is_open = ref_status[d] != SHUT
            ready = is_open and len(hist[d]) >= 4 and pct[d] >= 20.0 and w[0] > 0
            hits = [ready and w[1] / w[0] < 0.28, ready and 100 * w[2] / w[0] > 30.0,
                    is_open and pct[d] >= 95.0, is_open and losing[d] >= 2 and pct[d] >= 20.0]
            assert got.shut[d] == any(hits), (shift, d)
            if any(hits):
                seen.add(hits.index(True))
                word = ("below cut-off", "above limit", "of its column", "negative for 2 shifts")[hits.index(True)]
                assert word in rules.reason(d, pct[d])
        assert np.array_equal(status, ref_status) and np.array_equal(entered, ref_entered)
        status[got.shut] = SHUT
        ref_status[got.shut] = SHUT
    assert seen == {0, 1, 2, 3}  # every test decided some shut-off
