"""fines_entry: a share of each shift's draw reports as fine dilution at the drawpoint (the
`report_draw` hook), rising with % of column drawn; a form of fines migration."""

from __future__ import annotations

import numpy as np
import pytest

from caveflow.core.diagnosis.diagnose import Candidate
from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from caveflow.core.plugin.registry import load_registry
from caveflow.core.plugin.rules import RuleSet, check_rule_set
from conftest import write_case


def _run(tmp_path, name, rules, seed=5):
    folder = write_case(tmp_path / name, nx=12, ny=8, nz=24, contact_k=12, drawpoints=((6.0, 4.0),),
                        width=2.0, shifts=150, tonnes=2.0, rules=rules)
    return simulate(load_case(folder), seed=seed)


def test_the_share_mixes_what_a_shift_reports_and_leaves_the_grid_alone(tmp_path):
    off = _run(tmp_path, "off", "")
    on = _run(tmp_path, "on", "[rules.fines_entry]\nenabled = true\nshare_max = 0.5\nonset_pct = 10\n"
              "ramp_pct = 15\n")
    a, b = off.draw, on.draw
    # the grid is drawn alike (the rule takes no random numbers and moves no rock): tonnes,
    # cumulative tonnes and % of column are the same shift for shift
    for col in ("tonnes", "cum_tonnes", "pct_column"):
        np.testing.assert_array_equal(a[col].to_numpy(), b[col].to_numpy())
    rule = on.context.rule("fines_entry")
    x = 0.5 * np.clip((a["pct_column"].to_numpy() - 10.0) / 15.0, 0.0, 1.0)
    drew = a["tonnes"].to_numpy() > 0
    # reported: dilution d + x (100 - d), grade (1 - x) g + x g_fines
    np.testing.assert_allclose(b["dilution_pct"].to_numpy()[drew],
                               (a["dilution_pct"] + x * (100 - a["dilution_pct"])).to_numpy()[drew], atol=1e-9)
    np.testing.assert_allclose(b["grade"].to_numpy()[drew],
                               ((1 - x) * a["grade"] + x * rule.fines_grade).to_numpy()[drew], atol=1e-9)
    # below the onset nothing changes; past onset + ramp half of every tonne is fines
    early = drew & (a["pct_column"].to_numpy() < 10)
    late = drew & (a["pct_column"].to_numpy() >= 25)
    assert early.any() and late.any()
    np.testing.assert_array_equal(a["grade"].to_numpy()[early], b["grade"].to_numpy()[early])
    assert (b["dilution_pct"].to_numpy()[late] >= 50 - 1e-9).all()


def test_it_is_a_form_of_fines_migration_and_the_diagnosis_names_the_mechanism():
    rules = load_registry().rule_sets
    entry, migration = rules["fines_entry"], rules["fines_migration"]
    assert check_rule_set(entry).problems == []
    assert entry.mechanism_name() == "fines_migration" and migration.mechanism_name() == "fines_migration"
    c = Candidate("fines_entry", {}, {}, (), 0.0, 3, mechanism=entry.mechanism_name())
    assert c.row()["mechanism"] == "fines_migration" and c.row()["rule"] == "fines_entry"
    assert c.label() == "fines migration (as fines entry)"
    own = Candidate("brow_wear", {}, {}, (), 0.0, 2)
    assert own.mechanism == "brow_wear" and own.label() == "brow wear"


@pytest.mark.parametrize("bad", ["not a name", 3])
def test_a_mechanism_that_is_not_a_name_is_refused(bad):
    class Bad(RuleSet):
        """A rule set with a bad mechanism."""
        name, summary, source, mechanism = "bad_form", "x", "y", bad

    assert any("mechanism" in p for p in check_rule_set(Bad).problems)


def test_caveflow_plugins_says_whose_form_it_is(capsys):
    from caveflow.core.cli import main as caveflow

    assert caveflow(["plugins"]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("fines_entry "))
    assert "a diagnose candidate, a form of fines_migration" in line


def test_the_report_names_the_form_beside_the_mechanism():
    from caveflow.core.reporting.diagnose_report import _verdict

    assert _verdict({"verdict": "fines_migration", "verdict_rule": "fines_entry"}) == "fines_migration (as fines_entry)"
    assert _verdict({"verdict": "fines_migration", "verdict_rule": "fines_migration"}) == "fines_migration"
    assert _verdict({"verdict": "unexplained", "verdict_rule": None}) == "unexplained"
