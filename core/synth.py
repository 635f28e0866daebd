"""Synthetic recordings with a concealed mechanism: the proving ground of the diagnosis.

`caveflow synth CASE --mechanism NAME` replays the case with one rule set switched on that the
case itself leaves off (brow wear on a few drawpoints, fines migration, an inclined cave
back, lateral dilution from one side, or `none`), at a seed no ensemble uses, and samples the
result as a mine would (`sample_recordings`): sparse shifts in runs of days, assay noise on
the grade, dilution read by eye and rounded. The recordings go to `recorded.csv`; what was
concealed (mechanism, parameters, the drawpoints it acts on) and the noise-free draw go to a
separate truth folder that the diagnosis never reads.

`random_concealment` draws the mechanism's parameters and location at random within ranges
that leave a visible but not gross trace on a caving layout, so the confusion test varies
them from trial to trial.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .case import load_case
from .locate import nearest

TRUTH_SEED = 987_654_321  # the seed of the concealed run: realisation seeds never reach it
MECHANISMS = ("brow_wear", "fines_migration", "cave_direction", "lateral_dilution")


@dataclass(frozen=True)
class Sampling:
    """How the recordings are taken (see `sample_recordings`)."""

    sampled_fraction: float = 0.35    # of the shifts a drawpoint draws
    block_shifts: int = 15            # the sampler stays on a drawpoint for runs of this many shifts
    min_tonnes: float = 1.0           # shifts drawing less are never sampled
    grade_noise: float = 0.12         # lognormal sigma of assay and sampling error
    dilution_noise_pct: float = 4.0   # normal, points of %, of the eye reading
    dilution_round_pct: float = 5.0   # the reading is rounded to this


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
    rounded, within 0-100."""
    s = sampling
    draw = draw[draw["tonnes"] >= s.min_tonnes].copy()
    block = (draw["shift"] // s.block_shifts).to_numpy()
    keys = pd.factorize(pd.Series(list(zip(draw["drawpoint"], block, strict=True))))[0]
    on = rng.random(keys.max() + 1) < min(1.0, s.sampled_fraction / 0.75)
    rec = draw[on[keys] & (rng.random(len(draw)) < 0.75)]
    grade = rec["grade"].to_numpy() * rng.lognormal(0.0, s.grade_noise, len(rec))
    dil = rec["dilution_pct"].to_numpy() + rng.normal(0.0, s.dilution_noise_pct, len(rec))
    dil = np.clip(np.round(dil / s.dilution_round_pct) * s.dilution_round_pct, 0, 100) + 0.0  # no -0.0
    return pd.DataFrame({"shift": rec["shift"].to_numpy(), "drawpoint": rec["drawpoint"].to_numpy(),
                         "grade": np.round(grade, 3), "dilution_pct": dil,
                         "tonnes": rec["tonnes"].round(1).to_numpy()})


def _neighbourhood(dps: pd.DataFrame, rng: np.random.Generator, size: int) -> list[str]:
    """`size` drawpoints next to each other: a random one and its nearest."""
    return nearest(dps, int(rng.integers(len(dps))), size)


def random_concealment(case_path: str | Path, mechanism: str, rng: np.random.Generator,
                       fixed: dict[str, Any] | None = None) -> Concealment:
    """A concealment of `mechanism` with random parameters and location (module docstring);
    settings in `fixed` replace the random ones (the drawpoints it acts on follow them)."""
    case = load_case(case_path, ['tables.recorded=""'])
    dps = case.drawpoints
    if mechanism == "none":
        settings: dict[str, Any] = {}
    elif mechanism == "brow_wear":
        chosen = _neighbourhood(dps, rng, int(rng.integers(3, 6)))
        settings = {"rate_m_per_kt": round(float(rng.uniform(1.5, 4.0)), 2),
                    "max_width_m": round(float(rng.uniform(6.0, 9.0)), 1), "scope": chosen}
    elif mechanism == "fines_migration":
        settings = {"percolation": round(float(rng.uniform(0.5, 0.9)), 2),
                    "fade_height_m": round(float(rng.uniform(60.0, 200.0)), 0)}
    elif mechanism == "cave_direction":
        az = float(rng.choice([0.0, 90.0, 180.0, 270.0]) + rng.uniform(-20, 20)) % 360
        settings = {"azimuth_deg": round(az, 1), "anisotropy": round(float(rng.uniform(0.7, 1.0)), 2),
                    "back_height_m": round(float(rng.uniform(4.0, 8.0)), 1),
                    "rate_m_per_shift": round(float(rng.uniform(0.05, 0.15)), 3)}
    elif mechanism == "lateral_dilution":
        settings = {"side": str(rng.choice(["west", "east", "south", "north"])),
                    "reach_m": round(float(rng.uniform(3.0, 6.0)), 1)}
    else:
        raise ValueError(f"unknown mechanism {mechanism!r}: one of {', '.join(MECHANISMS + ('none',))}")
    settings.update(fixed or {})
    return Concealment(mechanism, settings, _acts_on(dps, mechanism, settings))


def _acts_on(dps: pd.DataFrame, mechanism: str, settings: dict[str, Any]) -> list[str]:
    """The drawpoints a concealment acts on directly: brow wear's scope, the row along lateral
    dilution's side, every drawpoint for the others (none for `none`)."""
    ids = [str(i) for i in dps["id"]]
    if mechanism == "none":
        return []
    scope = settings.get("scope", "all")
    if isinstance(scope, list):
        return list(scope)
    if mechanism == "lateral_dilution":
        x, y = dps["x"].to_numpy(float), dps["y"].to_numpy(float)
        coord = {"west": x, "east": -x, "south": y, "north": -y}[settings.get("side", "west")]
        return [ids[i] for i in np.flatnonzero(coord <= coord.min() + 1e-6)]
    return ids


def synthesize(case_path: str | Path, concealment: Concealment, out: Path, truth: Path, *,
               noise_seed: int = 0, sampling: Sampling = Sampling(), overrides: tuple[str, ...] = ()) -> pd.DataFrame:
    """Replay `case_path` with the concealment switched on (seed TRUTH_SEED) and any other
    `overrides` of the truth (e.g. a flow exponent other than the case's), write the
    sampled recordings to `out` (CSV) and the truth (concealment, sampling, noise-free draw)
    to the folder `truth`; return the recordings."""
    from .engine import simulate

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
