"""The plugin system: a contract test over every registered rule set, inline registration of
a custom rule that changes a run, broken third-party plugins skipped, hooks documented."""

from __future__ import annotations

import importlib.util
import inspect
import sys
from importlib.metadata import EntryPoint

import numpy as np
import pytest

from caveflow.core.engine.kernel_builder import composed_source, load_kernel
from caveflow.core.engine.simulate import simulate
from caveflow.core.inputs.case import load_case
from caveflow.core.model.grid import FIELDS
from caveflow.core.plugin import hookspecs
from caveflow.core.plugin import registry as registry_mod
from caveflow.core.plugin.hookspecs import hookimpl
from caveflow.core.plugin.registry import PluginWarning, load_registry
from caveflow.core.plugin.rules import DiagnosisHints, RuleSet, check_rule_set, resolve_gate
from conftest import REPO, run_cli, write_case

REGISTRY = load_registry()


@pytest.mark.parametrize("name", sorted(REGISTRY.rule_sets))
def test_every_registered_rule_set_honours_the_contract(name):
    cls = REGISTRY.rule_sets[name]
    assert check_rule_set(cls).problems == []
    rule = cls()  # defaults are valid
    for p in cls.parameters:
        assert p.lower <= rule[p.name] <= p.upper
        with pytest.raises(ValueError):
            cls({p.name: p.upper + 1 + abs(p.upper)})
    assert set(cls.reads) | set(cls.writes) <= set(FIELDS)
    if cls.kernel_gate:
        gate = resolve_gate(cls.kernel_gate)
        state = np.zeros((3, 3, 3), np.int8)
        state[1, 1, 0] = 1
        out = gate(state, np.zeros((3, 3, 3), np.int32), 1, 1, 0, rule.kernel_params())
        assert isinstance(out, bool | np.bool_)


@pytest.mark.parametrize("name", sorted(REGISTRY.rule_sets))
def test_every_rule_set_with_its_defaults_runs_and_keeps_every_rock(name, tmp_path):
    """The contract in motion: switched on with its defaults on a tiny case, a rule set lets
    the run finish, and every in-situ rock is still exactly once in the grid or the drawn log."""
    folder = write_case(tmp_path / name, shifts=40, rules=f"[rules.{name}]\nenabled = true\n")
    r = simulate(load_case(folder))
    g = r.context.grid
    rocks = np.concatenate([g.origin[g.origin >= 0], r.extraction["origin"].to_numpy()])
    assert len(rocks) == len(np.unique(rocks)) == g.geometry.n_cells
    assert (g.origin[g.state == 0] >= 0).all() and (g.origin[g.state > 0] == -1).all()
    assert r.draw["tonnes"].sum() > 0


def test_builtins_are_registered_like_third_party_plugins():
    assert {"arching", "surface_flow", "brow_wear", "cave_direction", "fines_migration",
            "lateral_dilution"} <= set(REGISTRY.rule_sets)
    names = {REGISTRY.manager.get_name(p) for p in REGISTRY.manager.get_plugins()}
    assert "caveflow.plugins.arching" in names


# --- a custom in-kernel rule (the example plugin's module), registered inline as pluggy
# registers an entry point's module, plus a between-shift rule --------------------------

def _import_example_plugin():
    """The example plugin's module, imported from its file under its own name (its kernel
    gate is resolved by that name) without putting its folder on `sys.path`: on the path, a
    build's `caveflow_cave_back.egg-info` there would be found as an installed entry point
    by every registry this process loads afterwards (the diagnosis would then propose a
    candidate its worker processes cannot load)."""
    spec = importlib.util.spec_from_file_location(
        "caveflow_cave_back", REPO / "examples" / "cave_back_plugin" / "caveflow_cave_back.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


caveflow_cave_back = _import_example_plugin()


class CountShifts(RuleSet):
    """Test rule acting between shifts."""

    name = "count_shifts"
    summary = "counts before/after-shift calls"
    source = "test fixture"

    def setup(self, run):
        self.calls = []

    def before_shift(self, run, shift):
        self.calls.append(("before", shift))

    def after_shift(self, run, shift):
        self.calls.append(("after", shift))


class CountShiftsPlugin:
    @hookimpl
    def caveflow_rule_sets(self):
        return [CountShifts]


@pytest.mark.early
def test_inline_custom_rule_changes_a_run_inside_the_kernel(tmp_path):
    # the run with the rule first: it compiles a kernel of its own, which on a cold cache
    # overlaps another worker's compile of the default kernel (tests/conftest.py)
    folder = write_case(tmp_path / "c", shifts=30)
    reg = load_registry(entry_point_plugins=False)
    reg.register(caveflow_cave_back, name="cave-back")
    reg.register(CountShiftsPlugin(), name="count-shifts")
    try:
        text = (folder / "case.toml").read_text()
        (folder / "case.toml").write_text(text + "\n[rules.cave_back]\nenabled = true\nlevel = 6\n"
                                          "[rules.count_shifts]\nenabled = true\n")
        r = simulate(load_case(folder), registry=reg)
    finally:
        reg.unregister("cave-back")
    base = simulate(load_case(write_case(tmp_path / "base", shifts=30)),
                    registry=load_registry(entry_point_plugins=False))
    nz = r.context.grid.geometry.shape[2]
    # no rock above level 6 has moved, so no void got higher
    assert (r.context.grid.state[:, :, 7:] == 0).all()
    assert not np.array_equal(base.extraction["origin"], r.extraction["origin"])
    assert (r.extraction["origin"].to_numpy() % nz).max() <= 6  # drawn rock came from below it
    counts = r.context.rule("count_shifts").calls
    assert counts[:2] == [("before", 0), ("after", 0)] and len(counts) == 60
    assert "cave_back" not in reg.rule_sets  # unregistered again


def test_composed_kernel_source_calls_every_gate():
    src = composed_source(["a.b:gate_one", "c:gate_two"])
    assert "from a.b import gate_one as _imported_gate_0" in src and "inline=" in src and "_gate_1(state, origin, i, j, k, rule_params[1])" in src
    assert "HAS_GATE_RULES = True" in src
    assert load_kernel([]) is load_kernel([])  # one module per combination, reused


def test_broken_third_party_plugins_are_reported_and_skipped(monkeypatch, tmp_path):
    class BadDeclaration(RuleSet):
        """no name, no source"""

    class RaisingPlugin:
        @hookimpl
        def caveflow_rule_sets(self):
            raise RuntimeError("boom")

    class DeclaresBadRule:
        @hookimpl
        def caveflow_rule_sets(self):
            return [BadDeclaration, caveflow_cave_back.CaveBack]

    fake = [EntryPoint("not_importable", "no_such_module_xyz", "caveflow"),
            EntryPoint("raises", "x:y", "caveflow"), EntryPoint("bad_rule", "x:z", "caveflow")]
    loaded = {"x:y": RaisingPlugin(), "x:z": DeclaresBadRule()}
    monkeypatch.setattr(EntryPoint, "load", lambda self: loaded[self.value] if self.value in loaded
                        else __import__(self.value))
    monkeypatch.setattr(registry_mod, "entry_points", lambda group: fake)
    with pytest.warns(PluginWarning):
        reg = load_registry()
    text = "\n".join(reg.problems)
    assert "not_importable" in text and "failed to load" in text
    assert "raises" in text and "boom" in text
    assert "does not state the source" in text
    assert "cave_back" in reg.rule_sets and "arching" in reg.rule_sets  # the sound ones still load
    r = simulate(load_case(write_case(tmp_path / "c", shifts=5)), registry=reg)
    assert r.draw["tonnes"].sum() > 0  # the run goes on


def _hinted(name, **hints):
    return type(name, (caveflow_cave_back.CaveBack,), {"diagnosis": DiagnosisHints(**hints), "__doc__": "x"})


@pytest.mark.parametrize("step, ok", [(0.15, True), (1, True), (0.0, False), (1.5, False), ("0.2", False),
                                      (True, False)])
def test_a_diagnosis_step_outside_0_1_breaks_the_contract(step, ok):
    """The hinted `step` is a share of each parameter's range: the fit's first step."""
    problems = check_rule_set(_hinted("Stepped", step=step)).problems
    assert (problems == []) is ok, problems
    assert ok or "diagnosis step" in problems[0]


@pytest.mark.parametrize("effort, ok", [(1, True), (3, True), (0, False), (1.5, False), (True, False)])
def test_a_diagnosis_effort_is_a_whole_multiple(effort, ok):
    """The hinted `effort` multiplies the fit's evaluations: a whole number, 1 or more."""
    problems = check_rule_set(_hinted("Effortful", effort=effort)).problems
    assert (problems == []) is ok, problems
    assert ok or "diagnosis effort" in problems[0]


@pytest.mark.parametrize("names, ranges, problem", [(("level",), None, None), (("depth",), None, "does not fit"),
                                                    (("level",), {"level": (0.0, 90.0)}, "must be positive")])
def test_a_log_scale_names_a_positive_fitted_parameter(names, ranges, problem):
    """The hinted `log_scale` names parameters the diagnosis fits, on ranges above 0."""
    problems = check_rule_set(_hinted("Logged", log_scale=names, parameters=ranges)).problems
    assert (problems == []) is (problem is None), problems
    assert problem is None or problem in problems[0]


def test_hints_name_only_what_the_rule_declares():
    """Hinted parameters and options must be the rule's own."""
    problems = check_rule_set(_hinted("Odd", parameters={"depth": (1, 2)}, options={"side": ("west",)})).problems
    assert any("'depth'" in p for p in problems) and any("'side'" in p for p in problems)


def test_loose_diagnosis_attributes_of_earlier_versions_are_named():
    """A rule set still declaring `diagnosis_step` and the like is told what to declare."""
    cls = type("Old", (caveflow_cave_back.CaveBack,), {"diagnosis_step": 0.2, "__doc__": "x"})
    problems = check_rule_set(cls).problems
    assert problems and "DiagnosisHints" in problems[0] and "diagnosis_step" in problems[0]


def test_a_log_scaled_fit_parameter_spreads_its_probes_by_ratios():
    """Brow wear's rate is searched on its logarithm (its effect goes as 1/rate): the start
    is the range's geometric middle, unit steps are equal ratios, and the map round-trips;
    its cap stays linear."""
    from caveflow.core.diagnosis.diagnose import fit_parameters
    from caveflow.plugins.brow_wear import BrowWear

    rate, cap = fit_parameters(BrowWear)
    assert rate.log and not cap.log
    assert rate.value == pytest.approx((0.2 * 8.0) ** 0.5) and cap.value == pytest.approx(7.5)
    assert rate.from_unit(0.0) == 0.2 and rate.from_unit(1.0) == 8.0
    assert rate.from_unit(0.5) / rate.from_unit(0.25) == pytest.approx(rate.from_unit(0.25) / rate.from_unit(0.0),
                                                                       rel=1e-3)
    for v in (0.3, 1.7, 5.2):
        assert rate.from_unit(rate.to_unit(v)) == pytest.approx(v, abs=1e-4)
    assert cap.from_unit(0.5) == pytest.approx(7.5)


def test_plugins_command_lists_rules_with_parameters():
    res = run_cli("plugins")
    assert res.returncode == 0
    assert "arching" in res.stdout and "threshold = 4 voids in [1, 18], fittable" in res.stdout
    assert "surface_flow" in res.stdout and "repose_angle" in res.stdout


def test_every_hook_is_documented_and_tested():
    specs = [n for n, f in inspect.getmembers(hookspecs, inspect.isfunction) if n.startswith("caveflow_")]
    assert specs, "no hooks found"
    here = open(__file__).read() + open(__file__.replace("test_plugins", "test_surface_flow")).read()
    for name in specs:
        assert (getattr(hookspecs, name).__doc__ or "").strip(), f"{name} has no docstring"
        assert name in here, f"{name} is not exercised by a test"


class Observer:
    def __init__(self):
        self.seen = []

    @hookimpl
    def caveflow_run_started(self, run):
        self.seen.append("started")

    @hookimpl
    def caveflow_shift_finished(self, run, tally):
        self.seen.append(tally.shift)

    @hookimpl
    def caveflow_run_finished(self, run, result):
        self.seen.append(("finished", len(result.draw)))


def test_observer_hooks_are_called_in_order(tiny_case):
    reg = load_registry(entry_point_plugins=False)
    obs = Observer()
    reg.register(obs, name="observer")
    r = simulate(load_case(tiny_case), registry=reg)
    assert obs.seen[0] == "started" and obs.seen[1:4] == [0, 1, 2]
    assert obs.seen[-1] == ("finished", len(r.draw))


def test_a_rule_failing_mid_run_stops_it_naming_the_rule(tmp_path):
    class Fails(RuleSet):
        """fails"""
        name = "fails"
        summary = "raises after the first shift"
        source = "test"
        enabled_by_default = True

        def after_shift(self, run, shift):
            raise ZeroDivisionError("bad maths")

    class P:
        @hookimpl
        def caveflow_rule_sets(self):
            return [Fails]

    from caveflow.core.errors import PluginError
    reg = load_registry(entry_point_plugins=False)
    reg.register(P(), name="p")
    with pytest.raises(PluginError, match="rule set 'fails' failed in after_shift"):
        simulate(load_case(write_case(tmp_path / "c", shifts=3)), registry=reg)
