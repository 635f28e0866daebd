"""The foreign-form trials' truths (`benchmarks/foreign_laws.py`, `plugins/foreign_truths.py`): each law
does what docs/foreign-forms.md says, and none of them is ever a diagnosis candidate."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from foreign_laws import LAWS, draw_truth, foreign_case, mix, rewrite_block_model

from caveflow.core.diagnosis.diagnose import candidate_rules
from caveflow.core.diagnosis.proving import SMALL_SECTOR
from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from caveflow.core.inputs.layouts import caving_case
from caveflow.core.plugin.registry import load_registry

TRUTHS = ("brow_steps", "brow_drift", "cave_rising", "cave_slabs")


@pytest.fixture(scope="module")
def sector(tmp_path_factory):
    return caving_case(tmp_path_factory.mktemp("foreign") / "sector", seed=1041, **SMALL_SECTOR)


def test_the_truths_are_registered_and_never_candidates(sector):
    registry = load_registry()
    assert set(TRUTHS) <= set(registry.rule_sets)
    names = {c.name for c in candidate_rules(load_case(sector), registry)}
    assert not names & set(TRUTHS) and {"brow_wear", "fines_migration"} <= names


def test_fines_laws_mix_the_dilutions_fines_into_the_draw():
    draw = pd.DataFrame({"shift": [0, 1, 2, 3], "drawpoint": ["A"] * 4, "tonnes": [10.0, 10.0, 0.0, 10.0],
                         "grade": [1.0] * 4, "dilution_pct": [0.0, 0.0, 0.0, 50.0], "pct_column": [0.0, 50.0, 50.0, 100.0]})
    front = mix(draw, {"kind": "front", "p0_pct": 50.0, "width_pct": 10.0, "f_max": 0.4}, 0.1)
    assert front["dilution_pct"].iloc[1] == pytest.approx(20.0)      # half of f_max at p0
    assert front["grade"].iloc[1] == pytest.approx(0.8 * 1.0 + 0.2 * 0.1)
    assert front["dilution_pct"].iloc[2] == 0.0                       # nothing drawn, nothing mixed
    assert 50.0 < front["dilution_pct"].iloc[3] <= 100.0
    res = mix(draw, {"kind": "residence", "tau_shifts": 1.0, "f_max": 0.3}, 0.1)
    assert res["dilution_pct"].iloc[0] == 0.0                          # its first shift: no time yet
    assert res["dilution_pct"].iloc[1] == pytest.approx(30.0 * (1 - np.exp(-1.0)))
    assert mix(draw, None, 0.1) is draw


def test_lateral_laws_rewrite_the_block_model(sector):
    bm = pd.read_csv(sector / "block_model.csv")
    t = draw_truth(sector, "lateral_beyond", np.random.default_rng(0))
    t.settings = {"side": "east", "beyond_m": 4}
    out = rewrite_block_model(bm, t, (1.0, 1.0, 1.0))
    beyond = out[out["x"] > bm["x"].max()]
    assert len(out) == len(bm) + 4 * bm["y"].nunique() * bm["z"].nunique()
    assert (beyond["material"] == "waste").all() and sorted(beyond["x"].unique()) == list(bm["x"].max() + np.arange(1, 5))
    assert out.merge(bm, on=["x", "y", "z"], suffixes=("", "_user"))[["material"]].eq(
        out.merge(bm, on=["x", "y", "z"], suffixes=("", "_user"))[["material_user"]].to_numpy()).all().all()
    t.block_model, t.settings = "corner", {"corner": "south-west", "reach_m": 5.0, "efold_m": 10.0}
    out = rewrite_block_model(bm, t, (1.0, 1.0, 1.0))
    turned = out[(out["material"] == "waste") & (bm["material"] == "ore")]
    assert len(turned) and turned["x"].min() < 1 and turned["y"].min() < 1
    near, far = turned[(turned["x"] < 1)], turned[(turned["y"] < 1)]
    assert near["y"].max() > 5 and far["x"].max() > 5                   # along both sides ...
    assert (turned["x"] + turned["y"]).min() < 2 and not ((turned["x"] > 5) & (turned["y"] > 5)).any()  # ... from the corner


def _run(sector, overrides):
    return simulate(load_case(sector, ['tables.recorded=""', *overrides]), seed=3, progress=False)


def test_brow_laws_grow_their_openings_as_they_say(sector):
    dps = [str(i) for i in load_case(sector).drawpoints["id"]][:2]
    steps = _run(sector, ["rules.brow_steps.enabled=true", "rules.brow_steps.step_m=2.0",
                          "rules.brow_steps.kt_per_step=0.2", "rules.brow_steps.steps=2",
                          f"rules.brow_steps.scope={dps!r}".replace("'", '"')])
    worn = steps.events[steps.events["kind"] == "brow_worn"]
    assert set(worn["drawpoint"]) == set(dps)
    assert worn.groupby("drawpoint").size().max() <= 2                  # at most `steps` failures
    assert sorted(worn["value"].unique()) == [16.0, 36.0]               # 2 m -> 4 m -> 6 m squares on 1 m cells
    drift = _run(sector, ["rules.brow_drift.enabled=true", "rules.brow_drift.rate_m_per_kt=4.0",
                          "rules.brow_drift.max_extra_m=3.0", f"rules.brow_drift.scope={dps!r}".replace("'", '"')])
    cells = drift.events[drift.events["kind"] == "brow_worn"]["value"]
    # 2 m square (2 x 2 cells) to 5 m along x: centres within 2.5 m of the drawpoint's, which
    # sits on a cell edge, so whole cells at both ends at once: 4, then 6 cells along x
    assert set(cells) == {8.0, 12.0}


def test_cave_laws_hold_the_rock_above_their_backs(sector):
    base = _run(sector, [])
    rising = _run(sector, ["rules.cave_rising.enabled=true", "rules.cave_rising.back_height_m=4.0",
                           "rules.cave_rising.dip_deg=0.0", "rules.cave_rising.rate_m_per_shift=0.0"])
    assert rising.draw["tonnes"].sum() < 0.6 * base.draw["tonnes"].sum()  # a back that never rises hangs the draw up
    risen = _run(sector, ["rules.cave_rising.enabled=true", "rules.cave_rising.back_height_m=4.0",
                          "rules.cave_rising.rate_m_per_shift=1.0"])
    assert risen.draw["tonnes"].sum() > 0.98 * base.draw["tonnes"].sum()  # one that outruns the draw does not
    slabs = _run(sector, ["rules.cave_slabs.enabled=true", "rules.cave_slabs.back_height_m=4.0",
                          "rules.cave_slabs.gap_m=2.0", "rules.cave_slabs.slab_m=3.0",
                          "rules.cave_slabs.front_per_kshift=0.0"])
    assert slabs.draw["tonnes"].sum() == pytest.approx(rising.draw["tonnes"].sum(), rel=0.02)  # no front: no failure
    moving = _run(sector, ["rules.cave_slabs.enabled=true", "rules.cave_slabs.back_height_m=4.0",
                           "rules.cave_slabs.gap_m=2.0", "rules.cave_slabs.slab_m=3.0",
                           "rules.cave_slabs.front_per_kshift=100.0"])
    assert moving.draw["tonnes"].sum() > 1.3 * slabs.draw["tonnes"].sum()


@pytest.mark.parametrize("law", sorted(LAWS))
def test_a_foreign_case_replays_the_history_and_records_as_a_mine(tmp_path, sector, law):
    t = draw_truth(sector, law, np.random.default_rng(7), base_off=law == "fines_front")
    case, truth_case = foreign_case(sector, t, tmp_path, noise_seed=7)
    history = pd.read_csv(case / "schedule.csv")
    drawn = pd.read_parquet(tmp_path / "truth" / "noise_free_draw.parquet")
    assert history["tonnes"].sum() == pytest.approx(drawn["tonnes"].sum())
    assert pd.read_csv(truth_case / "schedule.csv").equals(history)
    rec = load_case(case, ['tables.recorded="recorded.csv"']).recorded
    assert "tonnes" not in rec and rec["dilution_pct"].notna().all()
    assert 0.35 < rec["grade"].notna().mean() < 0.65
    if law.startswith("lateral"):
        assert len(pd.read_csv(truth_case / "block_model.csv")) >= len(pd.read_csv(case / "block_model.csv"))
    assert bool(t.base_off) == (law == "fines_front")


def test_the_law_alone_keeps_the_law_and_drops_the_base_parameters_it_changed(sector):
    t = draw_truth(sector, "brow_steps", np.random.default_rng(7), base_off=True)
    alone = t.law_alone()
    assert set(t.base_off) == {"flow.n", "rules.arching.threshold", "rules.surface_flow.repose_angle"}
    assert not alone.base_off and alone.parameters == t.parameters - 3 == 3  # step, kt a step, steps
    assert alone.overrides == [o for o in t.overrides if not o.startswith(tuple(t.base_off))]
    assert any(o.startswith("rules.brow_steps.") for o in alone.overrides)
    assert all(any(o.startswith(k + "=") for o in t.overrides) for k in t.base_off)
    assert not any(o.startswith(k + "=") for o in alone.overrides for k in t.base_off)


def test_the_summary_counts_right_verdicts_where_the_truth_opens_a_holdout_gap():
    from foreign import summarise

    def record(law, verdict, concealed, base, true, true_evidence=50.0):
        return {"law": law, "concealed": concealed, "verdict": verdict, "correct": verdict == concealed,
                "gap_closed_grade": 0.6, "gap_closed_dilution": 0.7, "wall_s": 1.0, "true_evidence": true_evidence,
                "holdout_deviance": {"grade": {"baseline": base, "fitted": base, "true": true},
                                     "dilution": {"baseline": base, "fitted": base, "true": true}}}

    # the truth lowers the held-out deviance by 2 x 10 (a gap) in the first two, by 2 x 2 in
    # the third (within the check's margin of 6: it gives even the truth no margin there); in
    # the fourth it opens a gap but its calibration evidence is below the bar of 10
    out = summarise([record("brow_steps", "brow_wear", "brow_wear", 30.0, 20.0),
                     record("brow_steps", "none", "brow_wear", 30.0, 20.0),
                     record("brow_drift", "none", "brow_wear", 30.0, 28.0),
                     record("brow_drift", "brow_wear", "brow_wear", 30.0, 20.0, true_evidence=4.0),
                     record("none", "none", "none", 30.0, 30.0)])
    assert out["right_over_the_mechanisms"] == "2 of 4"
    assert out["right_where_the_truth_opens_the_holdout_gap"] == "2 of 3"
    assert out["right_where_the_truth_itself_would_pass"] == "1 of 2"
    assert out["by_law"]["brow_drift"]["right_where_the_truth_opens_the_holdout_gap"] == "1 of 1"
    assert out["by_law"]["brow_drift"]["right_where_the_truth_itself_would_pass"] == "0 of 0"
    # with the truth's base parameters off the case's, the law alone is what a candidate faces:
    # here the whole truth opens a gap and the law alone does not, then the other way round
    base_carried = {**record("fines_front", "none", "fines_migration", 30.0, 20.0),
                    "true_law_alone": {"evidence": 50.0, "holdout_gain": 1.0}}
    law_carried = {**record("fines_front", "fines_migration", "fines_migration", 30.0, 29.0, true_evidence=4.0),
                   "true_law_alone": {"evidence": 40.0, "holdout_gain": 12.0}}
    alone = summarise([base_carried, law_carried])
    assert alone["right_where_the_truth_opens_the_holdout_gap"] == "0 of 1"
    assert alone["right_where_the_truth_itself_would_pass"] == "1 of 1"
    assert out["none_on_pure_noise"] == "1 of 1"
