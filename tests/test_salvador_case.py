"""The shipped `salvador_55` case: its tables and recordings are what its script makes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from caveflow.core.inputs.case import load_case

SHIPPED = Path(__file__).resolve().parents[1] / "schedules" / "salvador_55"


@pytest.mark.long(17)
def test_committed_tables_and_recordings_are_what_the_script_makes(tmp_path):
    """The recordings come from a run of the case: if the walk's random streams change, this
    fails, and `make_case.py` must be run again (the README says so)."""
    subprocess.run([sys.executable, str(SHIPPED / "make_case.py"), "--out", str(tmp_path)], check=True,
                   capture_output=True)
    for name in ("block_model.parquet", "schedule.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / name), pd.read_parquet(SHIPPED / name))
    for name in ("drawpoints.csv", "recorded.csv"):
        pd.testing.assert_frame_equal(pd.read_csv(tmp_path / name), pd.read_csv(SHIPPED / name))


def test_the_case_has_what_the_issue_asks_of_it():
    case = load_case(SHIPPED)
    assert len(case.drawpoints) == 55
    assert set(case.config["dilution_materials"]) == {"limonite", "waste"}
    assert {"limonite", "waste", "ore"} <= set(case.block_model.materials)
    rec, sched = case.recorded, case.schedule
    drawn = sched[sched["tonnes"] > 0]
    # sparse: about a third of the drawn shifts sampled, every drawpoint sampled some time
    assert 0.2 < len(rec) / len(drawn) < 0.45
    assert rec["drawpoint"].nunique() == 55
    # uneven draw: the drawpoints' total tonnes differ
    totals = sched.groupby("drawpoint")["tonnes"].sum()
    assert totals.max() / totals.min() > 1.2
