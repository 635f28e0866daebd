"""The shipped teniente_30x15 case against FlowSim's qualitative results.

* PED of interior drawpoints under even draw lies in the range the seed reports for mine
  data (Castro et al. 2009, Table II: mean 72.6 %, std 27.9 %; roughly 50-100 %).
* A drawpoint drawn 1.6 times faster than its neighbours dilutes first in time; in % of its
  own column it dilutes later, because its zone draws ore from its slower neighbours' areas,
  and its nearest neighbours see dilution earlier in % of column than under even draw: the
  uneven-draw effect of Susaeta (2004) and Laubscher's draw-control rules, found here
  without being put in.
"""

from __future__ import annotations

import shutil
import subprocess
import sys

import pandas as pd
import pytest

from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from conftest import SHIPPED

INTERIOR = ["2910F", "2912H", "3110F", "3112H"]
FAST = "2912H"
NEAREST = ["2910F", "2912F"]  # its two neighbours along the drift, 15 m away


def entries(tmp_path, name, fast_factor=1.0):
    case = tmp_path / name
    shutil.copytree(SHIPPED, case)
    ids = pd.read_csv(case / "drawpoints.csv")["id"]
    rows = [(s, d, 60.0 * (fast_factor if d == FAST else 1.0)) for s in range(2400) for d in ids]
    pd.DataFrame(rows, columns=["shift", "drawpoint", "tonnes"]).to_csv(case / "schedule.csv", index=False)
    toml = (case / "case.toml").read_text().replace('"schedule.parquet"', '"schedule.csv"')
    (case / "case.toml").write_text(toml)
    r = simulate(load_case(case), seed=1)
    return r.events[r.events["kind"] == "dilution_entry"].set_index("drawpoint")


@pytest.fixture(scope="module")
def even_and_uneven(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("teniente")
    return entries(tmp, "even"), entries(tmp, "uneven", fast_factor=1.6)


def test_interior_ped_under_even_draw_is_in_the_seeds_range(even_and_uneven):
    even, _ = even_and_uneven
    ped = even.loc[INTERIOR, "value"]
    print("interior PED under even draw:", ped.round(1).to_dict())
    assert ped.between(50, 100).all()
    assert len(even) == 16  # every drawpoint dilutes


def test_faster_drawpoint_dilutes_first_and_pulls_dilution_into_its_neighbour(even_and_uneven):
    even, uneven = even_and_uneven
    print("fast:", uneven.loc[FAST, ["shift", "value"]].to_dict(), "even:", even.loc[FAST, ["shift", "value"]].to_dict())
    change = (uneven["value"] - even["value"]).drop(FAST)
    print("PED change under uneven draw (% of column):", change.round(1).to_dict())
    assert uneven.loc[FAST, "shift"] < uneven.drop(FAST)["shift"].min()
    assert uneven.loc[FAST, "shift"] < 0.9 * even.loc[FAST, "shift"]
    assert change[NEAREST].mean() < -3
    # the pull is local: the two along-drift neighbours change more than the others on average
    # (one realisation: which single drawpoint changes most is Monte Carlo noise)
    assert change[NEAREST].mean() < change.drop(NEAREST).mean() - 3


def test_committed_tables_are_what_the_script_makes(tmp_path):
    subprocess.run([sys.executable, str(SHIPPED / "make_case.py"), "--out", str(tmp_path)], check=True,
                   capture_output=True)
    for name in ("block_model.parquet", "schedule.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / name), pd.read_parquet(SHIPPED / name))
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "drawpoints.csv"), pd.read_csv(SHIPPED / "drawpoints.csv"))
