"""The diagnosis: residual scaling, locating, synthetic recordings, and blind verdicts on
concealed mechanisms (the CI-sized confusion test; the full matrix is benchmarks/confusion.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from caveflow.core.analysis.ensemble import Ensemble, run_ensemble
from caveflow.core.analysis.executor import LocalExecutor, SerialExecutor
from caveflow.core.analysis.residuals import bin_residuals
from caveflow.core.cli import main as caveflow
from caveflow.core.diagnosis.locate import locate, morans_i, neighbours
from caveflow.core.diagnosis.proving import SMALL_SECTOR, confusion, run_trial, trial_classes
from caveflow.core.diagnosis.synth import Concealment, random_concealment, read_truth, synthesize
from caveflow.core.inputs.case import load_case
from caveflow.core.inputs.layouts import caving_case

# the built-in mechanisms' blind-trial classes (a third-party plugin installed beside adds its own)
CLASSES = ("brow_wear", "fines_migration", "cave_direction", "lateral_dilution", "none")

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"nx_dp": 4, "ny_dp": 3}


@pytest.fixture(scope="module")
def small_case(tmp_path_factory):
    return caving_case(tmp_path_factory.mktemp("dg") / "case", seed=5, **SMALL)


def test_a_realisation_is_within_bounds_of_the_others(small_case):
    """The scaling: recordings that are one more realisation of the model (no noise added)
    give z of unit scale, and nothing is located."""
    case = load_case(small_case)
    ens = run_ensemble(str(case.path), 77, 5)
    truth = ens.results[4].draw  # the fifth realisation plays the mine
    rec = truth[["shift", "drawpoint", "grade", "dilution_pct"]]
    from caveflow.core.analysis.ensemble import Ensemble
    others = Ensemble(ens.case_path, (), ens.results[:4])
    binned, _ = bin_residuals(others, rec)
    z = binned.bins["z"].to_numpy()
    print("mean z^2 of one more realisation:", round(float(np.mean(z ** 2)), 2))
    assert 0.5 < np.mean(z ** 2) < 1.6, np.mean(z ** 2)
    loc = locate(binned.bins, case.drawpoints, case.schedule)
    assert loc["flagged"] == []


def test_dilution_read_by_eye_and_rounded_stays_of_unit_scale(small_case):
    """The fifth realisation plays the mine again, now sampled as `synth` reads a mine
    (dilution by eye, 4 points of noise, rounded to 5 %, within 0-100): dilution's z stays of
    unit scale (mean z^2 0.8-1.2 here), not shrunk by the reading's error measured where the
    model says 0 % (on this case the shift-to-shift estimate sees the noise too: without
    `_certain_zero` the figures are 1.0-1.2; the test below is where it alone sees it)."""
    from caveflow.core.analysis.ensemble import Ensemble
    from caveflow.core.diagnosis.synth import sample_recordings

    case = load_case(small_case)
    ens = run_ensemble(str(case.path), 77, 5)
    others = Ensemble(ens.case_path, (), ens.results[:4])
    for s in range(3):
        rec = sample_recordings(ens.results[4].draw, np.random.default_rng(s))
        binned, _ = bin_residuals(others, rec)
        dil = binned.bins[binned.bins["metric"] == "dilution"]
        assert 0.6 < np.mean(dil["z"] ** 2) < 1.5, np.mean(dil["z"] ** 2)


def test_the_reading_error_is_measured_where_every_realisation_says_zero():
    """Four realisations that all give 0 % dilution over the first 30 % of the column, and a
    mine read every 5 shifts (no two readings close enough for the shift-to-shift estimate)
    as 0 or 5 %: the noise is the readings' mean square there, and those bins' |z| stays
    under 6 (4.0 here). Without `_certain_zero` the noise was 0 and |z| reached 19, on the
    model's floor alone. Rows where the realisations agree on another value do not count."""
    from caveflow.core.analysis.ensemble import Ensemble
    from caveflow.core.analysis.executor import RunTask, TaskResult
    from caveflow.core.analysis.residuals import _certain_zero

    rng = np.random.default_rng(3)
    shifts, dps = np.arange(200), ["A", "B", "C", "D"]

    def table(dilution_after):
        rows = [(t, d, 10.0, 1.0, 0.0 if t < 120 else dilution_after(), t / 4.0) for d in dps for t in shifts]
        return pd.DataFrame(rows, columns=["shift", "drawpoint", "tonnes", "grade", "dilution_pct", "pct_column"])

    ens = Ensemble("x", (), [TaskResult(RunTask("x", i), table(lambda: rng.uniform(0, 40)),
                                        pd.DataFrame(columns=["shift", "drawpoint", "value"])) for i in range(4)])
    sampled = shifts[shifts % 5 == 0]
    rec = pd.DataFrame([(t, d, 5.0 * (rng.random() < 0.3) if t < 120 else float(rng.uniform(0, 40)))
                        for d in dps for t in sampled], columns=["shift", "drawpoint", "dilution_pct"])
    binned, _ = bin_residuals(ens, rec)
    early = rec[rec["shift"] < 120]["dilution_pct"]
    assert binned.noise_var["dilution"] == pytest.approx(float(np.mean(early ** 2)))
    zero_bins = binned.bins[(binned.bins["metric"] == "dilution") & (binned.bins["bin"] < 3)]
    assert len(zero_bins) == 12 and zero_bins["z"].abs().max() < 6
    real = np.array([[0.0, 0.0], [0.0, 5.0], [40.0, 40.0]] * 40)
    e = np.array([5.0, 1.0, 30.0] * 40)
    assert _certain_zero(e, real) == 25.0 and _certain_zero(e[:3], real[:3]) == 0.0  # too few rows


def test_locate_finds_a_planted_bias_and_its_cluster(small_case):
    case = load_case(small_case)
    ens = run_ensemble(str(case.path), 77, 4)
    rec = ens.results[0].draw[["shift", "drawpoint", "grade", "dilution_pct"]].copy()
    hit = ["P00", "P01", "P10"]
    rec.loc[rec["drawpoint"].isin(hit), "dilution_pct"] += 25.0
    from caveflow.core.analysis.ensemble import Ensemble
    binned, _ = bin_residuals(Ensemble(ens.case_path, (), ens.results[1:]), rec)
    loc = locate(binned.bins, case.drawpoints, case.schedule)
    assert set(hit) <= set(loc["flagged"])
    dil = [m for m in loc["mismatches"] if m["metric"] == "dilution_residual" and m["value"] > 0]
    assert dil and set(hit) <= set(dil[0]["drawpoints"])
    # a clustered pattern has a high Moran's I; a shuffled one does not
    w = neighbours(case.drawpoints)
    v = np.array([5.0 if d in hit else 0.0 for d in case.drawpoints["id"]])
    i, p = morans_i(v, w, np.random.default_rng(0))
    assert i > 0.2 and p < 0.05


def test_synth_writes_recordings_and_keeps_the_truth_apart(tmp_path, small_case, capsys):
    out = tmp_path / "rec" / "recorded.csv"
    code = caveflow(["synth", str(small_case), "--mechanism", "lateral_dilution", "--set", 'side="east"',
                     "--out", str(out), "--truth", str(tmp_path / "truth"), "--noise-seed", "3"])
    assert code == 0
    rec = pd.read_csv(out)
    assert set(rec.columns) == {"shift", "drawpoint", "grade", "dilution_pct", "tonnes"}  # nothing of the truth
    assert (rec["dilution_pct"] % 5 == 0).all() and rec["dilution_pct"].between(0, 100).all()
    truth = read_truth(tmp_path / "truth")
    assert truth.mechanism == "lateral_dilution" and truth.settings["side"] == "east"
    assert truth.drawpoints == ["P30", "P31", "P32"]  # the row along the east side
    drawn = load_case(small_case).schedule.query("tonnes >= 1")
    assert 0.2 < len(rec) / len(drawn) < 0.5  # sparse
    # bad input: exit 2, one line, nothing written
    assert caveflow(["synth", str(small_case), "--mechanism", "gremlins", "--out", str(tmp_path / "x.csv")]) == 2
    assert "gremlins" in capsys.readouterr().err and not (tmp_path / "x.csv").exists()


def test_random_concealments_vary_and_act_somewhere(small_case):
    rng = np.random.default_rng(0)
    brows = [random_concealment(small_case, "brow_wear", rng) for _ in range(4)]
    assert len({tuple(b.drawpoints) for b in brows}) > 1
    for b in brows:
        assert 3 <= len(b.drawpoints) <= 5 and b.settings["scope"] == b.drawpoints
    assert random_concealment(small_case, "none", rng).overrides() == []
    with pytest.raises(ValueError, match="cannot conceal .gremlins."):
        random_concealment(small_case, "gremlins", rng)


def _killed_after_journalling(args: list[str], out: Path, replays: int, timeout_s: float) -> Path:
    """`caveflow ARGS` started in its own session and SIGKILLed once its journal in `out`
    holds `replays` finished replays; returns the journal folder."""
    import signal
    import time

    from caveflow.core.analysis.executor import JOURNAL

    proc = subprocess.Popen([str(Path(sys.executable).parent / "caveflow"), *args], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    journal = out / JOURNAL
    deadline = time.time() + timeout_s
    while time.time() < deadline and proc.poll() is None and len(list(journal.glob("*.pkl.zst"))) < replays:
        time.sleep(0.05)
    assert proc.poll() is None, "the diagnosis finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    return journal


@pytest.mark.long(60)
def test_diagnose_names_a_concealed_lateral_dilution_and_writes_the_contract(tmp_path, capsys):
    """The CLI, end to end, on a concealed strip of waste to the east, killed with SIGKILL part
    way and resumed (the science check compares the result with an uninterrupted run's):
    verdict, located drawpoints on that side, diagnosis.json as in the contract, a fragment
    that loads, the held-out error lower, and a self-contained report."""
    folder = caving_case(tmp_path / "case", seed=9, **SMALL_SECTOR)
    synthesize(folder, Concealment("lateral_dilution", {"side": "east", "reach_m": 5.0}, ["P20", "P21", "P22"]),
               folder / "recorded.csv", tmp_path / "truth", noise_seed=4)
    out = tmp_path / "dg"
    args = ["diagnose", str(folder), "--recorded", str(folder / "recorded.csv"), "--out", str(out),
            "--realisations", "3", "--max-evaluations", "4", "--workers", "2", "--quiet"]
    journal = _killed_after_journalling(args, out, 40, timeout_s=300)
    assert not (out / "diagnosis.json").exists()
    code = caveflow([*args, "--resume"])
    assert code == 0 and not journal.exists()
    d = json.loads((out / "diagnosis.json").read_text())
    assert d["verdict"] == "lateral_dilution"
    assert {"verdict", "mismatches", "explanations", "fit"} <= set(d)
    sel = [e for e in d["explanations"] if e["selected"]]
    assert len(sel) == 1 and sel[0]["mechanism"] == "lateral_dilution" and sel[0]["pruned"] is None
    assert {"mechanism", "drawpoints", "parameters", "evidence", "selected"} <= set(sel[0])
    assert sel[0]["options"]["side"] == "east"
    # every side in and beyond the grid at the probes, and a corner only where the two best sides meet
    from caveflow.plugins.lateral_dilution import LateralDilution
    alts = [(a["options"], a["deviance"]) for a in sel[0]["alternatives"]]
    first = sorted(alts[:8], key=lambda a: a[1])
    assert len(alts) == 8 + len(LateralDilution.diagnosis_alternatives(first))
    assert [a[0] for a in alts[8:]] == LateralDilution.diagnosis_alternatives(first)
    assert set(d["explanations"][0]) >= {"mechanism", "evidence"}
    assert {e["mechanism"] for e in d["explanations"]} >= {"brow_wear", "fines_migration", "cave_direction"}
    assert set(d["locate"]["flagged"]) & {"P20", "P21", "P22"}
    for m in d["mismatches"]:
        assert {"drawpoints", "shift_from", "shift_to", "metric", "value"} <= set(m)
    fit = d["fit"]
    assert fit["metric"] == "grade_rmse"
    assert fit["holdout"]["after"] < fit["holdout"]["before"]
    assert fit["dilution_rmse"]["calibration"]["after"] < fit["dilution_rmse"]["calibration"]["before"]
    # the held-out check that selected it: the held-out bins' deviance fell by more than the margin
    gain = fit["deviance"]["holdout"]["before"] - sel[0]["deviance_holdout"]
    assert gain > d["holdout_deviance_min_gain"] > 0, gain
    # and it was judged on more realisations than the fit's 3 (`HOLDOUT_REALISATIONS`)
    assert d["realisations"] == 3 and d["holdout_realisations"] == 12
    frag = tomllib.loads((out / "diagnosis_case.toml").read_text())
    assert frag["rules"]["lateral_dilution"]["enabled"] is True
    assert frag["rules"]["lateral_dilution"]["side"] == "east"
    page = (out / "report.html").read_text()
    assert "lateral" in page.lower()
    assert page.count('src="data:image/png;base64,') >= 6 and "base64,<img" not in page  # maps and series, whole
    assert "http://" not in page and "https://" not in page and "<script" not in page
    printed = capsys.readouterr().out
    assert "verdict: lateral_dilution" in printed
    assert "resumed: " in printed and "replays taken from the journal" in printed


def test_diagnose_can_hold_out_each_drawpoints_last_shifts(tmp_path):
    """`--hold-out drawpoint`: every drawpoint recorded on 3 or more shifts is judged on its
    own last shifts, and diagnosis.json and the report say how the rows were held out."""
    folder = caving_case(tmp_path / "case", seed=9, **SMALL_SECTOR)
    synthesize(folder, Concealment("lateral_dilution", {"side": "east", "reach_m": 5.0}, ["P20", "P21", "P22"]),
               folder / "recorded.csv", tmp_path / "truth", noise_seed=4)
    out = tmp_path / "dg"
    code = caveflow(["diagnose", str(folder), "--recorded", str(folder / "recorded.csv"), "--out", str(out),
                     "--hold-out", "drawpoint", "--realisations", "2",
                     "--max-evaluations", "3", "--workers", "1", "--quiet"])
    assert code == 0
    d = json.loads((out / "diagnosis.json").read_text())
    rec = pd.read_csv(folder / "recorded.csv")
    judged = int((rec.groupby("drawpoint")["shift"].nunique() >= 3).sum())
    assert d["hold_out"]["by"] == "drawpoint" and d["hold_out"]["held_drawpoints"] == judged > 0
    assert 0.2 * len(rec) < d["hold_out"]["held_rows"] < 0.45 * len(rec)
    assert "each drawpoint" in (out / "report.html").read_text()


@pytest.mark.science
@pytest.mark.long(45)
def test_a_mismatch_that_a_refit_removes_is_miscalibration(tmp_path):
    """Recordings made with an arching threshold of 7 (the case says 4), nothing concealed: the verdict
    is none, and the report names the refit as miscalibration, with the threshold raised and
    the held-out deviance lowered by more than the margin. (Not necessarily to 7: the refit
    fits n and the threshold together, and a lower n with a threshold of 5 fits these
    recordings about as well.)"""
    folder = caving_case(tmp_path / "case", seed=12, **SMALL_SECTOR)
    synthesize(folder, Concealment("none"), folder / "recorded.csv", tmp_path / "truth", noise_seed=6,
               overrides=("rules.arching.threshold=7",))
    case = load_case(folder, ['tables.recorded="recorded.csv"'])
    ex = LocalExecutor(2)
    try:
        from caveflow.core.diagnosis.diagnose import diagnose
        d = diagnose(case, case.recorded, realisations=3, executor=ex, max_evaluations=6)
    finally:
        ex.close()
    r = d.report
    print(r["summary"], r["baseline"])
    assert r["verdict"] == "none"
    assert r["baseline"]["miscalibration"] is not None
    assert r["baseline"]["miscalibration"]["rules.arching.threshold"] > 4
    assert "miscalibration" in r["summary"]
    dev = r["fit"]["deviance"]["holdout"]
    assert dev["before"] - dev["after"] > r["holdout_deviance_min_gain"]


@pytest.mark.science
@pytest.mark.long(120)
@pytest.mark.parametrize("concealed", CLASSES)
def test_fast_confusion_one_blind_trial_per_class(tmp_path, concealed):
    """Each of the five classes concealed once, at random, on its own small sector; the
    diagnosis runs blind and names it (on pure noise: none), and the drawpoints it explains
    overlap the true ones. This 3 x 3 sector with 3 realisations, 6 evaluations a fit and one
    alternative fitted per candidate (CI's time; the default fits two) is smaller than any a
    mine would diagnose (the full matrix, 5 trials a class on the 4 x 4 sector with the
    defaults, is in the README from benchmarks/confusion.py).

    One trial a test, its replays in the test's own process (the same numbers as on worker
    processes, `executor`): pytest-xdist spreads the five over its workers, with nothing
    else started."""
    # the held-out gap is not asserted here: 2 evaluation realisations (the least) of each model
    t = run_trial(concealed, 1, tmp_path / concealed, SerialExecutor(), realisations=3, max_evaluations=6,
                  case_kw=SMALL_SECTOR, fit_top=1, eval_realisations=2)
    print(t.concealed, t.verdict, t.evidence, t.true_settings, t.fitted, t.gap_closed_grade, t.gap_closed_dilution)
    assert t.verdict == concealed, (t.verdict, t.evidence)
    if concealed != "none":
        assert t.overlap(), (t.true_drawpoints, t.explained)
    else:  # the successive halving's way back: with no candidate passing, every one is fitted whole
        assert not any(c["pruned"] for c in t.candidates), t.candidates
    assert not any(c["pruned"] for c in t.candidates if c["mechanism"] == t.verdict)  # named only fitted whole


def test_confusion_counts_verdicts_by_concealed_class():
    class T:
        def __init__(self, concealed, verdict):
            self.concealed, self.verdict = concealed, verdict

    m = confusion([T("brow_wear", "brow_wear"), T("brow_wear", "none"), T("none", "none"),
                   T("cave_direction", "lateral_dilution")], CLASSES)
    assert list(m.index) == list(CLASSES) and list(m.columns) == list(CLASSES) + ["unexplained"]
    assert set(CLASSES) <= set(trial_classes())
    assert m.loc["brow_wear", "brow_wear"] == 1 and m.loc["brow_wear", "none"] == 1
    assert m.loc["cave_direction", "lateral_dilution"] == 1 and m.loc["none", "none"] == 1
    assert m.to_numpy().sum() == 4 and np.trace(m.to_numpy()) == 2


def test_make_demo_case_script_makes_the_shipped_case(tmp_path):
    subprocess.run([sys.executable, str(ROOT / "schedules" / "concealed_demo" / "make_case.py"), "--out",
                    str(tmp_path)], check=True, capture_output=True)
    for name in ("drawpoints.csv", "schedule.csv", "recorded.csv"):
        pd.testing.assert_frame_equal(pd.read_csv(tmp_path / name),
                                      pd.read_csv(ROOT / "schedules" / "concealed_demo" / name))
    assert read_truth(tmp_path / "truth").mechanism == "lateral_dilution"


def test_the_fast_deviance_equals_the_binned_chi_square(small_case):
    """`Deviance` (the diagnosis's scorer, joins done once) gives bin_residuals' chi-square
    on the calibration, held-out and whole rows, for the baseline and a changed model,
    including rows some realisations did not draw."""
    from caveflow.core.analysis.calibrate import split_recorded
    from caveflow.core.analysis.residuals import Deviance

    conc = Concealment("fines_migration", {"percolation": 0.6}, [])
    rec = synthesize(small_case, conc, small_case / "rec_dev.csv", small_case / "truth_dev", noise_seed=3)
    base, other = (run_ensemble(str(small_case), 5, 3, overrides=o) for o in ((), ("flow.n=2.6",)))
    # realisations that missed some shifts (their rows gone, as for a drawpoint hung up): two
    # of three miss different rows, so some rows are left with one realisation (not scored)
    other.results[1].draw = other.results[1].draw.iloc[::3]
    other.results[2].draw = other.results[2].draw.iloc[1::3]
    split = split_recorded(rec, 0.7)
    whole, ref_all = bin_residuals(base, rec)
    for rows, scale_of in ((split.calibration(rec), None), (split.held_out(rec), whole)):
        scale, ref = bin_residuals(base, rows, scale=scale_of)
        score = Deviance(rows, ref, scale)
        for e in (base, other):
            assert score(e) == pytest.approx(bin_residuals(e, rows, ref, scale)[0].chi2(), rel=1e-12)
            parts = score.by_metric(e)
            assert {"grade", "dilution"} <= set(parts) and sum(parts.values()) == pytest.approx(score(e))
            # a bootstrap resample scored from the values looked up once is the resampled ensemble's
            pick = np.array([2, 0, 2])
            resampled = Ensemble(e.case_path, e.overrides, [e.results[i] for i in pick])
            assert score.score(score.values(e), pick) == score.by_metric(resampled)
    assert Deviance(rec, ref_all, whole)(other) == pytest.approx(bin_residuals(other, rec, ref_all, whole)[0].chi2(),
                                                                 rel=1e-12)


def test_held_out_gap_is_one_for_the_truth_nought_for_the_baseline_with_its_spread(small_case):
    """`proving.held_out_errors`: a fitted model that is the true one closes the whole gap on
    every metric the truth moves, one that is the baseline closes none, both with a bootstrap
    spread of 0 (the three models resampled alike, their seeds paired); a model between them
    closes part of it, with a spread above 0. The measuring seeds are none of the diagnosis's."""
    from caveflow.core.analysis.calibrate import split_recorded
    from caveflow.core.analysis.executor import realisation_seed
    from caveflow.core.diagnosis.proving import EVAL_REALISATIONS, EVAL_SEED_OFFSET, held_out_errors

    truth = ("rules.fines_migration.enabled=true", "rules.fines_migration.percolation=0.8")
    conc = Concealment("fines_migration", {"percolation": 0.8}, [])
    rec = synthesize(small_case, conc, small_case / "rec_gap.csv", small_case / "truth_gap", noise_seed=4)
    held = split_recorded(rec, 0.7)
    scales = {"grade": float(rec["grade"].std()), "dilution_pct": float(rec["dilution_pct"].std())}
    base, true, half = (run_ensemble(str(small_case), 5, 4, overrides=o)
                        for o in ((), truth, truth[:1] + ("rules.fines_migration.percolation=0.4",)))
    for fitted, closed in ((true, 1.0), (base, 0.0)):
        out = held_out_errors({"baseline": base, "fitted": fitted, "true": true}, rec, held, scales, resamples=40)
        gaps = {m: v for m, v in out["gap_se"].items() if v is not None}
        assert {"grade", "dilution"} <= set(gaps), out["deviance"]
        for m in gaps:
            d = out["deviance"]
            assert (d["baseline"][m] - d["fitted"][m]) / (d["baseline"][m] - d["true"][m]) == pytest.approx(closed)
            assert gaps[m] == pytest.approx(0.0, abs=1e-9)
    out = held_out_errors({"baseline": base, "fitted": half, "true": true}, rec, held, scales, resamples=40)
    assert any(v is not None and v > 0 for v in out["gap_se"].values()), out
    mine = {realisation_seed(5, r) for r in range(4)}
    assert not mine & {realisation_seed(5 + EVAL_SEED_OFFSET, r) for r in range(EVAL_REALISATIONS)}


def test_scope_moves_add_the_ring_and_take_out_members():
    """On a 4 x 3 grid at 15 m, a 2-drawpoint scope's moves add each drawpoint within 1.5
    spacings of a member (its ring, diagonals included) and remove each member."""
    from caveflow.core.diagnosis.diagnose import scope_moves

    dps = pd.DataFrame([(f"D{i}{j}", 15.0 * i, 15.0 * j) for i in range(4) for j in range(3)], columns=["id", "x", "y"])
    moves = scope_moves(["D00", "D10"], dps)
    added = sorted(set(m for mv in moves if len(mv) == 3 for m in mv) - {"D00", "D10"})
    assert added == ["D01", "D11", "D20", "D21"]
    assert sorted(mv for mv in moves if len(mv) == 1) == [["D00"], ["D10"]]
    assert all(mv == sorted(mv) for mv in moves)
    assert scope_moves(["D11"], dps) and all(len(mv) == 2 for mv in scope_moves(["D11"], dps))  # one member stays


def test_scope_alternatives_are_the_located_set_and_two_sizes_of_neighbourhood():
    """On a 4 x 4 grid at 15 m with D11 and then D22 furthest out of bounds: the located set
    first, then D11 with its 3 nearest and with its 4 nearest, then the same about D22; no
    alternative twice, and none about a drawpoint beyond the `seeds` furthest out."""
    from caveflow.core.diagnosis.diagnose import SCOPE_SIZES, scope_alternatives

    dps = pd.DataFrame([(f"D{i}{j}", 15.0 * i, 15.0 * j) for i in range(4) for j in range(4)], columns=["id", "x", "y"])
    z = {"D11": 6.0, "D22": 5.0, "D33": 4.0}
    scores = pd.DataFrame([(m, d, z.get(d, 0.1)) for m in ("grade_residual", "dilution_residual") for d in dps["id"]],
                          columns=["metric", "drawpoint", "Z"])
    alts = scope_alternatives(scores, dps, ["D22", "D11"], seeds=2)
    assert SCOPE_SIZES == (4, 5)
    assert alts[0] == ["D11", "D22"]
    assert [len(a) for a in alts[1:]] == [4, 5, 4, 5]
    # four drawpoints are 15 m from D11: the nearest are taken in the table's order
    assert alts[1] == ["D01", "D10", "D11", "D12"] and alts[2] == ["D01", "D10", "D11", "D12", "D21"]
    assert alts[3] == ["D12", "D21", "D22", "D23"] and alts[4] == ["D12", "D21", "D22", "D23", "D32"]
    assert not any("D33" in a for a in alts)
    assert len({tuple(a) for a in alts}) == len(alts)
    # one size gives the neighbourhoods of that size alone (as before SCOPE_SIZES)
    assert [len(a) for a in scope_alternatives(scores, dps, [], seeds=3, sizes=(4,))] == [4, 4, 4]


def test_probe_points_spread_over_every_parameter():
    """The probes of a candidate's alternatives: 1/4, 1/2, 3/4 of one parameter's range; for
    three parameters six points inside their ranges, each range covered in both halves, no
    two alike."""
    from caveflow.core.analysis.calibrate import FitParameter
    from caveflow.core.diagnosis.diagnose import probes

    rate = FitParameter("rules.x.rate", 0.2, 8.0, 1.0)
    assert sorted(v for (v,) in probes([rate])) == pytest.approx([2.15, 4.1, 6.05])
    three = [rate, FitParameter("rules.x.width", 3.0, 12.0, 5.0), FitParameter("rules.x.k", 0.0, 1.0, 0.5)]
    pts = np.array(probes(three))
    lo, hi = np.array([p.lower for p in three]), np.array([p.upper for p in three])
    assert pts.shape == (6, 3) and ((pts > lo) & (pts < hi)).all()
    assert len({tuple(p) for p in pts}) == 6
    mid = (lo + hi) / 2
    assert all((pts[:, d] < mid[d]).any() and (pts[:, d] > mid[d]).any() for d in range(3))


def test_refine_scope_takes_the_best_single_move_while_it_gains():
    """`refine_scope` on a 4 x 3 grid, against a deviance that counts the drawpoints a scope
    gets wrong against a true {D10, D11, D20, D21} (10 a drawpoint): from {D00, D10} it adds
    or removes one drawpoint a round, the best move each time, and stops where no move gains
    more than SCOPE_MIN_GAIN or after SCOPE_ROUNDS rounds; every move tried is counted; the
    parameter overrides it was given are on every configuration; options without a scope
    list come back untouched."""
    import caveflow.core.diagnosis.diagnose as dg

    dps = pd.DataFrame([(f"D{i}{j}", 15.0 * i, 15.0 * j) for i in range(4) for j in range(3)], columns=["id", "x", "y"])
    truth = {"D10", "D11", "D20", "D21"}
    seen = []

    def deviance(conf):
        (scope,) = [json.loads(kv.split("=", 1)[1]) for kv in conf if kv.startswith("rules.bw.scope=")]
        return 10.0 * len(truth.symmetric_difference(scope))

    def deviances(confs):  # 4 realisations a configuration, each replayed
        seen.extend(confs)
        return [deviance(c) for c in confs], 4 * len(confs)

    params = ("rules.bw.rate=2.0",)
    start = {"scope": ["D00", "D10"]}
    chosen, chi, tried, runs = dg.refine_scope("bw", start, deviance(dg._option_overrides("bw", start) + params),
                                               params, dps, deviances, lambda _m: None)
    rounds = min(dg.SCOPE_ROUNDS, 4)  # three additions and one removal reach the truth
    assert chi == 10.0 * max(0, 4 - rounds) and set(chosen["scope"]) <= truth | {"D00"}
    assert tried == len(seen) and runs == 4 * tried and all(c[-1] == params[0] for c in seen)
    if dg.SCOPE_ROUNDS >= 4:
        assert chosen["scope"] == sorted(truth)
    assert dg.refine_scope("bw", {"side": "west"}, 5.0, params, dps, deviances,
                           lambda _m: None) == ({"side": "west"}, 5.0, 0, 0)


def test_a_rules_diagnosis_effort_multiplies_its_fit_and_polish_only(tmp_path, monkeypatch):
    """`diagnosis_effort` reaches the search: brow wear (3) is fitted and polished with three
    times `max_evaluations`, fines migration (1) and the base parameters' refit with it as
    given. The search is stood in for (it records its budget), and stops the diagnosis at the
    candidate's fit (the only candidate, so successive halving keeps it); one probe a
    parameter and no scope moves keep the replays few."""
    import caveflow.core.diagnosis.diagnose as dg
    from caveflow.plugins.brow_wear import BrowWear
    from caveflow.plugins.fines_migration import FinesMigration

    class Stop(Exception):
        pass

    folder = caving_case(tmp_path / "case", seed=5, **SMALL_SECTOR)
    synthesize(folder, Concealment("none"), folder / "recorded.csv", tmp_path / "truth", noise_seed=1)
    case = load_case(folder, ['tables.recorded="recorded.csv"'])
    budgets = []

    def search(path, seed, K, executor, params, objective, *, max_evaluations, polish_evaluations, start,
               base_overrides=(), **kw):
        budgets.append((base_overrides[0].split(".")[1] if base_overrides else "base",
                        max_evaluations, polish_evaluations))
        if len(budgets) == 2:
            raise Stop
        return list(start), 1e9, []

    monkeypatch.setattr(dg, "search", search)
    monkeypatch.setattr(dg, "refine_scope", lambda mechanism, chosen, chi, *a: (chosen, chi, 0, 0))
    monkeypatch.setattr(dg, "probes", lambda params: [[p.value for p in params]])
    for rule, budget in ((BrowWear, 15), (FinesMigration, 5)):
        budgets.clear()
        monkeypatch.setattr(dg, "candidate_rules", lambda case, registry, rule=rule: [rule])
        with pytest.raises(Stop):
            dg.diagnose(case, case.recorded, realisations=2, max_evaluations=5, fit_top=1)
        assert budgets == [("base", 5, 5), (rule.name, budget, budget)]


def test_successive_halving_fits_the_better_half_at_the_probes_whole(tmp_path, monkeypatch):
    """Step 4 on two candidates: both at their probes on half the realisations, then only the
    better there fitted whole (the search is stood in for, and stops the diagnosis there)."""
    import caveflow.core.diagnosis.diagnose as dg
    from caveflow.plugins.brow_wear import BrowWear
    from caveflow.plugins.lateral_dilution import LateralDilution

    class Stop(Exception):
        pass

    folder = caving_case(tmp_path / "case", seed=9, **SMALL_SECTOR)
    synthesize(folder, Concealment("lateral_dilution", {"side": "east", "reach_m": 5.0}, ["P20", "P21", "P22"]),
               folder / "recorded.csv", tmp_path / "truth", noise_seed=4)
    case = load_case(folder, ['tables.recorded="recorded.csv"'])
    fitted = []

    def search(path, seed, K, executor, params, objective, *, start, base_overrides=(), **kw):
        fitted.append((base_overrides[0].split(".")[1] if base_overrides else "base", K))
        if len(fitted) == 2:
            raise Stop
        return list(start), 1e9, []

    monkeypatch.setattr(dg, "search", search)
    monkeypatch.setattr(dg, "refine_scope", lambda mechanism, chosen, chi, *a: (chosen, chi, 0, 0))
    monkeypatch.setattr(dg, "candidate_rules", lambda case, registry: [BrowWear, LateralDilution])
    with pytest.raises(Stop):
        dg.diagnose(case, case.recorded, realisations=2, max_evaluations=4, fit_top=1)
    assert fitted == [("base", 2), ("lateral_dilution", 2)]


def test_successive_halving_keeps_one_form_of_each_of_the_better_half_of_the_mechanisms():
    """The first cut counts mechanisms, not rule sets: two forms of fines migration compete for
    one place, and the better half of the mechanisms (rounded up) each keep their best form."""
    from caveflow.core.diagnosis.diagnose import _halve_over_mechanisms

    ranked = [("fines_migration", "fines_migration"), ("fines_entry", "fines_migration"),
              ("lateral_dilution", "lateral_dilution"), ("cave_direction", "cave_direction"),
              ("brow_wear", "brow_wear")]
    assert _halve_over_mechanisms(ranked) == {"fines_migration", "lateral_dilution"}
    assert _halve_over_mechanisms(ranked[1:]) == {"fines_entry", "lateral_dilution"}
    assert _halve_over_mechanisms([ranked[2], ranked[1], ranked[0]]) == {"lateral_dilution"}
    assert _halve_over_mechanisms([("a", "a")]) == {"a"}
    assert _halve_over_mechanisms([]) == set()


def test_a_rule_set_registered_in_this_process_only_is_refused_before_any_replay(small_case):
    """The replays load plugins from the installed entry points; a candidate registered inline
    would be proposed and then be unknown to them, so it is refused at once."""
    from caveflow.core.diagnosis.diagnose import diagnose
    from caveflow.core.plugin.hookspecs import hookimpl
    from caveflow.core.plugin.registry import load_registry
    from caveflow.core.plugin.rules import Parameter, RuleSet

    class InlineOnly(RuleSet):
        """Test rule: a candidate, having a parameter to fit."""

        name = "inline_only"
        summary = "does nothing"
        source = "test fixture"
        parameters = (Parameter("reach_m", "m", default=1.0, lower=0.0, upper=5.0, doc="test", fittable=True),)

    class Plugin:
        @hookimpl
        def caveflow_rule_sets(self):
            return [InlineOnly]

    reg = load_registry()
    reg.register(Plugin(), name="inline-only")
    case = load_case(small_case)
    rec = pd.DataFrame({"shift": range(8), "drawpoint": str(case.drawpoints["id"].iloc[0]), "grade": 1.0})
    with pytest.raises(ValueError, match=r"\['inline_only'\] are registered in this process only"):
        diagnose(case, rec, registry=reg)


def test_a_production_record_keeps_the_tonnes_of_every_shift():
    """`Sampling.tonnes_every_shift`: every scheduled row with its tonnes (0 where nothing
    came), grade and dilution only where sampled, and the same samples as without it."""
    from caveflow.core.diagnosis.synth import Sampling, sample_recordings

    rng = np.random.default_rng(0)
    draw = pd.DataFrame({"shift": np.repeat(np.arange(120), 2), "drawpoint": ["A", "B"] * 120,
                         "tonnes": np.where(np.arange(240) % 7 == 0, 0.0, 5.0),
                         "grade": rng.uniform(0.5, 1.5, 240), "dilution_pct": rng.uniform(0, 60, 240)})
    sparse = sample_recordings(draw, np.random.default_rng(3))
    full = sample_recordings(draw, np.random.default_rng(3), Sampling(tonnes_every_shift=True))
    assert len(full) == len(draw) and (full["tonnes"] == 0).sum() == (draw["tonnes"] == 0).sum()
    measured = full.dropna(subset=["grade"])
    pd.testing.assert_frame_equal(measured.reset_index(drop=True), sparse.reset_index(drop=True), check_like=True)
    assert full["dilution_pct"].isna().sum() == len(draw) - len(sparse)


@pytest.mark.science
@pytest.mark.long(60)
def test_a_diagnosis_killed_part_way_and_resumed_reaches_the_same_result(tmp_path):
    """A diagnosis killed with SIGKILL part way (a batch system's time limit, a lost node) keeps
    a journal of the replays it finished in --out, each written whole or not at all; started
    again with --resume it takes them from there and writes the diagnosis an uninterrupted run
    writes."""
    folder = caving_case(tmp_path / "case", seed=9, **SMALL_SECTOR)
    synthesize(folder, Concealment("lateral_dilution", {"side": "east", "reach_m": 5.0}, ["P20", "P21", "P22"]),
               folder / "recorded.csv", tmp_path / "truth", noise_seed=4)
    args = ["diagnose", str(folder), "--recorded", str(folder / "recorded.csv"), "--realisations", "3",
            "--max-evaluations", "4", "--workers", "1", "--quiet"]
    assert caveflow([*args, "--out", str(tmp_path / "whole")]) == 0

    journal = _killed_after_journalling([*args, "--out", str(tmp_path / "again")], tmp_path / "again", 60,
                                        timeout_s=600)
    kept = len(list(journal.glob("*.pkl.zst")))
    assert kept >= 60 and not (tmp_path / "again" / "diagnosis.json").exists()
    assert caveflow([*args, "--out", str(tmp_path / "again"), "--resume"]) == 0
    assert not journal.exists()

    def result(out):
        d = json.loads((out / "diagnosis.json").read_text())
        return {k: v for k, v in d.items() if k not in ("wall_s", "timing")}

    assert result(tmp_path / "again") == result(tmp_path / "whole")
