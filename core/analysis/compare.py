"""Measured vs simulated: the statistics of FlowSim's Tables II and III, and RMSEs.

Castro et al. (2009, FlowSim) judge the model against El Teniente's recordings two ways:

* Table III: per drawpoint and per cluster of drawpoints, the relative error of the grade
  shift to shift, (simulated - measured) / measured x 100, its mean and standard deviation;
* Table II: the percentage of extracted column at dilution entry (PED), observed against
  simulated over the drawpoints: means, standard deviations, Pearson's r and a paired
  t-test (if p > 0.05 the two means do not differ significantly).

caveflow adds the root-mean-square error of grade and of dilution % over every recorded
shift, used by calibration and diagnosis. The simulated side is always an ensemble's mean
(`ensemble.Ensemble.summary`); recordings may be sparse: only the (shift, drawpoint) pairs
that were sampled, and drawn in the simulation, are compared.

Observed PED is the % of column (simulated cumulative tonnes over the in-situ column above
the drawpoint, which the schedule fixes) at the first recorded shift where the mean dilution %
of the last few samples (the case's entry window, in samples) reaches the entry threshold.
Simulated PED is found the same way in each realisation, from its dilution % at the shifts
that were sampled (the model seen through the recordings' sampling), and averaged over the
realisations that diluted; the mean of the runs' own `dilution_entry` events (contract) is
reported beside it. A drawpoint counts in Table II only when both sides diluted.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from .ensemble import Ensemble, ensemble_spread


@dataclass
class Comparison:
    """Aligned rows (one per recorded and simulated shift of a drawpoint) and the statistics."""

    aligned: pd.DataFrame
    per_drawpoint: pd.DataFrame
    per_cluster: pd.DataFrame
    ped: pd.DataFrame
    stats: dict[str, Any]


def align(summary: pd.DataFrame, recorded: pd.DataFrame) -> tuple[pd.DataFrame, int]:
    """Recorded rows joined with the ensemble summary on (shift, drawpoint); also the number
    of recorded rows whose shift the simulation did not draw (e.g. shut off earlier)."""
    rec = recorded.drop(columns=[c for c in recorded.columns if c.startswith("_")], errors="ignore")
    keep = ["shift", "drawpoint"] + [c for c in ("grade", "dilution_pct", "tonnes") if c in rec]
    rec = rec[keep].rename(columns={"grade": "grade_measured", "dilution_pct": "dilution_measured",
                                    "tonnes": "tonnes_measured"})
    sim = summary.rename(columns={"grade": "grade_simulated", "dilution_pct": "dilution_simulated",
                                  "tonnes": "tonnes_simulated"})
    merged = rec.merge(sim, on=["shift", "drawpoint"], how="left", validate="many_to_one")
    drawn = merged["n_real"].notna()
    return merged[drawn].reset_index(drop=True), int((~drawn).sum())


def _rmse(a: pd.Series, b: pd.Series) -> float:
    ok = a.notna() & b.notna()
    return float(np.sqrt(np.mean((a[ok] - b[ok]) ** 2))) if ok.any() else float("nan")


def grade_errors(aligned: pd.DataFrame) -> pd.DataFrame:
    """Rows with a measured grade > 0 and their relative error (%, FlowSim Table III)."""
    if "grade_measured" not in aligned:
        return aligned.iloc[0:0].assign(rel_error_pct=np.nan)
    ok = aligned["grade_measured"].notna() & (aligned["grade_measured"] > 0) & aligned["grade_simulated"].notna()
    out = aligned[ok].copy()
    out["rel_error_pct"] = (out["grade_simulated"] - out["grade_measured"]) / out["grade_measured"] * 100.0
    return out


def observed_entries(aligned: pd.DataFrame, threshold_pct: float, window: int = 3) -> pd.DataFrame:
    """Per drawpoint: the first recorded shift at which the mean dilution % of the last
    `window` samples (the case's `dilution_entry.window_shifts`, counted in samples) reaches
    `threshold_pct`, and the % of column drawn by then. One sample read by eye is too noisy
    to mark an entry by itself, as one shift's draw is in the run's own definition."""
    if "dilution_measured" not in aligned:
        return pd.DataFrame(columns=["drawpoint", "shift", "ped_observed"])
    first = _first_entries(aligned, "dilution_measured", threshold_pct, window, ["drawpoint"])
    return first[["drawpoint", "shift", "pct_column"]].rename(columns={"pct_column": "ped_observed"})


def _first_entries(df: pd.DataFrame, column: str, threshold_pct: float, window: int, keys: list[str]) -> pd.DataFrame:
    """Per `keys` group (sorted by shift): the first row where the mean of `column` over the
    last `window` rows reaches the threshold, with its pct_column."""
    d = df.dropna(subset=[column]).sort_values(keys + ["shift"])
    mean = d.groupby(keys, sort=False)[column].transform(lambda x: x.rolling(window, min_periods=window).mean())
    return d[mean >= threshold_pct].groupby(keys, sort=True).head(1)


def ped_table(aligned: pd.DataFrame, ensemble: Ensemble, drawpoints: pd.DataFrame, threshold_pct: float,
              window: int = 3) -> pd.DataFrame:
    """Per drawpoint: observed and simulated PED (% of column), and how many realisations diluted.

    `ped_simulated` sees each realisation through the recordings' own eyes: its dilution % at
    the shifts that were sampled, with the same window over samples, so sparse sampling delays
    both sides alike (mean over the realisations that diluted). `ped_simulated_run` is the mean
    of the runs' own `dilution_entry` events (every shift, the case's window in shifts)."""
    obs = observed_entries(aligned, threshold_pct, window).set_index("drawpoint")["ped_observed"]
    out = pd.DataFrame({"drawpoint": drawpoints["id"].to_numpy()}).set_index("drawpoint").join(obs)
    if "dilution_measured" in aligned:
        sampled = aligned.loc[aligned["dilution_measured"].notna(), ["shift", "drawpoint"]].drop_duplicates()
        long = ensemble.long().merge(sampled, on=["shift", "drawpoint"])
        hit = _first_entries(long, "dilution_pct", threshold_pct, window, ["realisation", "drawpoint"])
        sim = hit.groupby("drawpoint")["pct_column"].agg(ped_simulated="mean", n_diluted="size")
        out = out.join(sim)
    else:
        out["ped_simulated"] = np.nan
        out["n_diluted"] = 0
    ent = ensemble.entries()
    if len(ent):
        out = out.join(ent.groupby("drawpoint")["ped_pct"].mean().rename("ped_simulated_run"))
    else:
        out["ped_simulated_run"] = np.nan
    out["n_diluted"] = out["n_diluted"].fillna(0).astype(int)
    out["realisations"] = ensemble.k
    return out.reset_index()


def ped_statistics(ped: pd.DataFrame) -> dict[str, Any]:
    """Seed Table II over the drawpoints where both sides diluted."""
    both = ped.dropna(subset=["ped_observed", "ped_simulated"])
    n = len(both)
    o = both["ped_observed"].to_numpy(float)
    s = both["ped_simulated"].to_numpy(float)
    out: dict[str, Any] = {"n": n, "observed_mean": float(o.mean()) if n else None,
                           "simulated_mean": float(s.mean()) if n else None,
                           "observed_std": float(o.std(ddof=1)) if n > 1 else None,
                           "simulated_std": float(s.std(ddof=1)) if n > 1 else None,
                           "pearson_r": None, "t_statistic": None, "p_value": None,
                           "observed_only": int(ped["ped_observed"].notna().sum() - n),
                           "simulated_only": int(ped["ped_simulated"].notna().sum() - n)}
    if n > 2 and o.std() > 0 and s.std() > 0:
        out["pearson_r"] = float(stats.pearsonr(o, s).statistic)
    if n > 1 and np.any(o != s):
        # paired: the same drawpoints, simulated minus observed (FlowSim Table II's t and p)
        t = stats.ttest_rel(s, o)
        out["t_statistic"] = float(t.statistic)
        out["p_value"] = float(t.pvalue)
    return out


def _per_group(errors: pd.DataFrame, aligned: pd.DataFrame, key: str) -> pd.DataFrame:
    g = errors.groupby(key, sort=True)["rel_error_pct"]
    out = pd.DataFrame({"n_shifts": g.size(), "mean_rel_error_pct": g.mean(), "std_rel_error_pct": g.std(ddof=1)})
    a = aligned.groupby(key, sort=True)
    out["grade_rmse"] = a.apply(lambda d: _rmse(d.get("grade_simulated", pd.Series(dtype=float)),
                                                d.get("grade_measured", pd.Series(dtype=float))))
    if "dilution_measured" in aligned:
        out["dilution_rmse"] = a.apply(lambda d: _rmse(d["dilution_simulated"], d["dilution_measured"]))
    return out.reset_index()


def misfit(aligned: pd.DataFrame, scales: dict[str, float]) -> float:
    """One number for calibration: grade RMSE, dilution RMSE and tonnes RMSE, each over its
    scale (`measured_scales`), summed over what was recorded. The tonnes term is what keeps a
    replay that stops drawing from fitting better: its undrawn rows have no grade to be wrong
    about, but every one of them is a tonnes error (`drawn`)."""
    total = 0.0
    for name, sim, meas in (("grade", "grade_simulated", "grade_measured"),
                            ("dilution", "dilution_simulated", "dilution_measured"),
                            ("tonnes", "tonnes_simulated", "tonnes_measured")):
        if meas in aligned and scales.get(name):
            v = _rmse(aligned[sim], aligned[meas])
            total += v / scales[name] if np.isfinite(v) else 0.0
    return float(total)


def measured_scales(recorded: pd.DataFrame) -> dict[str, float]:
    """The scale of each measured quantity in `misfit`: the standard deviation of grade and of
    dilution %, and the mean of tonnes (a schedule may draw the same tonnes every shift, so
    their spread says nothing of how much a shift's tonnes matter)."""
    out = {}
    if "grade" in recorded and recorded["grade"].notna().sum() > 1:
        out["grade"] = float(recorded["grade"].std(ddof=1) or 1.0)
    if "dilution_pct" in recorded and recorded["dilution_pct"].notna().sum() > 1:
        out["dilution"] = float(recorded["dilution_pct"].std(ddof=1) or 1.0)
    if "tonnes" in recorded and recorded["tonnes"].notna().any():
        out["tonnes"] = float(recorded["tonnes"].mean() or 1.0)
    return out


def compare(ensemble: Ensemble, recorded: pd.DataFrame, drawpoints: pd.DataFrame, threshold_pct: float,
            shifts: np.ndarray | None = None, window: int = 3) -> Comparison:
    """All statistics of `ensemble` against `recorded`; `shifts` restricts the shift-by-shift
    errors (not PED, an event of the whole history) to those shifts."""
    summary = ensemble.summary()
    aligned, unmatched = align(summary, recorded)
    clusters = drawpoints.set_index("id")["cluster"] if "cluster" in drawpoints else None
    aligned["cluster"] = aligned["drawpoint"].map(clusters) if clusters is not None else "all"
    aligned["cluster"] = aligned["cluster"].fillna("all").astype(str)
    in_period = aligned if shifts is None else aligned[aligned["shift"].isin(shifts)]
    errors = grade_errors(in_period)
    per_dp = _per_group(errors, in_period, "drawpoint")
    per_cl = _per_group(errors, in_period, "cluster")
    ped = ped_table(aligned, ensemble, drawpoints, threshold_pct, window)
    per_dp = per_dp.merge(ped[["drawpoint", "ped_observed", "ped_simulated"]], on="drawpoint", how="left")
    per_dp.insert(1, "cluster", per_dp["drawpoint"].map(clusters).astype(str) if clusters is not None else "all")
    st: dict[str, Any] = {
        "grade_rmse": _rmse(in_period.get("grade_simulated", pd.Series(dtype=float)),
                            in_period.get("grade_measured", pd.Series(dtype=float))),
        "dilution_rmse": (_rmse(in_period["dilution_simulated"], in_period["dilution_measured"])
                          if "dilution_measured" in in_period else None),
        # recorded tonnes, where the mine reported them, against what the replays drew
        "tonnes_rmse": (_rmse(in_period["tonnes_simulated"], in_period["tonnes_measured"])
                        if "tonnes_measured" in in_period else None),
        "tonnes_recorded_t": (float(in_period["tonnes_measured"].sum()) if "tonnes_measured" in in_period else None),
        "tonnes_simulated_t": (float(in_period.loc[in_period["tonnes_measured"].notna(), "tonnes_simulated"].sum())
                               if "tonnes_measured" in in_period else None),
        "ped": ped_statistics(ped),
        "mean_rel_error_pct": float(errors["rel_error_pct"].mean()) if len(errors) else None,
        # the mean is FlowSim's statistic; shifts of low measured grade (waste) weigh heavily in it
        "median_rel_error_pct": float(errors["rel_error_pct"].median()) if len(errors) else None,
        "std_rel_error_pct": float(errors["rel_error_pct"].std(ddof=1)) if len(errors) > 1 else None,
        "realisations": ensemble.k,
        "ensemble_grade_halfwidth": ensemble_spread(summary, "grade"),
        "ensemble_dilution_halfwidth": ensemble_spread(summary, "dilution_pct"),
        "recorded_rows": int(len(recorded)),
        "compared_rows": int(len(in_period)),
        "recorded_rows_not_drawn_in_simulation": unmatched,
        "dilution_entry_threshold_pct": threshold_pct,
        "dilution_entry_window_samples": window,
    }
    return Comparison(aligned, per_dp, per_cl, ped, st)


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not np.isfinite(v):
        return None
    if isinstance(v, (np.floating, np.integer)):
        return _clean(v.item())
    return v


def compare_json(c: Comparison) -> dict[str, Any]:
    """`compare.json` as in the contract (plus more keys)."""
    def rows(df: pd.DataFrame, cols: list[str]) -> list[dict[str, Any]]:
        return [{k: _clean(r[k]) for k in cols if k in r} for r in df.to_dict("records")]

    out = {k: (_clean(v) if not isinstance(v, dict) else {kk: _clean(vv) for kk, vv in v.items()})
           for k, v in c.stats.items()}
    out["drawpoints"] = rows(c.per_drawpoint, ["drawpoint", "cluster", "n_shifts", "mean_rel_error_pct",
                                                "std_rel_error_pct", "grade_rmse", "dilution_rmse",
                                                "ped_observed", "ped_simulated"])
    out["clusters"] = rows(c.per_cluster, ["cluster", "n_shifts", "mean_rel_error_pct", "std_rel_error_pct",
                                           "grade_rmse", "dilution_rmse"])
    return out


def compare_case(ensemble: Ensemble, recorded: pd.DataFrame, case) -> Comparison:
    """`compare` with the case's drawpoints and dilution-entry rule (threshold, window)."""
    entry = case.config["dilution_entry"]
    return compare(ensemble, recorded, case.drawpoints, float(entry["threshold_pct"]),
                   window=int(entry["window_shifts"]))
