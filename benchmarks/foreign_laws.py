"""Foreign-form trials: recordings whose concealed effect has a form no fitted plugin has.

`proving.run_trial` conceals a mechanism with the very plugin the diagnosis then fits. Here
each mechanism is concealed in one of two other laws (`LAWS`, designed and fixed in
`docs/foreign-forms.md` before any was run against the diagnosis):

| law | mechanism | how it acts |
|---|---|---|
| `fines_front` | fines migration | the dilution's fines arrive ahead of the bulk: their share of the draw rises as a logistic of the % of column drawn from `p0_pct` (FlowSim: fines 11 % faster than the bulk; Laubscher 1994, dilution entry) |
| `fines_residence` | fines migration | fines percolate with time, not tonnes: their share grows as f_max (1 - exp(-t / tau)) with the shifts t since the drawpoint first drew, so slowly drawn drawpoints dilute first (Pierce 2010, REBOP) |
| `cave_rising` | cave direction | an inclined back rising at a set rate whatever is drawn (`foreign_truths.CaveRising`) |
| `cave_slabs` | cave direction | a back failing in slabs where the air gap under it is wide, the failing front crossing the footprint (`foreign_truths.CaveSlabs`) |
| `lateral_beyond` | lateral dilution | broken waste of an old sector *outside* the block model the user gives: the truth's grid is the user's extended on one side (Castro & Paredes 2014) |
| `lateral_corner` | lateral dilution | broken waste along two adjacent sides, its reach decaying exponentially away from their corner |
| `brow_steps` | brow wear | the opening widens in steps at thresholds of tonnes drawn (`foreign_truths.BrowSteps`) |
| `brow_drift` | brow wear | the opening lengthens along the drift only (`foreign_truths.BrowDrift`) |

The two fines laws act on what is drawn, as a mixing model does (PCBC's pre-vertical and
template mixing: Diering 2000): a share x of a shift's tonnes is the dilution material's
fines, so its dilution becomes d + x (100 - d) % and its grade (1 - x) g + x g_dilution.

As at a mine, the schedule the diagnosis replays is what the truth drew (the history), and
the recordings carry no tonnes: dilution is read on every sampled shift, grade assayed on
about half of them (the rest empty). With `base_off`, the truth's flow exponent, arching
threshold and repose angle differ from the case's as well (issue 32, item 4: a mine never
knows them).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from caveflow.core.analysis.compare import measured_scales
from caveflow.core.analysis.ensemble import Ensemble, run_ensembles
from caveflow.core.analysis.executor import Executor
from caveflow.core.analysis.residuals import Deviance, bin_residuals
from caveflow.core.diagnosis.diagnose import FIT_TOP, RESELECT, _bic, diagnose
from caveflow.core.diagnosis.proving import (
    EVAL_REALISATIONS,
    EVAL_SEED_OFFSET,
    FIT_FRACTION,
    HOLDOUT_MIN,
    Trial,
    _gap,
    candidate_rows,
    held_out_errors,
)
from caveflow.core.diagnosis.synth import TRUTH_SEED, Sampling, sample_recordings
from caveflow.core.inputs.case import load_case
from caveflow.core.inputs.layouts import caving_case
from caveflow.core.plugin.scope import nearest_drawpoints as nearest

LAWS = {"fines_front": "fines_migration", "fines_residence": "fines_migration",
        "cave_rising": "cave_direction", "cave_slabs": "cave_direction",
        "lateral_beyond": "lateral_dilution", "lateral_corner": "lateral_dilution",
        "brow_steps": "brow_wear", "brow_drift": "brow_wear"}
SIDES = ("west", "east", "south", "north")
DILUTION_GRADE = 0.1   # of the broken waste the lateral laws add (the sectors' waste, `layouts.caving_case`)
GRADE_ASSAYED = 0.5    # share of the sampled shifts with a grade (dilution is read on every one)


@dataclass
class ForeignTruth:
    """What a foreign law hid, and how to replay it."""

    law: str
    mechanism: str
    settings: dict[str, Any]
    drawpoints: list[str]                       # where it acts directly (all when everywhere)
    overrides: list[str] = field(default_factory=list)   # the truth's rule settings and base parameters
    base_off: dict[str, float] = field(default_factory=dict)
    mixing: dict[str, float] | None = None      # the fines laws' mixing of the drawn tonnes
    block_model: str = ""                        # "extend" or "corner": the law rewrites the block model

    @property
    def parameters(self) -> int:
        """How many numbers the truth sets: the law's, and the base parameters it changed."""
        return sum(isinstance(v, int | float) for v in {**self.settings, **(self.mixing or {})}.values()) \
            + len(self.base_off)

    def law_alone(self) -> ForeignTruth:
        """The concealed law on the case's base parameters, as a mechanism candidate is fitted."""
        return replace(self, overrides=[o for o in self.overrides if o.split("=")[0] not in self.base_off],
                       base_off={})


def _u(rng: np.random.Generator, lo: float, hi: float, digits: int = 2) -> float:
    return round(float(rng.uniform(lo, hi)), digits)


def draw_truth(case_dir: Path, law: str, rng: np.random.Generator, base_off: bool = False) -> ForeignTruth:
    """A random instance of `law` on the case (`docs/foreign-forms.md` gives the ranges)."""
    if law not in LAWS and law != "none":
        raise ValueError(f"unknown law {law!r}: one of {', '.join(LAWS)}, or none")
    case = load_case(case_dir, ['tables.recorded=""'])
    dps = case.drawpoints
    ids = [str(i) for i in dps["id"]]
    t = ForeignTruth(law, LAWS.get(law, "none"), {}, ids if law != "none" else [])
    if law == "fines_front":
        t.mixing = {"kind": "front", "p0_pct": _u(rng, 35, 70, 1), "width_pct": _u(rng, 5, 20, 1),
                    "f_max": _u(rng, 0.15, 0.4)}
    elif law == "fines_residence":
        t.mixing = {"kind": "residence", "tau_shifts": _u(rng, 150, 600, 0), "f_max": _u(rng, 0.1, 0.35)}
    elif law == "cave_rising":
        t.settings = {"back_height_m": _u(rng, 4, 8, 1), "dip_deg": _u(rng, 5, 20, 1),
                      "azimuth_deg": _u(rng, 0, 360, 1), "rate_m_per_shift": _u(rng, 0.02, 0.1, 3)}
    elif law == "cave_slabs":
        t.settings = {"back_height_m": _u(rng, 4, 8, 1), "gap_m": _u(rng, 2, 5, 1), "slab_m": _u(rng, 2, 5, 1),
                      "azimuth_deg": _u(rng, 0, 360, 1), "front_per_kshift": _u(rng, 0.5, 2.0)}
    elif law == "lateral_beyond":
        side = str(rng.choice(SIDES))
        spacing = float(np.median(np.diff(np.unique(dps["x"].to_numpy(float))))) if len(dps) > 1 else 6.0
        t.settings = {"side": side, "beyond_m": round(spacing * float(rng.uniform(1, 3)))}
        t.block_model = "extend"
        t.drawpoints = _row_along(dps, side)
    elif law == "lateral_corner":
        corner = str(rng.choice(["south-west", "south-east", "north-west", "north-east"]))
        t.settings = {"corner": corner, "reach_m": _u(rng, 4, 8, 1), "efold_m": _u(rng, 8, 25, 1)}
        t.block_model = "corner"
        t.drawpoints = sorted(set(_row_along(dps, corner.split("-")[0])) | set(_row_along(dps, _ew(corner))))
    elif law in ("brow_steps", "brow_drift"):
        chosen = nearest(dps, int(rng.integers(len(dps))), int(rng.integers(3, 6)))
        t.drawpoints = chosen
        t.settings = ({"step_m": _u(rng, 1.5, 3.0, 1), "kt_per_step": _u(rng, 0.3, 0.8), "steps": int(rng.integers(1, 4))}
                      if law == "brow_steps" else {"rate_m_per_kt": _u(rng, 1.5, 4.0), "max_extra_m": _u(rng, 3, 6, 1)})
    if law in ("cave_rising", "cave_slabs", "brow_steps", "brow_drift"):
        t.overrides = [f"rules.{law}.enabled=true"] + [f"rules.{law}.{k}={json.dumps(v)}" for k, v in t.settings.items()]
        if law.startswith("brow"):
            t.overrides.append(f"rules.{law}.scope={json.dumps(t.drawpoints)}")
    if base_off:
        cfg = case.config
        n = float(cfg["flow"]["n"])
        threshold = int(cfg["rules"].get("arching", {}).get("threshold", 4))
        repose = float(cfg["rules"].get("surface_flow", {}).get("repose_angle", 45.0))
        sign = rng.choice([-1, 1], 3)
        t.base_off = {"flow.n": round(n * float(np.exp(sign[0] * rng.uniform(np.log(1 / 0.75) / 3, np.log(1 / 0.75)))), 2),
                      "rules.arching.threshold": int(max(2, threshold + sign[1] * int(rng.integers(1, 3)))),
                      "rules.surface_flow.repose_angle": round(repose + sign[2] * float(rng.uniform(3, 8)), 1)}
        t.overrides += [f"{k}={v}" for k, v in t.base_off.items()]
    return t


def _ew(corner: str) -> str:
    return corner.split("-")[1]


def _row_along(dps: pd.DataFrame, side: str) -> list[str]:
    x, y = dps["x"].to_numpy(float), dps["y"].to_numpy(float)
    coord = {"west": x, "east": -x, "south": y, "north": -y}[side]
    return [str(dps["id"].iloc[i]) for i in np.flatnonzero(coord <= coord.min() + 1e-6)]


def rewrite_block_model(bm: pd.DataFrame, truth: ForeignTruth, cell: tuple[float, float, float]) -> pd.DataFrame:
    """The truth's block model: the user's extended `beyond_m` beyond one side with broken
    waste over the grid's whole height (`lateral_beyond`: an exhausted sector the user's model
    leaves out), or with the columns along two sides of a corner turned to broken waste
    (`lateral_corner`). `cell`: the cell size (m)."""
    s = truth.settings
    dx, dy, _ = cell
    out = bm.copy()
    if truth.block_model == "extend":
        axis, step = {"west": ("x", -dx), "east": ("x", dx), "south": ("y", -dy), "north": ("y", dy)}[s["side"]]
        edge = bm[axis].min() if step < 0 else bm[axis].max()
        face = bm[bm[axis] == edge]
        layers = [face.assign(**{axis: edge + step * (i + 1)}) for i in range(int(round(s["beyond_m"] / abs(step))))]
        ext = pd.concat(layers, ignore_index=True)
        ext["material"], ext["grade"] = "waste", DILUTION_GRADE
        return pd.concat([out, ext], ignore_index=True).sort_values(["x", "y", "z"], kind="stable").reset_index(drop=True)
    if truth.block_model == "corner":
        ns, ew = s["corner"].split("-")
        x, y = bm["x"].to_numpy(float), bm["y"].to_numpy(float)
        xmin, xmax, ymin, ymax = x.min() - dx / 2, x.max() + dx / 2, y.min() - dy / 2, y.max() + dy / 2
        d_ns = y - ymin if ns == "south" else ymax - y        # distance from the corner's north-south side
        d_ew = x - xmin if ew == "west" else xmax - x          # and from its east-west side
        # along each side, the reach decays with distance from the corner
        reach_ns = s["reach_m"] * np.exp(-d_ew / s["efold_m"])
        reach_ew = s["reach_m"] * np.exp(-d_ns / s["efold_m"])
        waste = (d_ns < reach_ns) | (d_ew < reach_ew)
        out.loc[waste, "material"] = "waste"
        out.loc[waste, "grade"] = DILUTION_GRADE
        return out
    return out


def mix(draw: pd.DataFrame, mixing: dict[str, float] | None, dilution_grade: float) -> pd.DataFrame:
    """The draw table with a share x of each shift's tonnes being the dilution's fines
    (module docstring); unchanged without `mixing`."""
    if not mixing:
        return draw
    out = draw.copy()
    if mixing["kind"] == "front":
        x = mixing["f_max"] / (1.0 + np.exp(-(out["pct_column"].to_numpy(float) - mixing["p0_pct"]) / mixing["width_pct"]))
    else:
        first = out[out["tonnes"] > 0].groupby("drawpoint")["shift"].min()
        t = np.maximum(0.0, out["shift"].to_numpy(float) - out["drawpoint"].map(first).fillna(np.inf).to_numpy(float))
        x = mixing["f_max"] * (1.0 - np.exp(-t / mixing["tau_shifts"]))
    x = np.where(out["tonnes"].to_numpy(float) > 0, x, 0.0)
    out["dilution_pct"] = out["dilution_pct"] + x * (100.0 - out["dilution_pct"])
    out["grade"] = (1.0 - x) * out["grade"] + x * dilution_grade
    return out


def _copy_case(src: Path, dst: Path) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("recorded.csv", "truth"))
    return dst


def foreign_case(case_dir: Path, truth: ForeignTruth, folder: Path, *, noise_seed: int = 0,
                 sampling: Sampling | None = None) -> tuple[Path, Path]:
    """Make the trial's two cases in `folder`: `truth_case` (the law's block model, the
    history as its schedule) and `case` (the user's block model, the history as its
    schedule, and the recordings `recorded.csv`); the truth goes to `folder/truth`. Returns
    (case, truth_case)."""
    from caveflow.core.engine.simulate import simulate

    truth_dir = _copy_case(case_dir, folder / "truth_case")
    if truth.block_model:
        bm = pd.read_csv(case_dir / "block_model.csv")
        cell = tuple(float(np.min(np.diff(np.unique(bm[c].to_numpy(float))))) for c in ("x", "y", "z"))
        rewrite_block_model(bm, truth, cell).to_csv(truth_dir / "block_model.csv", index=False)
    planned = load_case(truth_dir, ['tables.recorded=""', *truth.overrides])
    result = simulate(planned, seed=TRUTH_SEED, progress=False)
    draw = mix(result.draw[["shift", "drawpoint", "tonnes", "grade", "dilution_pct", "pct_column"]], truth.mixing,
               DILUTION_GRADE)
    # the history: what the truth drew, shift by shift, is the schedule the mine would have
    history = draw[draw["tonnes"] > 0][["shift", "drawpoint", "tonnes"]]
    case = _copy_case(case_dir, folder / "case")
    for d in (case, truth_dir):
        history.to_csv(d / "schedule.csv", index=False)
    rng = np.random.default_rng(noise_seed)
    rec = sample_recordings(draw, rng, sampling or Sampling()).drop(columns="tonnes")
    unassayed = rng.random(len(rec)) >= GRADE_ASSAYED
    rec["grade"] = rec["grade"].astype(object)
    rec.loc[unassayed, "grade"] = ""
    rec.to_csv(case / "recorded.csv", index=False)
    (folder / "truth").mkdir(parents=True, exist_ok=True)
    draw.to_parquet(folder / "truth" / "noise_free_draw.parquet", index=False)
    (folder / "truth" / "truth.json").write_text(json.dumps({"truth": asdict(truth), "seed": TRUTH_SEED,
                                                              "noise_seed": noise_seed, "rows": int(len(rec))}, indent=2))
    return case, truth_dir


def true_ensemble(truth: ForeignTruth, truth_case: Path, seed: int, k: int, executor: Executor) -> Ensemble:
    """K replays of the truth (its case and overrides, its mixing applied to each draw)."""
    (ens,) = run_ensembles(str(truth_case / "case.toml"), seed, k, [tuple(truth.overrides)], executor)
    results = [replace(r, draw=mix(r.draw, truth.mixing, DILUTION_GRADE)) for r in ens.results]
    return Ensemble(ens.case_path, ens.overrides, results)


def run_foreign_trial(law: str, seed: int, folder: Path, executor: Executor, *, base_off: bool = False,
                      realisations: int = 4, max_evaluations: int = 12, case_kw: dict[str, Any] | None = None,
                      fit_top: int = FIT_TOP, eval_realisations: int = EVAL_REALISATIONS,
                      reselect: int = RESELECT, hold_out: str = "time",
                      fit_fraction: float = FIT_FRACTION) -> Trial:
    """One foreign-form trial: a sector (`layouts.caving_case`, seed 1000 + `seed`), `law`
    concealed at random (`draw_truth`), the diagnosis blind (rows held out by `hold_out`
    beyond the first `fit_fraction` of the recorded shifts: `calibrate.split_recorded`), then
    scored as `proving.run_trial` scores (the true model here is the law's own replay) on the
    rows the diagnosis held out."""
    t0 = time.perf_counter()
    sector = caving_case(folder / "sector", seed=1000 + seed, **(case_kw or {}))
    truth = draw_truth(sector, law, np.random.default_rng(seed), base_off)
    case_dir, truth_dir = foreign_case(sector, truth, folder, noise_seed=seed)
    case = load_case(case_dir, ['tables.recorded="recorded.csv"'])
    rec = case.recorded
    d = diagnose(case, rec, realisations=realisations, executor=executor, max_evaluations=max_evaluations,
                 fit_fraction=fit_fraction, fit_top=fit_top, reselect=reselect, hold_out=hold_out)
    r = d.report
    full = d.recorded  # with the schedule's tonnes, as the diagnosis scored them
    rec_cal = d.split.calibration(full)
    scales = measured_scales(rec_cal)
    seed_case = int(case.config["seed"])
    true_fit = true_ensemble(truth, truth_dir, seed_case, realisations, executor)
    fit_base = Ensemble(d.baseline.case_path, d.baseline.overrides, d.baseline.results[:realisations])
    base_cal, ref_cal = bin_residuals(fit_base, rec_cal)
    chi2_cal = Deviance(rec_cal, ref_cal, base_cal)

    def evidence(ens: Ensemble, parameters: int) -> float:
        return _bic(base_cal.chi2(), chi2_cal(ens), parameters, len(base_cal.bins))

    true_evidence = evidence(true_fit, truth.parameters)
    fitted_overrides = d.selected.overrides if d.selected is not None else ()
    base_e, fit_e = run_ensembles(str(case.path), seed_case + EVAL_SEED_OFFSET, eval_realisations,
                                  [(), tuple(fitted_overrides)], executor)
    true_e = true_ensemble(truth, truth_dir, seed_case + EVAL_SEED_OFFSET, eval_realisations, executor)
    held_err = held_out_errors({"baseline": base_e, "fitted": fit_e, "true": true_e}, full, d.split, scales)
    dev_of = held_err["deviance"]
    law_alone = None
    if truth.base_off:
        # the concealed effect without the truth's base parameters: what a mechanism candidate,
        # fitted on the case's, could at best show
        alone = truth.law_alone()
        alone_e = true_ensemble(alone, truth_dir, seed_case + EVAL_SEED_OFFSET, eval_realisations, executor)
        alone_dev = held_out_errors({"baseline": base_e, "fitted": fit_e, "true": alone_e}, full, d.split, scales,
                                    resamples=0)["deviance"]
        alone_fit = true_ensemble(alone, truth_dir, seed_case, realisations, executor)
        law_alone = {"evidence": round(float(evidence(alone_fit, alone.parameters)), 2),
                     "holdout_gain": round(sum(alone_dev["baseline"].values()) - sum(alone_dev["true"].values()), 2)}
    deviance = {m: {k: round(v[m], 2) for k, v in dev_of.items()} for m in dev_of["baseline"]}
    rmse = held_err["rmse"]
    g = {k: rmse[k].get("grade_rmse") for k in ("baseline", "fitted", "true")}
    dl = {k: rmse[k].get("dilution_rmse") for k in ("baseline", "fitted", "true")}
    sel = next((e for e in r["explanations"] if e["selected"]), None)
    trial = Trial(
        concealed=truth.mechanism, verdict=r["verdict"], true_drawpoints=list(truth.drawpoints),
        located=list(r["locate"]["flagged"]), explained=sel["drawpoints"] if sel else [],
        true_settings={"law": law, **truth.settings, **(truth.mixing or {}), **truth.base_off},
        fitted={**(sel["parameters"] if sel else {}), **(sel["options"] if sel else {})},
        gap_closed_grade=_gap(g["baseline"], g["fitted"], g["true"]),
        gap_closed_dilution=_gap(dl["baseline"], dl["fitted"], dl["true"]),
        gap_closed_deviance=_gap(sum(dev_of["baseline"].values()), sum(dev_of["fitted"].values()),
                                 sum(dev_of["true"].values()), HOLDOUT_MIN),
        gap_closed_deviance_by_metric={m: _gap(v["baseline"], v["fitted"], v["true"], HOLDOUT_MIN)
                                       for m, v in deviance.items()},
        gap_closed_se=held_err["gap_se"], holdout_deviance=deviance, eval_realisations=eval_realisations,
        holdout={"grade_rmse": g, "dilution_rmse": dl},
        evidence={e["rule"]: e["evidence"] for e in r["explanations"]}, true_evidence=round(true_evidence, 2),
        wall_s=round(time.perf_counter() - t0, 1), seed=seed, warnings=list(r["warnings"]),
        candidates=candidate_rows(r), holdout_misfit_baseline=r["holdout_misfit_baseline"],
        true_law_alone=law_alone)
    return trial
