"""The outputs of `caveflow diagnose`: diagnosis.json, the case fragment, the binned residuals
and a self-contained HTML report (the house style of `report`)."""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import TextIO

import numpy as np
import pandas as pd

from ..analysis.ensemble import BAND
from ..analysis.identifiability import parameters_text
from ..diagnosis.diagnose import Diagnosis
from .outputs import write_parquet
from .report import MEASURED, SIMULATED, figure, footprint_map, page, png, table_html

BASELINE = "#888888"


def _along_column(d: Diagnosis, column: str, label: str, drawpoints: list[str]) -> str:
    """Per drawpoint, against the % of its column drawn: the measured values (filled before the
    split, hollow after it), and the ensemble mean of the baseline and of the selected model
    with their bands (`ensemble.BAND` percentiles of the realisations). Everything is placed at
    the baseline's % of column of its shift: a mechanism that changes the ore column (lateral
    dilution turns ore to waste) changes its own percentages, not the tonnes drawn."""
    n = len(drawpoints)
    cols = min(4, max(1, n))
    rows = int(np.ceil(n / cols))
    fig = figure(2.4 * cols, 1.7 * rows + 0.35)
    base = d.baseline.summary()
    models = [("baseline", base, BASELINE)]
    if d.selected is not None:
        models.append(("fitted", d.selected.summary(), SIMULATED))
    lo, hi = f"{column}_p{BAND[0]}", f"{column}_p{BAND[1]}"
    pct = base.set_index(["shift", "drawpoint"])["pct_column"]
    rec = d.recorded.dropna(subset=[column]) if column in d.recorded else d.recorded.iloc[0:0]
    rec = rec.join(pct, on=["shift", "drawpoint"]).dropna(subset=["pct_column"])
    held = d.split.held(rec)
    for p, dp in enumerate(drawpoints):
        ax = fig.add_subplot(rows, cols, p + 1)
        for name, summary, colour in models:
            s = summary[summary["drawpoint"] == dp].drop(columns="pct_column").join(pct, on=["shift", "drawpoint"])
            s = s.dropna(subset=["pct_column"]).sort_values("shift")
            ax.fill_between(s["pct_column"], s[lo], s[hi], color=colour, alpha=0.2, lw=0)
            ax.plot(s["pct_column"], s[column], color=colour, lw=0.9, label=name)
        at = (rec["drawpoint"] == dp).to_numpy()
        r, early = rec[at], ~held[at]
        ax.plot(r.loc[early, "pct_column"], r.loc[early, column], ".", color=MEASURED, ms=2, label="measured")
        ax.plot(r.loc[~early, "pct_column"], r.loc[~early, column], "o", mfc="none", color=MEASURED, ms=2, mew=0.5,
                label="measured, held out")
        ax.set_title(dp, fontsize=7, pad=2)
        ax.tick_params(labelsize=6, length=2)
        if p == 0:
            ax.legend(fontsize=5, frameon=False)
    fig.suptitle(f"{label} against % of column drawn: measured (red; hollow: held out), baseline (grey), with "
                 f"the mechanism (blue); bands {BAND[0]}-{BAND[1]} % of the realisations", fontsize=8)
    fig.tight_layout()
    return png(fig)


def _maps(d: Diagnosis) -> str:
    """Residual maps (drawpoint bias Z) before and after, for dilution and grade, each metric's
    pair on one colour scale so that before and after can be compared by eye."""
    out = []
    res = d.residuals
    for metric in ("dilution", "grade"):
        zs = {}
        for model in ("baseline", "selected"):
            b = res[(res["metric"] == metric) & (res["model"] == model)]
            if len(b):
                zs[model] = b.groupby("drawpoint")["z"].agg(lambda v: v.sum() / np.sqrt(len(v))).rename("Z").reset_index()
        if not zs:
            continue
        limit = max(float(np.nanmax(np.abs(z["Z"].to_numpy(float)), initial=0.0)) for z in zs.values())
        for model, z in zs.items():
            title = f"{metric} residual Z, {'baseline' if model == 'baseline' else 'with ' + d.verdict}"
            out.append(f"<figure>{footprint_map(z, d.drawpoints, 'Z', title, limit)}"
                       f"<figcaption>{html.escape(title)} (one scale for both)</figcaption></figure>")
    return "".join(out)


def _verdict(r: dict) -> str:
    """diagnosis.json's verdict, with the form fitted when it is not the mechanism's own rule."""
    form = r.get("verdict_rule")
    return f"{r['verdict']} (as {form})" if form and form != r["verdict"] else r["verdict"]


def html_report(d: Diagnosis, case_name: str) -> str:
    r = d.report
    cands = pd.DataFrame([{"mechanism": e["mechanism"], "rule": e["rule"], "selected": "yes" if e["selected"] else "",
                           "evidence": e["evidence"], "deviance calibration": e["deviance_calibration"],
                           "deviance held out": e["deviance_holdout"],
                           "held-out power": e.get("holdout_power"), "fitted": e["fitted_parameters"],
                           "parameters": parameters_text(e["parameters"], e.get("unfixed") or {}),
                           "options": ", ".join(f"{k}={v}" for k, v in e["options"].items()),
                           "drawpoints": e["drawpoints"] if isinstance(e["drawpoints"], str)
                           else ", ".join(e["drawpoints"]),
                           "why not selected": e.get("rejected") or "",
                           "fit": "its probes only (successive halving)" if e.get("pruned") else "whole"}
                          for e in r["explanations"]])
    mism = pd.DataFrame([{**m, "drawpoints": m["drawpoints"] if isinstance(m["drawpoints"], str)
                          else ", ".join(m["drawpoints"])} for m in r["mismatches"]])
    fit = r["fit"]
    fit_rows = pd.DataFrame([
        {"error": "grade RMSE", "period": p, "baseline": fit[p]["before"], "with mechanism": fit[p]["after"]}
        for p in ("calibration", "holdout")] + [
        {"error": "dilution RMSE (%)", "period": p, "baseline": fit["dilution_rmse"][p]["before"],
         "with mechanism": fit["dilution_rmse"][p]["after"]} for p in ("calibration", "holdout")] + [
        {"error": "deviance of bins", "period": p, "baseline": fit["deviance"][p]["before"],
         "with mechanism": fit["deviance"][p]["after"]} for p in ("calibration", "holdout")])
    scores = d.residuals[d.residuals["model"] == "baseline"]
    worst = (scores.groupby("drawpoint")["z"].agg(lambda v: abs(v.sum()) / np.sqrt(len(v)))
             .sort_values(ascending=False))
    # the located drawpoints (out of bounds), else those furthest out; at most 12
    located = [dp for dp in worst.index if dp in set(r["locate"]["flagged"])]
    shown = (located or list(worst.index))[:12]
    base = r["baseline"]
    refit = ", ".join(f"{k} {base['as_given'][k]:g} -> {v:g}" for k, v in base["refit"].items())
    base_text = (f"refitted ({refit}): miscalibration explains the mismatch" if base["recalibrated"] else
                 f"kept as given; their refit ({refit}) has evidence {base['refit_evidence']:.1f}, less than "
                 "the verdict's or than the threshold")
    sections = [
        ("Verdict", f"<p><b>{html.escape(_verdict(r))}</b></p><p>{html.escape(r['summary'])}</p>"
                    + "".join(f"<p class='note'>{html.escape(w)}</p>" for w in r["warnings"])),
        ("Where and when the model is out of bounds", table_html(mism) if len(mism) else "<p>nowhere</p>"),
        *([("Unexplained: what was tried", table_html(pd.DataFrame(r["unexplained"]["tried"])))]
          if r.get("unexplained") else []),
        ("Residual map, before and after", _maps(d)),
        ("Candidates", table_html(cands)),
        ("Error before and after", table_html(fit_rows, 3)),
        ("Dilution along the column drawn (" + ("the located drawpoints" if located else
                                                  "the drawpoints furthest out of bounds") + ")",
         _along_column(d, "dilution_pct", "dilution %", shown)),
        ("Grade along the column drawn", _along_column(d, "grade", "grade", shown)),
        ("Baseline", f"<p>Base parameters {html.escape(base_text)}. Calibration deviance as given "
                     f"{base['deviance_as_given']:.1f}, refitted {base['deviance_refitted']:.1f}.</p>"),
    ]
    intro = (f"<p class='note'>Case {html.escape(case_name)}; {r['realisations']} realisations a configuration "
             f"(common random numbers); fitted on the calibration shifts, judged on {html.escape(d.split.text())} "
             f"with {r.get('holdout_realisations', r['realisations'])} realisations of the baseline and the leaders; "
             f"{r['replays']} replays in {r['wall_s']:.0f} s. Residuals are binned by tenths of the column drawn "
             "and scaled by the ensemble spread and the measurement noise estimated from the recordings.</p>")
    return page(f"caveflow diagnose: {case_name}", sections, intro)


def _tidy(v):
    """JSON-ready: numpy scalars to Python, NaN and inf to null, recursively."""
    if isinstance(v, dict):
        return {str(k): _tidy(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_tidy(x) for x in v]
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        return float(v) if np.isfinite(v) else None
    return v


def write_diagnosis(d: Diagnosis, case_name: str, out: Path) -> list[str]:
    """Write the outputs (each file replaced whole); return their names."""
    out.mkdir(parents=True, exist_ok=True)
    files = {"diagnosis.json": json.dumps(_tidy(d.report), indent=2),
             "diagnosis_case.toml": d.fragment,
             "report.html": html_report(d, case_name)}
    for name, text in files.items():
        tmp = out / f".{name}.tmp"
        tmp.write_text(text)
        tmp.replace(out / name)
    tmp = out / ".residuals.parquet.tmp"
    write_parquet(d.residuals, None, tmp)
    tmp.replace(out / "residuals.parquet")
    return list(files) + ["residuals.parquet"]


def print_diagnosis(d: Diagnosis, stream: TextIO) -> None:
    r = d.report
    print(f"verdict: {_verdict(r)}", file=stream)
    print(r["summary"], file=stream)
    for w in r["warnings"]:
        print(f"warning: {w}", file=stream)
    # power: how often the held-out check would confirm the candidate were it right (step 5)
    print(f"{'rule':>18} {'evidence':>9} {'dev. cal':>9} {'dev. held':>9} {'power':>5}  parameters", file=stream)
    for e in r["explanations"]:
        mark = "*" if e["selected"] else " "
        held = "-" if e["deviance_holdout"] is None else f"{e['deviance_holdout']:.1f}"
        power = "-" if e.get("holdout_power") is None else f"{e['holdout_power']:.2f}"
        params = parameters_text(e["parameters"], e.get("unfixed") or {})
        opts = ", ".join(f"{k}={v}" for k, v in e["options"].items())
        probes_only = " (probes only)" if e.get("pruned") else ""
        print(f"{mark}{e['rule']:>17} {e['evidence']:9.1f} {e['deviance_calibration']:9.1f} {held:>9} {power:>5}  {params}"
              f"{'; ' + opts if opts else ''}{probes_only}", file=stream)
