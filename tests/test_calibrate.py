"""`caveflow calibrate`: recovers a known parameter from recordings and improves held-out error."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest
from test_compare import recordings_from

from caveflow.core.analysis.calibrate import fittable_parameters, split_recorded, split_shifts
from caveflow.core.cli import main
from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from caveflow.core.plugin.registry import load_registry
from conftest import write_case

TRUE_N = 3.5


@pytest.fixture(scope="module")
def known(tmp_path_factory):
    """A 4-drawpoint case whose recordings were made with flow.n = 3.5 (the case says 2)."""
    root = tmp_path_factory.mktemp("cal")
    folder = write_case(root / "c", nx=16, ny=12, nz=30, drawpoints=((4.0, 3.0), (12.0, 3.0), (4.0, 9.0), (12.0, 9.0)),
                        shifts=150, tonnes=[3.0, 2.0, 2.5, 3.5], contact_k=12)
    truth = simulate(load_case(folder, [f"flow.n={TRUE_N}"]), seed=99).draw  # a seed no ensemble uses
    recordings_from(truth, np.random.default_rng(1), every=1).to_csv(root / "recorded.csv", index=False)
    return folder, root / "recorded.csv"


def test_calibration_recovers_a_known_flow_exponent_and_improves_held_out_error(known, tmp_path):
    folder, rec = known
    out = tmp_path / "cal"
    code = main(["calibrate", str(folder), "--recorded", str(rec), "--out", str(out), "--params", "flow.n",
                 "--realisations", "4", "--max-evaluations", "16", "--workers", "1", "--quiet"])
    assert code == 0
    record = json.loads((out / "calibration.json").read_text())
    (p,) = record["parameters"]
    assert p["key"] == "flow.n" and p["before"] == 2.0
    # stated tolerance: within 0.75 of the truth over a [1, 4] range (the objective is flat
    # within about that much: one realisation of truth against a 4-realisation mean)
    assert abs(p["after"] - TRUE_N) <= 0.75, p
    assert record["holdout"]["after"]["misfit"] < record["holdout"]["before"]["misfit"]
    assert record["calibration"]["after"]["misfit"] <= record["calibration"]["before"]["misfit"]
    fragment = tomllib.loads((out / "calibrated.toml").read_text())
    assert fragment["flow"]["n"] == p["after"]
    # the fragment is a valid override of the case
    load_case(folder, [f"flow.n={fragment['flow']['n']}"])


def test_fittable_parameters_come_from_the_rules_in_use_within_their_bounds(known):
    folder, _ = known
    params = {p.key: p for p in fittable_parameters(load_case(folder), load_registry())}
    assert "flow.n" in params and "rules.arching.threshold" in params
    assert params["rules.arching.threshold"].integer
    assert params["rules.arching.threshold"].from_unit(0.51) == round(params["rules.arching.threshold"].from_unit(0.51))
    with pytest.raises(ValueError, match="cannot fit"):
        fittable_parameters(load_case(folder), load_registry(), ["no_such"])


def test_held_out_shifts_come_after_the_calibration_shifts(known):
    import pandas as pd

    _, rec = known
    fit, held = split_shifts(pd.read_csv(rec), 0.7)
    assert fit.max() < held.min() and len(held) > 0 and len(fit) > len(held)


def test_a_split_in_time_holds_out_the_same_rows_as_the_shifts_after_the_cut(known):
    import pandas as pd

    rec = pd.read_csv(known[1])
    fit, held = split_shifts(rec, 0.7)
    split = split_recorded(rec, 0.7)
    assert split.by == "time" and split.fit_until == fit[-1] and split.first_held == held[0]
    assert np.array_equal(split.held(rec), rec["shift"].isin(held).to_numpy())
    assert "after" in split.text()


def test_a_split_by_drawpoint_holds_out_each_drawpoints_own_last_shifts():
    """Every drawpoint recorded on 3 or more shifts keeps its earlier shifts for calibration
    and has its later ones (about 1 - fit_fraction of them) held out, whenever it drew; one
    recorded on fewer only calibrates; the calibration replays must reach the latest cut."""
    import pandas as pd

    rows = [("A", s) for s in range(1, 11)] + [("B", s) for s in range(50, 90, 4)] + [("C", 5), ("C", 6)]
    rec = pd.DataFrame(rows, columns=["drawpoint", "shift"]).assign(grade=1.0)
    rec = pd.concat([rec, rec.assign(grade=np.nan)[rec["drawpoint"] == "A"]], ignore_index=True)  # two rows a shift
    split = split_recorded(rec, 0.7, "drawpoint")
    assert split.by == "drawpoint"
    held = split.held(rec)
    for dp, n_held in (("A", 3), ("B", 3), ("C", 0)):
        mine = rec["drawpoint"] == dp
        shifts_held = rec.loc[mine & held, "shift"].unique()
        assert len(shifts_held) == n_held, dp
        if n_held:
            assert rec.loc[mine & ~held, "shift"].max() < shifts_held.min()
    assert split.fit_until == 74 and split.first_held is None
    # rows of a drawpoint the split never saw are not held out
    assert not split.held(pd.DataFrame({"drawpoint": ["Z"], "shift": [99]})).any()
    assert "each drawpoint" in split.text()
    with pytest.raises(ValueError, match="hold-out"):
        split_recorded(rec, 0.7, "random")
    with pytest.raises(ValueError, match="3 or more"):
        split_recorded(rec[rec["drawpoint"] == "C"], 0.7, "drawpoint")


def test_two_parameters_go_through_cma_es_within_bounds_and_never_worsen_the_calibration_fit(known):
    import pandas as pd

    from caveflow.core.analysis.calibrate import calibrate

    folder, rec = known
    case = load_case(folder)
    params = fittable_parameters(case, load_registry(), ["flow.n", "rules.arching.threshold"])
    cal = calibrate(case, pd.read_csv(rec), params, realisations=2, max_evaluations=10, popsize=5)
    n, threshold = cal.fitted
    assert 1.0 <= n <= 4.0 and 2 <= threshold <= 8 and threshold == int(threshold)
    assert cal.evaluations <= 1 + 10 + 5  # the case as given, the budget, at most one round over
    # the case as given is a candidate, and runs are causal: the fit never gets worse on its own shifts
    assert cal.calibration["after"]["misfit"] <= cal.calibration["before"]["misfit"] + 1e-12
    assert "[flow]" in cal.fragment() and "[rules.arching]" in cal.fragment()


def test_the_fitted_surface_finds_a_noisy_minimum_better_than_the_least_evaluation():
    """On a quadratic bowl with noise (sd 4, the bowl rising 100 over a unit step), the
    quadratic surface's minimum is nearer the true one than the least of the evaluations,
    over 40 noisy draws; a surface that explains nothing (pure noise) is refused."""
    from caveflow.core.analysis.calibrate import halton, surface_minimum

    truth = np.array([0.3, 0.65])
    x = halton(2, 18)
    rng = np.random.default_rng(4)
    err_surface, err_least = [], []
    for _ in range(40):
        f = 100 * ((x - truth) ** 2).sum(axis=1) + rng.normal(0, 4, len(x))
        found = surface_minimum(x, f)
        assert found is not None
        u, spread = found
        assert ((0 <= u) & (u <= 1)).all() and 1 < spread < 6  # about the noise (sd 4)
        err_surface.append(np.hypot(*(u - truth)))
        err_least.append(np.hypot(*(x[np.argmin(f)] - truth)))
    assert np.median(err_surface) < 0.7 * np.median(err_least), (np.median(err_surface), np.median(err_least))
    assert surface_minimum(x, rng.normal(0, 1, len(x))) is None
    assert surface_minimum(x[:5], np.arange(5.0)) is None  # too few points for six coefficients


def test_compass_search_walks_down_a_narrow_valley_within_its_budget():
    """The polish after CMA-ES: along the axes, halving the step when no move gains; it stops
    when its evaluations are spent, and keeps no move that gains `min_gain` or less."""
    from caveflow.core.analysis.calibrate import FitParameter, compass_search

    params = [FitParameter("a.x", 0.0, 1.0, 0.5), FitParameter("a.y", 0.0, 10.0, 5.0)]
    calls = []

    def evaluate(values):  # steep in x, shallow in y: a narrow valley at x = 0.3, y = 7
        calls.append(len(values))
        return [400.0 * (x - 0.3) ** 2 + (y / 10 - 0.7) ** 2 for x, y in values]

    start = [0.6, 4.0]
    f0 = evaluate([start])[0]
    calls.clear()
    (x, y), f = compass_search(params, evaluate, start, f0, budget=60, step=0.15)
    assert abs(x - 0.3) < 0.02 and abs(y - 7.0) < 0.3 and f < 0.01 * f0
    assert sum(calls) <= 60 and all(n == 4 for n in calls)
    calls.clear()
    same, f_same = compass_search(params, evaluate, start, f0, budget=60, step=0.15, min_gain=f0)
    assert same == start and f_same == f0 and sum(calls) <= 60


class _EchoExecutor:
    """Returns the replay tasks it is given, unrun: the objective below reads their seeds."""

    name = "echo"

    def map(self, fn, items):
        return list(items)

    def close(self):
        pass


def _rough_bowl(salt: int, sd: float = 30.0):
    """A bowl, 100 (x - 0.6)^2, plus the mean over an ensemble's realisations of a noise fixed
    by (salt, the realisation's seed, x): common random numbers, yet each x a new draw, as a
    rerouted walk is (sd 30 per realisation, 15 on 4: larger than the bowl's 36 over [0, 1])."""
    def objective(ens):
        x = float(ens.overrides[-1].split("=")[1])
        noise = [np.random.default_rng([salt, t.seed, round(x * 1e4)]).normal(0, sd) for t in ens.results]
        return 100 * (x - 0.6) ** 2 + float(np.mean(noise))
    return objective


def test_reselecting_the_best_evaluations_on_fresh_realisations_beats_the_least_evaluated():
    """The least of many rough evaluations is biased by their noise (the winner's curse); the
    best four re-evaluated on 8 fresh realisations land nearer the bowl's minimum on average,
    over 60 draws of the noise. The re-evaluations are in the history, with their realisations,
    and the objective returned is the one on the search's own realisations."""
    from caveflow.core.analysis.calibrate import FitParameter, search

    params = [FitParameter("a.x", 0.0, 1.0, 0.1)]
    err_least, err_reselected = [], []
    for salt in range(60):
        (x0,), _, _ = search("case", 7, 4, _EchoExecutor(), params, _rough_bowl(salt), max_evaluations=12)
        (x1,), f1, hist = search("case", 7, 4, _EchoExecutor(), params, _rough_bowl(salt), max_evaluations=12,
                                 reselect=4, reselect_realisations=8)
        err_least.append(abs(x0 - 0.6))
        err_reselected.append(abs(x1 - 0.6))
        fresh = [h for h in hist if h.get("reselect")]
        assert len(fresh) == 4 and all(h["realisations"] == 8 for h in fresh)
        own = {h["overrides"][0]: h["objective"] for h in hist if not h.get("reselect")}
        assert f1 == own[f"a.x={x1}"] and all(h["realisations"] == 4 for h in hist if not h.get("reselect"))
    assert np.mean(err_reselected) < 0.8 * np.mean(err_least), (np.mean(err_reselected), np.mean(err_least))


def test_configurations_that_tie_on_the_search_realisations_are_re_evaluated_once():
    """Values that replay alike (a cap between two rings of cells) tie exactly on the search's
    realisations: the re-selection takes one of each objective value, so its fresh replays
    go to configurations that differ."""
    from caveflow.core.analysis.calibrate import FitParameter, search

    def stepped(ens):  # four plateaus in x, noise fixed by the plateau and the seeds
        level = int(float(ens.overrides[-1].split("=")[1]) * 3.999)
        noise = [np.random.default_rng([level, t.seed]).normal(0, 1) for t in ens.results]
        return float((level - 2) ** 2 + np.mean(noise))

    _, _, hist = search("case", 7, 4, _EchoExecutor(), [FitParameter("a.x", 0.0, 1.0, 0.1)], stepped,
                        max_evaluations=12, reselect=4, reselect_realisations=8)
    own = {h["overrides"][0]: h["objective"] for h in hist if not h.get("reselect")}
    elite = [own[h["overrides"][0]] for h in hist if h.get("reselect")]
    assert len(elite) == 4 and len(set(elite)) == 4


def test_a_fit_that_worsens_the_held_out_shifts_is_not_offered_as_calibrated(known, tmp_path, monkeypatch, capsys):
    """Where the held-out misfit rises, calibrate says so, exits 0, writes the values as
    not_improved.toml (never calibrated.toml) and removes an earlier run's calibrated.toml."""
    import caveflow.core.analysis.calibrate as calibration

    real = calibration.calibrate

    def worse(*args, **kwargs):
        cal = real(*args, **kwargs)
        cal.holdout["after"]["misfit"] = cal.holdout["before"]["misfit"] + 0.5
        return cal

    monkeypatch.setattr(calibration, "calibrate", worse)
    folder, rec = known
    out = tmp_path / "cal"
    out.mkdir()
    (out / "calibrated.toml").write_text("# an earlier calibration's\n")
    code = main(["calibrate", str(folder), "--recorded", str(rec), "--out", str(out), "--params", "flow.n",
                 "--realisations", "2", "--max-evaluations", "4", "--workers", "1", "--quiet"])
    assert code == 0
    text = capsys.readouterr().out
    assert "the fit is not an improvement" in text and "not_improved.toml" in text
    assert not (out / "calibrated.toml").exists()
    assert (out / "not_improved.toml").read_text().startswith("# NOT AN IMPROVEMENT")
    record = json.loads((out / "calibration.json").read_text())
    assert record["improved"] is False and record["fragment"] == "not_improved.toml"


def test_the_replay_memo_serves_a_kept_replay_once_and_only_what_it_kept():
    from caveflow.core.analysis.executor import ReplayMemo, RunTask, run_task

    class Counting:
        name = "counting"

        def __init__(self):
            self.ran = []

        def map(self, fn, items):
            self.ran += items
            if fn is not run_task:
                return [fn(x) for x in items]
            return [{"seed": t.seed, "overrides": t.overrides} for t in items]

    inner = Counting()
    memo = ReplayMemo(inner)
    tasks = [RunTask("case", s, ("a.x=1",), 10) for s in (1, 2)]
    memo.keeping = True
    first = memo.map(run_task, tasks)
    memo.keeping = False
    again = memo.map(run_task, tasks + [RunTask("case", 3, ("a.x=1",), 10)])
    assert again[:2] == first and memo.served == 2 and len(inner.ran) == 3
    memo.map(run_task, tasks)  # served once: now replayed
    assert memo.served == 2 and len(inner.ran) == 5
    assert memo.map(len, [[1, 2]]) == [2] and len(inner.ran) == 6  # not a replay: passed through
    memo.keeping = True
    memo.map(run_task, tasks)
    folder = memo._folder
    assert folder.is_dir() and len(list(folder.iterdir())) == 2  # kept on disk, not in memory
    memo.forget()
    assert not folder.exists()
