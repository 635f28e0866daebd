"""`caveflow compare`: Table II / III statistics, sparse recordings, ensembles, executors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from caveflow.core.analysis.compare import compare
from caveflow.core.analysis.ensemble import Ensemble, run_ensemble
from caveflow.core.analysis.executor import (
    DaskExecutor,
    LocalExecutor,
    RunTask,
    TaskResult,
    realisation_seed,
)
from caveflow.core.cli import main
from conftest import write_case


def fake_ensemble(draws: list[pd.DataFrame], entries: list[pd.DataFrame] | None = None) -> Ensemble:
    entries = entries or [pd.DataFrame(columns=["shift", "drawpoint", "value"]) for _ in draws]
    return Ensemble("x", (), [TaskResult(RunTask("x", i), d, e) for i, (d, e) in enumerate(zip(draws, entries, strict=True))])


def draw_table(grades: dict[str, list[float]], dilution: dict[str, list[float]] | None = None) -> pd.DataFrame:
    rows = []
    for dp, gs in grades.items():
        for s, g in enumerate(gs):
            d = dilution[dp][s] if dilution else 0.0
            rows.append((s, dp, 10.0, g, d, 10.0 * (s + 1)))
    return pd.DataFrame(rows, columns=["shift", "drawpoint", "tonnes", "grade", "dilution_pct", "pct_column"])


DPS = pd.DataFrame({"id": ["A", "B", "C"], "x": [0.0, 10.0, 20.0], "y": 0.0, "cluster": ["1", "1", "2"]})


def test_relative_error_is_simulated_minus_measured_over_measured_per_drawpoint_and_cluster():
    sim = draw_table({"A": [1.0, 1.0, 1.0, 1.0], "B": [0.5, 0.5, 0.5, 0.5], "C": [2.0, 2.0, 2.0, 2.0]})
    # measured: A 20 % under the model every shift, B exact, C alternately 2.5 and 2.0 (sparse: 2 shifts)
    rec = pd.DataFrame({"shift": [0, 1, 2, 3, 0, 2, 1, 3], "drawpoint": ["A"] * 4 + ["B"] * 2 + ["C"] * 2,
                        "grade": [0.8] * 4 + [0.5, 0.5] + [2.5, 2.0]})
    c = compare(fake_ensemble([sim]), rec, DPS, 10.0)
    per = c.per_drawpoint.set_index("drawpoint")
    assert per.loc["A", "mean_rel_error_pct"] == pytest.approx(25.0)
    assert per.loc["A", "std_rel_error_pct"] == pytest.approx(0.0)
    assert per.loc["B", "mean_rel_error_pct"] == pytest.approx(0.0)
    assert per.loc["C", "mean_rel_error_pct"] == pytest.approx((-20.0 + 0.0) / 2)
    assert per.loc["C", "n_shifts"] == 2
    cl = c.per_cluster.set_index("cluster")
    assert cl.loc["1", "mean_rel_error_pct"] == pytest.approx((4 * 25.0 + 2 * 0.0) / 6)
    assert c.stats["grade_rmse"] == pytest.approx(np.sqrt((4 * 0.2 ** 2 + 0.5 ** 2) / 8))


def test_recorded_shifts_the_simulation_did_not_draw_are_counted_not_compared():
    sim = draw_table({"A": [1.0, 1.0], "B": [1.0, 1.0], "C": [1.0, 1.0]})
    rec = pd.DataFrame({"shift": [0, 1, 5, 9], "drawpoint": ["A", "A", "A", "B"], "grade": [1.0, 1.0, 0.3, 0.3]})
    c = compare(fake_ensemble([sim]), rec, DPS, 10.0)
    assert c.stats["compared_rows"] == 2
    assert c.stats["recorded_rows_not_drawn_in_simulation"] == 2
    assert c.stats["grade_rmse"] == 0.0


def test_ensemble_mean_and_band_are_over_the_realisations():
    a = draw_table({"A": [1.0, 0.0]})
    b = draw_table({"A": [0.0, 0.0]})
    s = fake_ensemble([a, b]).summary().set_index(["shift", "drawpoint"])
    assert s.loc[(0, "A"), "grade"] == 0.5
    assert s.loc[(0, "A"), "n_real"] == 2
    assert s.loc[(0, "A"), "grade_p10"] == pytest.approx(0.1)
    assert s.loc[(0, "A"), "grade_p90"] == pytest.approx(0.9)


def test_ped_table_ii_sees_both_sides_through_the_same_sampling():
    grades = {"A": [1.0] * 4, "B": [1.0] * 4, "C": [1.0] * 4}
    sim1 = draw_table(grades, {"A": [0, 0, 20, 40], "B": [0, 5, 30, 50], "C": [0, 0, 0, 12]})
    sim2 = draw_table(grades, {"A": [0, 20, 20, 40], "B": [0, 5, 30, 50], "C": [0, 0, 0, 5]})
    entries = [pd.DataFrame({"shift": [2, 1, 3], "drawpoint": ["A", "B", "C"], "value": [30.0, 20.0, 40.0]}),
               pd.DataFrame({"shift": [1, 2], "drawpoint": ["A", "B"], "value": [20.0, 30.0]})]
    # sampled: A at shifts 1 and 3 (enters at 3: 40 % of column), B at 0 and 2 (at 2: 30 %), C at 3 (never)
    rec = pd.DataFrame({"shift": [1, 3, 0, 2, 3], "drawpoint": ["A", "A", "B", "B", "C"],
                        "dilution_pct": [0, 15, 0, 35, 5]})
    c = compare(fake_ensemble([sim1, sim2], entries), rec, DPS, 10.0, window=1)
    ped = c.ped.set_index("drawpoint")
    # realisation 1 enters A at shift 3 (40 %), realisation 2 already at the sample of shift 1 (20 %)
    assert ped.loc["A", "ped_observed"] == 40.0 and ped.loc["A", "ped_simulated"] == 30.0
    assert ped.loc["B", "ped_observed"] == 30.0 and ped.loc["B", "ped_simulated"] == 30.0
    assert np.isnan(ped.loc["C", "ped_observed"]) and ped.loc["C", "n_diluted"] == 1
    assert ped.loc["B", "ped_simulated_run"] == 25.0  # the runs' own events, every shift
    p = c.stats["ped"]
    assert p["n"] == 2 and p["observed_mean"] == 35.0 and p["simulated_mean"] == 30.0
    assert p["simulated_only"] == 1
    assert p["t_statistic"] < 0  # simulated earlier than observed


def recordings_from(draw: pd.DataFrame, rng: np.random.Generator, every: int = 3) -> pd.DataFrame:
    """Sparse noisy recordings of a run: every `every`-th shift, grade x lognormal(5 %)."""
    rec = draw[draw["shift"] % every == 0]
    return pd.DataFrame({"shift": rec["shift"], "drawpoint": rec["drawpoint"],
                         "grade": rec["grade"] * rng.lognormal(0, 0.05, len(rec)),
                         "dilution_pct": np.clip(rec["dilution_pct"] + rng.normal(0, 2, len(rec)), 0, 100)})


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    folder = write_case(tmp_path_factory.mktemp("cmp") / "c", nx=12, ny=8, nz=24, shifts=50, tonnes=[3.0, 2.0],
                        contact_k=10)
    return folder


def test_compare_command_writes_the_contract_json_tables_and_a_self_contained_report(tiny, tmp_path):
    from caveflow.core.engine.simulate import simulate
    from caveflow.core.inputs.case import load_case

    draw = simulate(load_case(tiny), seed=99).draw
    rec = recordings_from(draw, np.random.default_rng(1))
    rec.to_csv(tmp_path / "recorded.csv", index=False)
    out = tmp_path / "out"
    code = main(["compare", str(tiny), "--recorded", str(tmp_path / "recorded.csv"), "--out", str(out),
                 "--realisations", "2", "--workers", "1"])
    assert code == 0
    j = json.loads((out / "compare.json").read_text())
    for key in ("grade_rmse", "dilution_rmse", "ped", "drawpoints", "clusters"):
        assert key in j
    for key in ("n", "observed_mean", "simulated_mean", "observed_std", "simulated_std", "pearson_r",
                "t_statistic", "p_value"):
        assert key in j["ped"]
    assert {d["drawpoint"] for d in j["drawpoints"]} == {"DP1", "DP2"}
    assert j["realisations"] == 2 and j["compared_rows"] > 0
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 4 and "<script" not in html and "http" not in html
    assert pd.read_parquet(out / "compare_drawpoints.parquet")["mean_rel_error_pct"].notna().all()


def test_compare_with_a_bad_recording_names_file_row_and_column_and_exits_2(tiny, tmp_path, capsys):
    pd.DataFrame({"shift": [0, 1], "drawpoint": ["DP1", "DPX"], "grade": [1.0, 1.0]}).to_csv(
        tmp_path / "rec.csv", index=False)
    out = tmp_path / "out"
    out.mkdir()
    (out / "compare.json").write_text("{}")
    assert main(["compare", str(tiny), "--recorded", str(tmp_path / "rec.csv"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "rec.csv" in err and "row 2 (line 3)" in err and "drawpoint" in err and "DPX" in err
    assert (out / "compare.json").read_text() == "{}"  # nothing already written is lost


def test_realisations_are_independent_streams_and_realisation_0_is_the_case_seed(tiny):
    ens = run_ensemble(str(tiny), 7, 2)
    a, b = (r.draw for r in ens.results)
    assert ens.results[0].task.seed == 7 == realisation_seed(7, 0)
    assert not a["grade"].equals(b["grade"])


def test_local_processes_and_dask_give_identical_results(tiny):
    distributed = pytest.importorskip("distributed")
    local = LocalExecutor(2)
    try:
        by_local = run_ensemble(str(tiny), 7, 2, local)
    finally:
        local.close()
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        by_dask = run_ensemble(str(tiny), 7, 2, DaskExecutor(client))
    serial = run_ensemble(str(tiny), 7, 2)
    for x, y, z in zip(by_local.results, by_dask.results, serial.results, strict=True):
        pd.testing.assert_frame_equal(x.draw, y.draw)
        pd.testing.assert_frame_equal(x.draw, z.draw)
        pd.testing.assert_frame_equal(x.entries, y.entries)


def test_bad_input_found_in_a_worker_process_reaches_the_caller_whole(tiny):
    """A case error raised while a worker replays (here a rule set no plugin provides) comes
    back as the same CaseError, naming file and key, not as a broken process pool: the error
    crossed the process boundary by pickle, which rebuilt it from its one formatted string."""
    from caveflow.core.errors import CaseError

    local = LocalExecutor(2)
    try:
        with pytest.raises(CaseError) as err:
            run_ensemble(str(tiny), 7, 2, local, overrides=("rules.no_such_rule.enabled=true",))
    finally:
        local.close()
    assert err.value.column == "rules.no_such_rule" and err.value.path.name == "case.toml"
    assert "unknown rule set 'no_such_rule'" in str(err.value)


def test_one_noisy_sample_over_the_threshold_does_not_mark_an_observed_entry():
    from caveflow.core.analysis.compare import observed_entries

    aligned = pd.DataFrame({"drawpoint": "A", "shift": range(8), "pct_column": [10.0 * (s + 1) for s in range(8)],
                            "dilution_measured": [0, 15, 0, 0, 10, 15, 20, 25]})
    first = observed_entries(aligned, 10.0, window=3)
    assert first["shift"].tolist() == [6] and first["ped_observed"].tolist() == [70.0]


def test_an_unreachable_scheduler_is_bad_input_with_a_clear_message(tiny, tmp_path, capsys, monkeypatch):
    pytest.importorskip("distributed")
    import caveflow.core.analysis.executor as executor

    monkeypatch.setattr(executor, "CONNECT_TIMEOUT_S", 1)
    rec = tmp_path / "rec.csv"
    pd.DataFrame({"shift": [0], "drawpoint": ["DP1"], "grade": [1.0]}).to_csv(rec, index=False)
    code = main(["compare", str(tiny), "--recorded", str(rec), "--out", str(tmp_path / "o"),
                 "--scheduler", "tcp://127.0.0.1:9"])
    assert code == 2
    assert "cannot reach a Dask scheduler" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def _children(pid: int) -> list[int]:
    """Processes whose parent is `pid` (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from Linux /proc")
def test_a_killed_ensemble_closes_its_worker_processes(tiny, tmp_path):
    """`kill` (SIGTERM) on `caveflow compare` running on local workers: it stops as on
    Ctrl-C (exit 130, "interrupted", `--out` not written) and its worker processes do not
    outlive it (killed outright they were left behind, orphaned)."""
    from caveflow.core.engine.simulate import simulate
    from caveflow.core.inputs.case import load_case

    rec = recordings_from(simulate(load_case(tiny), seed=99).draw, np.random.default_rng(1))
    rec.to_csv(tmp_path / "recorded.csv", index=False)
    exe = Path(sys.executable).parent / "caveflow"
    # output to a file, not a pipe: orphaned workers would hold a pipe open
    log = (tmp_path / "stderr.txt").open("w")
    proc = subprocess.Popen([str(exe), "compare", str(tiny), "--recorded", str(tmp_path / "recorded.csv"),
                             "--out", str(tmp_path / "out"), "--realisations", "2000", "--workers", "2"],
                            stdout=subprocess.DEVNULL, stderr=log)
    try:
        deadline = time.monotonic() + 120
        workers: list[int] = []
        while len(workers) < 2 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
            workers = _children(proc.pid)
        assert len(workers) >= 2, "the ensemble never started its worker processes"
        time.sleep(1.0)  # the workers are replaying
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
        deadline = time.monotonic() + 10
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        left = [w for w in workers if _alive(w)]
    finally:
        log.close()
        if proc.poll() is None:
            proc.kill()
        for w in _children(proc.pid) + workers:  # whatever the outcome, leave nothing running
            if _alive(w):
                os.kill(w, signal.SIGKILL)
    assert not left, "worker processes outlived the killed run"
    assert proc.returncode == 130 and "interrupted" in (tmp_path / "stderr.txt").read_text()
    # nothing half-written where outputs go (a journal of finished replays, for --resume, at most)
    from caveflow.core.analysis.executor import JOURNAL

    assert not (tmp_path / "out").exists() or {p.name for p in (tmp_path / "out").iterdir()} <= {JOURNAL}


def test_a_worker_reads_a_cases_tables_once_for_all_its_configurations(tiny_case, monkeypatch):
    """`executor._load`: configurations that differ in flow or rule settings share the tables
    read for the first; a replay on shared tables is the replay on freshly read ones; an
    edited table is read again."""
    import caveflow.core.inputs.case as case_mod
    from caveflow.core.analysis import executor
    from caveflow.core.analysis.executor import run_task

    reads = []
    real = case_mod.read_tables
    monkeypatch.setattr(case_mod, "read_tables", lambda *a: reads.append(a) or real(*a))
    executor._TABLES.clear()
    first = run_task(RunTask(str(tiny_case), 3, ("shut_off.max_pct_column=5",)))
    other = run_task(RunTask(str(tiny_case), 3, ("flow.n=1.5",)))
    assert len(reads) == 1
    executor._TABLES.clear()
    fresh = run_task(RunTask(str(tiny_case), 3, ("flow.n=1.5",)))
    assert len(reads) == 2
    pd.testing.assert_frame_equal(other.draw, fresh.draw)
    assert not first.draw.equals(other.draw)  # the override took effect on the shared tables
    sched = pd.read_csv(tiny_case / "schedule.csv")
    sched["tonnes"] = sched["tonnes"] * 2
    sched.to_csv(tiny_case / "schedule.csv", index=False)
    os.utime(tiny_case / "schedule.csv", ns=(time.time_ns(), time.time_ns() + 10**9))
    edited = run_task(RunTask(str(tiny_case), 3, ("flow.n=1.5",)))
    assert len(reads) == 3
    assert edited.draw["tonnes"].sum() > fresh.draw["tonnes"].sum()
