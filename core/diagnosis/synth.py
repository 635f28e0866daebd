"""Synthetic recordings with a concealed mechanism: the proving ground of the diagnosis.

`caveflow synth CASE --mechanism NAME` replays the case with one rule set switched on that the
case itself leaves off (any registered rule set that says how to conceal itself, or `none`),
at a seed no ensemble uses, and samples the
result as a mine would (`sample_recordings`): sparse shifts in runs of days, assay noise on
the grade, dilution read by eye and rounded. The recordings go to `recorded.csv`; what was
concealed (mechanism, parameters, the drawpoints it acts on) and the noise-free draw go to a
separate truth folder that the diagnosis never reads.

`random_concealment` asks the rule set for parameters and a location drawn at random
(`RuleSet.conceal_at_random`: ranges that leave a visible but not gross trace), so the
blind trials vary them from trial to trial and treat a third-party rule as a built-in.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..inputs.case import load_case

TRUTH_SEED = 987_654_321  # the seed of the concealed run: realisation seeds never reach it


@dataclass(frozen=True)
class Sampling:
    """How the recordings are taken (see `sample_recordings`)."""

    sampled_fraction: float = 0.35    # of the shifts a drawpoint draws
    block_shifts: int = 15            # the sampler stays on a drawpoint for runs of this many shifts
    min_tonnes: float = 1.0           # shifts drawing less are never sampled
    grade_noise: float = 0.12         # lognormal sigma of assay and sampling error
    dilution_noise_pct: float = 4.0   # normal, points of %, of the eye reading
    dilution_round_pct: float = 5.0   # the reading is rounded to this
    # a mine's production record: the tonnes of every scheduled shift (0 where nothing came),
    # grade and dilution only on the sampled ones (empty cells elsewhere)
    tonnes_every_shift: bool = False


@dataclass
class Concealment:
    """What `synth` hid: a rule set and its settings, or mechanism `none`."""

    mechanism: str
    settings: dict[str, Any] = field(default_factory=dict)   # case.toml keys under rules.NAME
    drawpoints: list[str] = field(default_factory=list)      # where it acts (all when it acts everywhere)

    def overrides(self) -> list[str]:
        """`--set` style overrides that switch it on."""
        if self.mechanism == "none":
            return []
        out = [f"rules.{self.mechanism}.enabled=true"]
        for k, v in self.settings.items():
            out.append(f"rules.{self.mechanism}.{k}={json.dumps(v)}")
        return out


def sample_recordings(draw: pd.DataFrame, rng: np.random.Generator, sampling: Sampling = Sampling()) -> pd.DataFrame:
    """Sparse, noisy recordings of a run's per-shift draw table (`shift`, `drawpoint`,
    `tonnes`, `grade`, `dilution_pct`): each drawpoint's shifts are cut in blocks of
    `block_shifts`, a block is visited with probability sampled_fraction / 0.75 and within
    it 3 shifts in 4 are sampled; grade times lognormal noise; dilution plus normal noise,
    rounded, within 0-100. With `tonnes_every_shift`, every scheduled row is kept with its
    tonnes (t, to 0.1) and grade and dilution missing where it was not sampled; the random
    draws are the same either way."""
    s = sampling
    everything = draw
    draw = draw[draw["tonnes"] >= s.min_tonnes].copy()
    block = (draw["shift"] // s.block_shifts).to_numpy()
    keys = pd.factorize(pd.Series(list(zip(draw["drawpoint"], block, strict=True))))[0]
    on = rng.random(keys.max() + 1) < min(1.0, s.sampled_fraction / 0.75)
    rec = draw[on[keys] & (rng.random(len(draw)) < 0.75)]
    grade = rec["grade"].to_numpy() * rng.lognormal(0.0, s.grade_noise, len(rec))
    dil = rec["dilution_pct"].to_numpy() + rng.normal(0.0, s.dilution_noise_pct, len(rec))
    dil = np.clip(np.round(dil / s.dilution_round_pct) * s.dilution_round_pct, 0, 100) + 0.0  # no -0.0
    out = pd.DataFrame({"shift": rec["shift"].to_numpy(), "drawpoint": rec["drawpoint"].to_numpy(),
                        "grade": np.round(grade, 3), "dilution_pct": dil,
                        "tonnes": rec["tonnes"].round(1).to_numpy()})
    if not s.tonnes_every_shift:
        return out
    full = pd.DataFrame({"shift": everything["shift"].to_numpy(), "drawpoint": everything["drawpoint"].to_numpy(),
                         "grade": np.nan, "dilution_pct": np.nan, "tonnes": everything["tonnes"].round(1).to_numpy()})
    full = full.set_index(["shift", "drawpoint"])
    full.loc[list(zip(out["shift"], out["drawpoint"], strict=True)), ["grade", "dilution_pct"]] = (
        out[["grade", "dilution_pct"]].to_numpy())
    return full.reset_index()[["shift", "drawpoint", "grade", "dilution_pct", "tonnes"]]


def concealable(registry=None) -> list[str]:
    """The rule sets `synth` can conceal: every registered one that says how
    (`RuleSet.conceal_at_random`), built-in or third-party, in registration order."""
    from ..plugin.registry import load_registry
    from ..plugin.rules import RuleSet

    registry = registry or load_registry()
    default = RuleSet.conceal_at_random.__func__
    return [name for name, cls in registry.rule_sets.items() if cls.conceal_at_random.__func__ is not default]


def random_concealment(case_path: str | Path, mechanism: str, rng: np.random.Generator,
                       fixed: dict[str, Any] | None = None, registry=None) -> Concealment:
    """A concealment of `mechanism` (a registered rule set that says how to conceal itself,
    or `none`) with random parameters and location, drawn by the rule set's
    `conceal_at_random`; settings in `fixed` replace the random ones (the drawpoints it acts
    on follow them)."""
    from ..plugin.registry import load_registry

    case = load_case(case_path, ['tables.recorded=""'])
    if mechanism == "none":
        return Concealment("none", dict(fixed or {}), [])
    registry = registry or load_registry()
    cls = registry.rule_sets.get(mechanism)
    settings = cls.conceal_at_random(case, rng) if cls is not None else None
    if settings is None:
        offered = concealable(registry)
        raise ValueError(f"cannot conceal {mechanism!r}: one of {', '.join(offered + ['none'])}")
    settings = dict(settings)
    settings.update(fixed or {})
    return Concealment(mechanism, settings, cls.acts_on(case, settings))


def synthesize(case_path: str | Path, concealment: Concealment, out: Path, truth: Path, *,
               noise_seed: int = 0, sampling: Sampling = Sampling(), overrides: tuple[str, ...] = ()) -> pd.DataFrame:
    """Replay `case_path` with the concealment switched on (seed TRUTH_SEED) and any other
    `overrides` of the truth (e.g. a flow exponent other than the case's), write the
    sampled recordings to `out` (CSV) and the truth (concealment, sampling, noise-free draw)
    to the folder `truth`; return the recordings."""
    from ..engine.simulate import simulate

    case = load_case(case_path, ['tables.recorded=""', *overrides] + concealment.overrides())
    result = simulate(case, seed=TRUTH_SEED, progress=False)
    draw = result.draw[["shift", "drawpoint", "tonnes", "grade", "dilution_pct", "pct_column"]]
    rec = sample_recordings(draw, np.random.default_rng(noise_seed), sampling)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    rec.to_csv(tmp, index=False)
    tmp.replace(out)
    truth.mkdir(parents=True, exist_ok=True)
    draw.to_parquet(truth / "noise_free_draw.parquet", index=False)
    (truth / "truth.json").write_text(json.dumps({
        "concealed": asdict(concealment), "overrides": list(overrides), "seed": TRUTH_SEED, "noise_seed": noise_seed,
        "sampling": asdict(sampling), "recordings": str(out), "rows": int(len(rec))}, indent=2))
    return rec


def read_truth(truth: Path) -> Concealment:
    """The concealment written by `synthesize` (for tests and benchmarks; never the diagnosis)."""
    c = json.loads((truth / "truth.json").read_text())["concealed"]
    return Concealment(c["mechanism"], c["settings"], c["drawpoints"])
