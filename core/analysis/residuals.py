"""Residuals of recordings against an ensemble, binned and scaled: what the diagnosis reads.

Metrics: grade, dilution % and, when the recordings report them, the tonnes drawn.

Shift-level values of a cellular automaton are very noisy (a few cells per drawpoint per
shift), so residuals (measured minus ensemble mean) are averaged per drawpoint over bins of
the column drawn (`BIN_PCT` % of the ore column each, docs/diagnosis.md), and each bin mean is
divided by its standard error under the hypothesis that the model is right, from two parts:

* the model's own randomness: the mine is one more realisation, so a bin mean of (measured -
  ensemble mean) varies as much as one realisation's bin mean about the others', times
  (1 + 1/K). That is measured from the K realisations themselves (each against the mean of
  the others, leave-one-out), at the recorded shifts, so the autocorrelation of the walk from
  shift to shift is in it; it is pooled over drawpoints per bin, half and half with the
  drawpoint's own estimate (K is small);
* measurement noise, per recorded value: the part of the shift-to-shift variance of the
  recorded residuals that the realisations do not have (successive differences, Rice's
  estimator), and at least the mean square residual of the rows where every realisation
  gives exactly 0 (`_certain_zero`: a rounded reading is mostly the same from shift to
  shift, and Rice's estimate misses it), so the diagnosis needs no noise figure from the
  user.

z = bin mean / sqrt(var_model (1 + 1/K) + var_noise / n) is then close to standard normal
where the model is right (implausibility in the sense of history matching: Vernon,
Goldstein & Bower 2010). Bins are assigned from one reference ensemble (the baseline) and
kept for every other configuration, so chi-squares of configurations are comparable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from .ensemble import Ensemble

BIN_PCT = 10.0
# what is compared: grade, dilution %, and the reported tonnes (a model that cannot draw what
# the mine drew, e.g. hung up under a lagging cave back, must not gain by the rows it loses)
METRICS = {"grade": "grade", "dilution": "dilution_pct", "tonnes": "tonnes"}
MAX_GAP_SHIFTS = 3  # successive recorded shifts of a drawpoint this close count as a pair
MIN_CERTAIN_ROWS = 30  # rows where the model is sure of 0 needed to measure the reading's error there


@dataclass
class Binned:
    """Per (metric, drawpoint, bin): `n` rows, `shift_from`/`shift_to`, `pct` (mid % of
    column), `resid` (mean measured - simulated), `var_model`, `sigma`, `z`."""

    bins: pd.DataFrame
    noise_var: dict[str, float]
    k: int
    floor: dict[str, float]  # the least model variance of a bin, per metric
    def chi2(self) -> float:
        return float((self.bins["z"] ** 2).sum())


def row_values(ensemble: Ensemble, recorded: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """Per metric: the recorded rows with the measured value `m`, each realisation's value
    (columns r0..r{K-1}, NaN where it did not draw that shift) and `pct` (ensemble-mean % of
    column)."""
    long = ensemble.long()
    idx = ["shift", "drawpoint"]
    pct = long.groupby(idx)["pct_column"].mean().rename("pct")
    out = {}
    for metric, col in METRICS.items():
        if col not in recorded:
            continue
        wide = long.set_index(idx + ["realisation"])[col].unstack("realisation")
        wide.columns = [f"r{int(c)}" for c in wide.columns]
        rec = recorded[idx + [col]].dropna().rename(columns={col: "m"})
        # index reset between the merges: a merge on the right's index may hand its index on
        # (it does when no row matches, e.g. a metric never measured on the held-out shifts)
        rows = rec.merge(wide, left_on=idx, right_index=True, how="inner").reset_index(drop=True)
        rows = rows.merge(pct, left_on=idx, right_index=True)
        out[metric] = rows.reset_index(drop=True)
    return out


def _rice(values: pd.DataFrame, column: str) -> float:
    """Half the mean squared difference of `column` between successive recorded shifts of a
    drawpoint at most MAX_GAP_SHIFTS apart (Rice 1984): the short-range variance."""
    v = values.sort_values(["drawpoint", "shift"])
    same = (v["drawpoint"].to_numpy()[1:] == v["drawpoint"].to_numpy()[:-1]) & \
           (np.diff(v["shift"].to_numpy()) <= MAX_GAP_SHIFTS)
    d = np.diff(v[column].to_numpy(float))[same]
    d = d[np.isfinite(d)]
    return float(np.mean(d ** 2) / 2) if len(d) > 10 else float("nan")


def _certain_zero(e: np.ndarray, real: np.ndarray) -> float:
    """The mean square residual `e` over the rows where every realisation (columns of
    `real`) gives exactly 0, if there are at least MIN_CERTAIN_ROWS (else 0): there the model
    is sure, and what is left is the reading's error, its bias included. A dilution read by
    eye and rounded to 5 % is mostly equal from one shift to the next, so Rice's estimate of
    its noise can come out 0, and a bin of readings where the model says 0 % (some of them
    read 5) would be scored as if exact, naming a mechanism on pure noise. Rows where the
    realisations agree on another value are not used: there they agree by chance (their
    mean square is the model's own spread). The estimate errs high where the mine's
    dilution entered before every realisation's (docs/notes/diagnosis.md)."""
    zero = (np.nanmax(real, axis=1) == 0) & (np.nanmin(real, axis=1) == 0)
    return float(np.mean(e[zero] ** 2)) if zero.sum() >= MIN_CERTAIN_ROWS else 0.0


def assign_bins(rows: dict[str, pd.DataFrame]) -> dict[str, pd.DataFrame]:
    """The bin of every recorded row (from its % of column): the reference binning."""
    return {m: r[["shift", "drawpoint"]].assign(bin=np.floor(r["pct"].to_numpy() / BIN_PCT).astype(int))
            for m, r in rows.items()}


def bin_residuals(ensemble: Ensemble, recorded: pd.DataFrame, reference: dict[str, pd.DataFrame] | None = None,
                  scale: Binned | None = None
                  ) -> tuple[Binned, dict[str, pd.DataFrame]]:
    """Binned, scaled residuals of `recorded` against `ensemble` (module docstring).

    `reference`: the bins of each recorded row (`assign_bins`; default: from this ensemble).
    `scale`: take var_model and the noise from this result instead (so that candidates are
    judged on the baseline's scale). Returns (binned, reference)."""
    rows = row_values(ensemble, recorded)
    if reference is None:
        reference = assign_bins(rows)
    k = ensemble.k
    frames, noise = [], {}
    for metric, r in rows.items():
        r = r.merge(reference[metric], on=["shift", "drawpoint"], how="inner")
        real = r[[c for c in r.columns if c.startswith("r") and c[1:].isdigit()]].to_numpy(float)
        present = np.isfinite(real).sum(axis=1)
        keep = present >= 2
        r, real, present = r[keep].reset_index(drop=True), real[keep], present[keep]
        mean = np.nanmean(real, axis=1)
        r["e"] = r["m"].to_numpy(float) - mean
        dev = real - mean[:, None]
        loo = dev * (present / (present - 1))[:, None]  # each against the others' mean
        for c in range(real.shape[1]):
            r[f"u{c}"] = loo[:, c]
        if scale is None:
            # measurement noise: the recorded residuals' short-range variance beyond the model's
            # (none where too few successive shifts are recorded: `_rice` is then NaN)
            rices = [v for v in (_rice(r.assign(_u=dev[:, c]), "_u") for c in range(real.shape[1])) if np.isfinite(v)]
            u_rice = float(np.mean(rices)) if rices else np.nan
            model_short = u_rice * (1 + 1 / k) / max(1e-9, 1 - 1 / k)
            noise[metric] = float(max(0.0, _rice(r, "e") - model_short)) if np.isfinite(u_rice) else 0.0
            # and at least the reading's error where the model is sure of 0 (`_certain_zero`)
            noise[metric] = max(noise[metric], _certain_zero(r["e"].to_numpy(float), real))
        g = r.groupby(["drawpoint", "bin"])
        b = g.agg(n=("e", "size"), shift_from=("shift", "min"), shift_to=("shift", "max"), resid=("e", "mean"))
        loo_means = g[[f"u{c}" for c in range(real.shape[1])]].mean().to_numpy(float)
        own = np.nanmean(loo_means ** 2, axis=1) * (k - 1) / k
        b["var_own"] = own
        b = b.reset_index()
        b["metric"] = metric
        frames.append(b)
    bins = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(
        columns=["metric", "drawpoint", "bin", "n", "shift_from", "shift_to", "resid", "var_own"])
    bins["pct"] = (bins["bin"] + 0.5) * BIN_PCT
    if scale is not None:
        ref = scale.bins.set_index(["metric", "drawpoint", "bin"])[["var_model"]]
        bins = bins.join(ref, on=["metric", "drawpoint", "bin"])
        pooled = scale.bins.groupby(["metric"])["var_model"].median()
        bins["var_model"] = bins["var_model"].fillna(bins["metric"].map(pooled))
        noise = dict(scale.noise_var)
    else:
        pooled = bins.groupby(["metric", "bin"])["var_own"].transform("median")
        bins["var_model"] = 0.5 * bins["var_own"].fillna(pooled) + 0.5 * pooled
    # a floor under the model variance: a twentieth of the median bin's (where all K
    # realisations agree, K is too few to say the model has no spread there)
    # (or, for a metric the model hardly varies, as tonnes drawn to schedule, the square of
    # 2 % of its mean level)
    level = {m: float(np.nanmean(np.abs(rows[m]["m"]))) for m in rows if len(rows[m])}
    ref_floor = scale.floor if scale is not None else {
        m: max(float(np.nanmedian(v)) * 0.05, (0.02 * level.get(m, 0.0)) ** 2, 1e-12)
        for m, v in bins.groupby("metric")["var_model"]}
    var = np.maximum(bins["var_model"], bins["metric"].map(ref_floor).fillna(1e-12)) * (1 + 1 / k) \
        + bins["metric"].map(noise).fillna(0.0) / bins["n"]
    bins["sigma"] = np.sqrt(var)
    bins["z"] = bins["resid"] / bins["sigma"]
    return Binned(bins.drop(columns=["var_own"]), noise, k, dict(ref_floor)), reference


class Deviance:
    """The chi-square of ensembles against fixed recorded rows, on fixed bins and a fixed
    scale: `Deviance(recorded, reference, scale)(e)` equals
    `bin_residuals(e, recorded, reference, scale)[0].chi2()`.

    The diagnosis scores a hundred or more candidate ensembles against the same rows; this
    does the joins and the grouping once, here, and each ensemble costs one array look-up
    per realisation and a few `bincount`s (in the fast confusion test the pandas version
    took as long as the replays)."""

    def __init__(self, recorded: pd.DataFrame, reference: dict[str, pd.DataFrame], scale: Binned):
        idx = ["shift", "drawpoint"]
        self.drawpoints = pd.Index(pd.unique(recorded["drawpoint"].astype(str)))
        self.n_dp = max(1, len(self.drawpoints))
        self.parts = []  # per metric: (metric, column, keys, m, group, var_fixed, noise)
        for metric, col in METRICS.items():
            if col not in recorded or metric not in reference:
                continue
            rec = recorded[idx + [col]].dropna()
            ref = reference[metric]
            if rec.duplicated(idx).any() or ref.duplicated(idx).any():
                raise ValueError("Deviance: recorded rows repeat a (shift, drawpoint)")
            r = rec.merge(ref, on=idx, how="inner")
            keys = self._keys(r["shift"].to_numpy(np.int64), r["drawpoint"])
            groups = r.groupby(["drawpoint", "bin"], sort=False).ngroup().to_numpy()
            first = r.groupby(["drawpoint", "bin"], sort=False).head(1)[["drawpoint", "bin"]]
            # var_model per group from the scale, else its median (bin_residuals' scaled branch)
            sb = scale.bins[scale.bins["metric"] == metric]
            var = first.merge(sb[["drawpoint", "bin", "var_model"]], on=["drawpoint", "bin"], how="left")["var_model"]
            var = var.fillna(sb["var_model"].median() if len(sb) else np.nan).to_numpy(float)
            var = np.maximum(var, scale.floor.get(metric, 1e-12))
            self.parts.append((metric, col, keys, r[col].to_numpy(float), groups, var, float(scale.noise_var.get(metric, 0.0))))

    def _keys(self, shift: np.ndarray, drawpoint: pd.Series) -> np.ndarray:
        code = self.drawpoints.get_indexer(drawpoint.astype(str))
        return np.where(code >= 0, shift * self.n_dp + code, -1)

    def __call__(self, ensemble: Ensemble) -> float:
        return float(sum(self.by_metric(ensemble).values()))

    def by_metric(self, ensemble: Ensemble) -> dict[str, float]:
        """The chi-square of each metric's bins (grade, dilution, tonnes): their sum is the
        deviance."""
        return self.score(self.values(ensemble))

    def values(self, ensemble: Ensemble) -> list[np.ndarray]:
        """Per metric (in `parts` order), each realisation's value at each recorded row it
        drew, (k, rows), NaN where it did not: what `score` needs of an ensemble, so a
        bootstrap over its realisations looks up the draw tables once."""
        draws = [res.draw for res in ensemble.results]
        draw_keys = [self._keys(d["shift"].to_numpy(np.int64), d["drawpoint"]) for d in draws]
        size = 1 + max([int(p[2].max(initial=-1)) for p in self.parts] + [int(dk.max(initial=-1)) for dk in draw_keys])
        # per realisation, the row of its draw table that holds each recorded key (-1: none)
        rows_of = []
        for dk in draw_keys:
            row_at = np.full(size, -1, np.int64)
            ok = dk >= 0
            row_at[dk[ok]] = np.flatnonzero(ok)
            rows_of.append(row_at)
        out = []
        for _metric, col, keys, *_ in self.parts:
            real = np.full((len(draws), len(keys)), np.nan)
            for i, (d, row_at) in enumerate(zip(draws, rows_of, strict=True)):
                rows = row_at[keys]
                drawn = rows >= 0
                real[i, drawn] = d[col].to_numpy(float)[rows[drawn]]
            out.append(real)
        return out

    def score(self, values: list[np.ndarray], pick: np.ndarray | None = None) -> dict[str, float]:
        """`by_metric` from `values`; with `pick`, of the ensemble of those realisations
        (indices, repeats allowed: a bootstrap resample), as if it had been built of them."""
        out = {}
        for (metric, _col, _keys, m, groups, var, noise), real in zip(self.parts, values, strict=True):
            out[metric] = _chi2(m, real if pick is None else real[pick], groups, var, noise)
        return out

    def held_out_power(self, baseline: Ensemble, model: Ensemble, min_gain: float) -> float:
        """How often these rows could confirm `model` against `baseline` if `model` were right:
        the share of `model`'s realisations on which, each taken as the recordings (its values
        at the recorded rows it drew), `model`'s other realisations score a deviance lower than
        `baseline`'s other realisations by more than `min_gain`, on these bins and this scale.
        Near 0 where the two predict nearly the same values on these rows: then no recordings
        there could tell them apart (docs/diagnosis.md, the held-out check). The two ensembles
        share their random streams realisation by realisation (common random numbers), so the
        baseline's realisation of the same stream is left out with the model's: it would
        stand closer to the stand-in recordings than any mine's baseline replay does."""
        vb, vm = self.values(baseline), self.values(model)
        k = min(vm[0].shape[0], vb[0].shape[0]) if vm else 0
        if k < 3:
            return float("nan")
        wins = 0
        for r in range(k):
            others = np.arange(k) != r
            gain = 0.0
            for (_metric, _col, _keys, _m, groups, var, noise), b, a in zip(self.parts, vb, vm, strict=True):
                y = a[r]
                gain += _chi2(y, b[:k][others], groups, var, noise) - _chi2(y, a[:k][others], groups, var, noise)
            wins += gain > min_gain
        return wins / k


def _chi2(m: np.ndarray, real: np.ndarray, groups: np.ndarray, var: np.ndarray, noise: float) -> float:
    """The chi-square of measured values `m` (NaN: not measured) against the realisations
    `real` (k, rows; NaN where one did not draw) over the bins `groups` of the rows, with the
    bins' model variance `var` and the measurement noise `noise` (Deviance's scale): rows
    two or more realisations drew count."""
    k = real.shape[0]
    finite = np.isfinite(real)
    present = finite.sum(axis=0)
    keep = (present >= 2) & np.isfinite(m)
    mean = np.where(finite, real, 0.0).sum(axis=0)[keep] / present[keep]
    e = m[keep] - mean
    g = groups[keep]
    n = np.bincount(g, minlength=len(var))
    s = np.bincount(g, weights=e, minlength=len(var))
    used = n > 0
    resid = s[used] / n[used]
    sigma2 = var[used] * (1 + 1 / k) + noise / n[used]
    return float(np.sum(resid ** 2 / sigma2))
