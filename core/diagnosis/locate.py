"""Locate where and when the recordings leave the model's bounds (first step of `diagnose`).

From the binned, scaled residuals (`residuals.bin_residuals`, z ~ N(0, 1) where the model is
right):

* per drawpoint and metric: Z = sum of its bins' z / sqrt(bins) (a bias), and the trend of z
  with the column drawn (Spearman), flagged when |Z| exceeds the Bonferroni bound over all
  drawpoints and metrics at `ALPHA` (two-sided);
* the whole footprint: the mean of the drawpoints' Z over its standard error (a t-test, the
  scatter of Z at least 1: a bias everywhere, which no single drawpoint need show), flagged
  at `ALPHA`;
* when: for each flagged drawpoint, the bins where |z| > 2 with the sign of Z give the shift
  range of the mismatch; and the first bin (in % of column) from which the footprint's
  mean z stays of one sign (a change point along the column drawn);
* spatial structure: Moran's I of the drawpoints' Z on the footprint (neighbours within 1.5
  spacings), with a permutation p-value (999 permutations);
* covariates: Spearman correlation of Z with the distance to each side of the footprint,
  with tonnes drawn, draw rate, and the unevenness of neighbours' draw.

The false-trip rate of these thresholds on recordings that hold only noise is measured by
the confusion benchmark (`benchmarks/confusion.py`, class `none`) and stated in docs/diagnosis.md.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from ..plugin.scope import drawpoint_distances

ALPHA = 0.01
Z_BIN = 2.0


def drawpoint_scores(bins: pd.DataFrame) -> pd.DataFrame:
    """Per (metric, drawpoint): `Z` (bias), `trend` (Spearman of z with % of column), `chi2`,
    `bins`, `resid` (mean residual), `shift_from`/`shift_to` of its bins out of bounds."""
    rows = []
    for (metric, dp), g in bins.groupby(["metric", "drawpoint"]):
        z = g["z"].to_numpy(float)
        Z = float(z.sum() / np.sqrt(len(z)))
        trend = float(stats.spearmanr(g["pct"], z).statistic) if len(z) >= 4 and np.ptp(z) > 0 else 0.0
        out = g[np.abs(z) > Z_BIN]
        out = out[np.sign(out["z"]) == np.sign(Z)]
        rows.append({"metric": metric, "drawpoint": dp, "Z": Z, "trend": trend, "chi2": float((z ** 2).sum()),
                     "bins": len(z), "resid": float(np.average(g["resid"], weights=g["n"])),
                     "shift_from": int(out["shift_from"].min()) if len(out) else None,
                     "shift_to": int(out["shift_to"].max()) if len(out) else None})
    return pd.DataFrame(rows)


def neighbours(drawpoints: pd.DataFrame) -> np.ndarray:
    """Adjacency (n x n, 0/1) of drawpoints closer than 1.5 times the nearest spacing."""
    d = drawpoint_distances(drawpoints)
    near = np.min(d) if len(d) > 1 else 1.0
    w = (d <= 1.5 * near).astype(float)
    return w


def morans_i(values: np.ndarray, w: np.ndarray, rng: np.random.Generator, permutations: int = 999) -> tuple[float, float]:
    """Moran's I of `values` on weights `w`, and its two-sided permutation p-value."""
    ok = np.isfinite(values)
    v, w = values[ok], w[np.ix_(ok, ok)]
    if len(v) < 4 or w.sum() == 0 or np.ptp(v) == 0:
        return 0.0, 1.0

    def moran(x):
        x = x - x.mean()
        return float(len(x) / w.sum() * (x @ w @ x) / (x @ x))

    i0 = moran(v)
    null = np.array([moran(rng.permutation(v)) for _ in range(permutations)])
    p = (1 + np.sum(np.abs(null - null.mean()) >= abs(i0 - null.mean()))) / (permutations + 1)
    return i0, float(p)


def covariates(drawpoints: pd.DataFrame, schedule: pd.DataFrame) -> pd.DataFrame:
    """Per drawpoint: distance (m) to each side of the footprint, tonnes drawn, mean rate per
    shift drawn, and the unevenness of its neighbours' draw (std / mean of their tonnes)."""
    d = drawpoints.set_index("id")
    x, y = d["x"].astype(float), d["y"].astype(float)
    tot = schedule.groupby("drawpoint")["tonnes"].sum().reindex(d.index).fillna(0.0)
    drawn = schedule[schedule["tonnes"] > 0].groupby("drawpoint")["tonnes"].mean().reindex(d.index)
    w = neighbours(drawpoints)
    t = tot.to_numpy(float)
    uneven = []
    for i in range(len(d)):
        nb = t[w[i] > 0]
        uneven.append(float(np.std(nb) / np.mean(nb)) if len(nb) and np.mean(nb) > 0 else 0.0)
    return pd.DataFrame({"to_west": x - x.min(), "to_east": x.max() - x, "to_south": y - y.min(),
                         "to_north": y.max() - y, "tonnes": tot, "rate": drawn,
                         "neighbour_unevenness": uneven}, index=d.index)


def locate(bins: pd.DataFrame, drawpoints: pd.DataFrame, schedule: pd.DataFrame, seed: int = 0) -> dict[str, Any]:
    """Where and when the model is out of bounds (module docstring): a dict with `scores`
    (DataFrame), `mismatches` (contract rows), `footprint` (per metric: Z, flagged, from_pct),
    `spatial` (per metric: Moran's I, p), `covariates` (per metric: the strongest), `flagged`
    (the drawpoints out of bounds) and the thresholds used."""
    scores = drawpoint_scores(bins)
    n_tests = max(1, len(scores))
    z_dp = float(stats.norm.isf(ALPHA / 2 / n_tests))
    n_dp = max(2, int(scores.groupby("metric").size().max())) if len(scores) else 2
    z_all = float(stats.t.isf(ALPHA / 2 / max(1, scores["metric"].nunique()), df=n_dp - 1))
    scores["flagged"] = np.abs(scores["Z"]) > z_dp
    rng = np.random.default_rng(seed)
    w = neighbours(drawpoints)
    cov = covariates(drawpoints, schedule)
    ids = list(drawpoints["id"])
    out: dict[str, Any] = {"thresholds": {"drawpoint_Z": z_dp, "footprint_Z": z_all, "alpha": ALPHA},
                           "footprint": {}, "spatial": {}, "covariates": {}, "mismatches": []}
    for metric, s in scores.groupby("metric"):
        s = s.set_index("drawpoint").reindex(ids)
        Z = s["Z"].to_numpy(float)
        fin = np.isfinite(Z)
        # a bias everywhere: the mean of the drawpoints' Z against their own scatter (a t-test:
        # neighbouring drawpoints share their flow, so Z is over-dispersed across the footprint)
        n_fin = int(fin.sum())
        sd = float(np.nanstd(Z, ddof=1)) if n_fin > 2 else 1.0
        z_fp = float(np.nanmean(Z) / (max(sd, 1.0) / np.sqrt(n_fin))) if n_fin else 0.0
        # from which bin on does the footprint's mean z keep one sign?
        per_bin = bins[bins["metric"] == metric].groupby("bin")["z"].mean().sort_index()
        sign = np.sign(z_fp)
        from_pct = None
        if len(per_bin) and sign != 0:
            same = (np.sign(per_bin.to_numpy()) == sign)[::-1]
            run = int(np.argmin(same)) if not same.all() else len(same)
            if run:
                from_pct = float(per_bin.index[len(per_bin) - run] * 10)
        out["footprint"][metric] = {"Z": z_fp, "flagged": bool(abs(z_fp) > z_all), "from_pct_column": from_pct}
        i0, p = morans_i(Z, w, rng)
        out["spatial"][metric] = {"morans_i": i0, "p_value": p}
        best = None
        for c in cov.columns:
            v = cov[c].reindex(ids).to_numpy(float)
            ok = fin & np.isfinite(v)
            if ok.sum() >= 5 and np.ptp(v[ok]) > 0 and np.ptp(Z[ok]) > 0:
                r = stats.spearmanr(v[ok], Z[ok])
                if best is None or abs(r.statistic) > abs(best["rho"]):
                    best = {"covariate": c, "rho": float(r.statistic), "p_value": float(r.pvalue)}
        out["covariates"][metric] = best
        flagged = s[s["flagged"].eq(True)]  # NaN (no bins) counts as not flagged
        for sgn in (1, -1):
            part = flagged[np.sign(flagged["Z"]) == sgn]
            if len(part):
                out["mismatches"].append({
                    "drawpoints": list(part.index), "shift_from": _int(part["shift_from"].min()),
                    "shift_to": _int(part["shift_to"].max()), "metric": f"{metric}_residual",
                    "value": float(part["resid"].mean()), "z": float(part["Z"].mean())})
        if out["footprint"][metric]["flagged"] and not len(flagged):
            b = bins[bins["metric"] == metric]
            out["mismatches"].append({"drawpoints": "all", "shift_from": int(b["shift_from"].min()),
                                      "shift_to": int(b["shift_to"].max()), "metric": f"{metric}_residual",
                                      "value": float(np.average(b["resid"], weights=b["n"])), "z": z_fp})
    out["scores"] = scores
    out["flagged"] = sorted(set(scores.loc[scores["flagged"], "drawpoint"]))
    out["out_of_bounds"] = bool(out["mismatches"])
    return out


def _int(v) -> int | None:
    return None if v is None or (isinstance(v, float) and not np.isfinite(v)) else int(v)
