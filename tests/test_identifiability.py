"""identifiability: the stretch of a fitted parameter's values that replays alike is reported."""

from __future__ import annotations

from caveflow.core.analysis.calibrate import overrides_for
from caveflow.core.analysis.ensemble import run_ensembles
from caveflow.core.analysis.identifiability import describe, same_replays, unfixed
from caveflow.core.diagnosis.diagnose import fit_parameters
from caveflow.plugins.brow_wear import BrowWear
from conftest import write_case

SCOPE = ('rules.brow_wear.enabled=true', 'rules.brow_wear.scope=["DP1"]')


def _check(folder, rate: float, cap: float):
    params = fit_parameters(BrowWear)  # rate 0.2-8 m/kt (log), cap 3-12 m
    values = [rate, cap]
    (ref,) = run_ensembles(str(folder), 7, 2, [SCOPE + overrides_for(params, values)])
    return unfixed(str(folder), 7, 2, None, SCOPE, params, values, ref)


def test_a_cap_no_opening_reaches_did_not_act(tmp_path):
    # DP1 draws 3 t a shift, 450 t in all: at 0.2 m/kt its 2 m opening reaches 2.09 m and gains
    # no ring of cells (the next comes past 3 m), so no cap from 3 to 12 m ever acts
    folder = write_case(tmp_path / "c", shifts=150)
    found, runs = _check(folder, 0.2, 9.0)
    assert set(found) == {"rules.brow_wear.max_width_m"}
    assert sorted(found["rules.brow_wear.max_width_m"]["same_at"]) == [3.0, 12.0]
    assert runs == 2 * 3  # the rate is at its lower end already: its upper end, and both of the cap's
    assert found["rules.brow_wear.max_width_m"]["same_over"] == [3.0, 12.0]
    assert "did not act" in describe("rules.brow_wear.max_width_m", found["rules.brow_wear.max_width_m"])


def test_a_cap_is_fixed_only_to_the_stretch_between_rings_of_cells(tmp_path):
    # at 8 m/kt DP1's opening would reach 5.6 m; its rings of cells come at 3 and 5 m
    folder = write_case(tmp_path / "c", shifts=150)
    # a cap of 5.5 m lets it gain both, as 12 m does; 3 m holds it to the first
    found, _ = _check(folder, 8.0, 5.5)
    assert set(found) == {"rules.brow_wear.max_width_m"}  # the rate acted (0.2 m/kt gains no ring)
    cap = found["rules.brow_wear.max_width_m"]
    assert cap["same_at"] == [12.0]
    # halving from 5.5 m towards 3 m finds where the second ring is lost: at 5 m
    lo, hi = cap["same_over"]
    assert 5.0 <= lo < 5.5 and hi == 12.0
    text = describe("rules.brow_wear.max_width_m", cap)
    assert f"anywhere from {lo:g} to 12" in text and f"at least about {lo:g}" in text and "not a measurement" in text
    # a cap of 4 m holds it to the first ring, as 3 m does; 12 m lets it gain the second
    cap = _check(folder, 8.0, 4.0)[0]["rules.brow_wear.max_width_m"]
    assert cap["same_at"] == [3.0]
    lo, hi = cap["same_over"]
    assert lo == 3.0 and 4.0 < hi < 5.0
    assert f"at most about {hi:g}" in describe("rules.brow_wear.max_width_m", cap)


def test_same_replays_tells_a_changed_draw_from_the_same(tmp_path):
    # long enough for the waste above to reach the drawpoints: before it does, every draw is
    # ore of grade 1 whatever the flow exponent, and the draw tables are the same
    folder = write_case(tmp_path / "c", shifts=150)
    a, b, c = run_ensembles(str(folder), 7, 2, [(), (), ("flow.n=3.0",)])
    assert same_replays(a, b) and not same_replays(a, c)


def test_the_fragment_and_the_summary_give_the_stretch_that_replays_alike():
    from caveflow.core.diagnosis.diagnose import Candidate, _fragment, _narrative

    loose = {"rules.brow_wear.max_width_m": {"fitted": 9.3655, "same_at": [12.0], "same_over": [5.3871, 12.0]}}
    sel = Candidate("brow_wear", {"scope": ["P00"]}, {"rules.brow_wear.rate_m_per_kt": 2.5798,
                                                     "rules.brow_wear.max_width_m": 9.3655},
                    ("rules.brow_wear.enabled=true", "rules.brow_wear.rate_m_per_kt=2.5798",
                     "rules.brow_wear.max_width_m=9.3655"), 300.0, 3, 56.2, drawpoints=["P00"], unfixed=loose)
    frag = _fragment((), sel)
    assert "# max_width_m: any value from 5.3871 to 12 replays alike" in frag and "max_width_m = 9.3655" in frag
    fit = {"holdout": {"before": 0.212, "after": 0.202}, "dilution_rmse": {"holdout": {"before": 23.4, "after": 23.4}}}
    text = _narrative("brow_wear", {"mismatches": []}, sel, fit, None, [])
    assert "rate_m_per_kt = 2.5798, max_width_m = 9.3655 (any of 5.3871-12 replays alike)" in text
