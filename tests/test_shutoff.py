"""Shut-off rules and hang-ups on tiny cases: a shut drawpoint draws no more, and what the
schedule still asked of it is reported as not drawn."""

from __future__ import annotations

import pytest

from caveflow.core.case import load_case
from caveflow.core.engine import simulate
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
