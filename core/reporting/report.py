"""Self-contained HTML reports: plots as embedded PNGs (matplotlib), tables, no other files.

One page opens in any browser, offline, and can be mailed as it is. Styling is shared by every
command that writes a report (`STYLE`, `figure`).
"""

from __future__ import annotations

import base64
import html
import io
from typing import Any

import numpy as np
import pandas as pd

STYLE = """body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1100px;color:#222}
h1{font-size:1.5em}h2{font-size:1.2em;margin-top:2em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;font-size:.85em;margin:.5em 0}td,th{border:1px solid #ddd;padding:2px 6px;
text-align:right}th{background:#f3f3f3}td:first-child{text-align:left}img{max-width:100%}
.note{color:#555;font-size:.9em}"""
MEASURED = "#c0392b"
SIMULATED = "#1f5f99"


def figure(width: float, height: float):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 8, "axes.spines.top": False, "axes.spines.right": False})
    return plt.figure(figsize=(width, height), dpi=110)


def png(fig) -> str:
    """An <img> holding the figure as a base64 PNG; the figure is closed."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    return _img(buf.getvalue())


def _img(data: bytes) -> str:
    return f'<img alt="plot" src="data:image/png;base64,{base64.b64encode(data).decode()}">'


def png_file(path) -> str:
    """An <img> holding a PNG already written (a chart saved beside the report), base64."""
    with open(path, "rb") as fh:
        return _img(fh.read())


def table_html(df: pd.DataFrame, digits: int = 2) -> str:
    def cell(v: Any) -> str:
        if isinstance(v, (float, np.floating)):
            return "-" if not np.isfinite(v) else f"{v:.{digits}f}"
        return html.escape(str(v))

    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
    body = "".join("<tr>" + "".join(f"<td>{cell(v)}</td>" for v in row) + "</tr>" for row in df.itertuples(index=False))
    return f"<table><tr>{head}</tr>{body}</table>"


def series_grid(aligned: pd.DataFrame, summary: pd.DataFrame, column: str, measured: str, label: str,
                drawpoints: list[str], band: tuple[int, int]) -> str:
    """Small multiples: per drawpoint, the ensemble mean of `column` over shifts with its band,
    and the recorded values as points."""
    n = len(drawpoints)
    cols = min(6, max(1, n))
    rows = int(np.ceil(n / cols))
    fig = figure(1.9 * cols, 1.45 * rows + 0.3)
    lo, hi = band
    sim = summary.set_index("drawpoint")
    rec = aligned.set_index("drawpoint")
    for p, dp in enumerate(drawpoints):
        ax = fig.add_subplot(rows, cols, p + 1)
        if dp in sim.index:
            s = sim.loc[[dp]].sort_values("shift")
            ax.fill_between(s["shift"], s[f"{column}_p{lo}"], s[f"{column}_p{hi}"], color=SIMULATED, alpha=0.2, lw=0)
            ax.plot(s["shift"], s[column], color=SIMULATED, lw=0.8)
        if dp in rec.index and measured in rec:
            r = rec.loc[[dp]]
            ax.plot(r["shift"], r[measured], ".", color=MEASURED, ms=2)
        ax.set_title(dp, fontsize=7, pad=2)
        ax.tick_params(labelsize=6, length=2)
    fig.suptitle(f"{label}: simulated ensemble mean and {lo}-{hi} % band (blue), measured (red)", fontsize=8)
    fig.tight_layout()
    return png(fig)


def ped_scatter(ped: pd.DataFrame) -> str:
    fig = figure(3.6, 3.4)
    ax = fig.add_subplot(1, 1, 1)
    both = ped.dropna(subset=["ped_observed", "ped_simulated"])
    top = float(np.nanmax([both["ped_observed"].max(), both["ped_simulated"].max(), 1.0])) * 1.05 if len(both) else 100
    ax.plot([0, top], [0, top], color="#888", lw=0.8, label="1:1")
    ax.plot(both["ped_observed"], both["ped_simulated"], "o", color=SIMULATED, ms=3.5)
    ax.set_xlabel("observed PED (% of column)")
    ax.set_ylabel("simulated PED (% of column)")
    ax.set_xlim(0, top)
    ax.set_ylim(0, top)
    ax.legend(frameon=False)
    return png(fig)


MAX_LABELS = 100  # drawpoints named on a footprint map; beyond, only those that stand out


def labelled(values: np.ndarray, sequential: bool, most: int = MAX_LABELS, extremes: int = 12) -> np.ndarray:
    """Which drawpoints a footprint map names: all of them up to `most`; on a larger
    footprint, where names at a readable size would cover one another (and laying each out
    is most of the map's rendering), the `extremes` that stand out: furthest from zero on a
    diverging scale, the highest and lowest halves of them on a sequential one."""
    n = len(values)
    if n <= most:
        return np.ones(n, bool)
    finite = np.flatnonzero(np.isfinite(values))
    keep = np.zeros(n, bool)
    if sequential:
        order = finite[np.argsort(values[finite], kind="stable")]
        keep[order[:extremes // 2]] = True
        keep[order[len(order) - extremes // 2:]] = True
    else:
        keep[finite[np.argsort(-np.abs(values[finite]), kind="stable")[:extremes]]] = True
    return keep


def footprint_map(per_dp: pd.DataFrame, drawpoints: pd.DataFrame, column: str, label: str,
                  limit: float | None = None, sequential: bool = False) -> str:
    """Drawpoints in plan coloured by `column` on a diverging scale from -`limit` to `limit`
    (default: the largest magnitude shown; give one limit to maps that are to be compared),
    or with `sequential` from the least value to the largest (PED, height of draw); drawpoints
    with no value are grey. Named: every drawpoint, or on a footprint of more than
    `MAX_LABELS` those that stand out (`labelled`), as the map's corner says."""
    fig = figure(4.6, 3.6)
    ax = fig.add_subplot(1, 1, 1)
    d = drawpoints.set_index("id").join(per_dp.set_index("drawpoint")[[column]])
    v = d[column].to_numpy(float)
    ax.scatter(d["x"], d["y"], s=14, color="#ddd")
    if sequential:
        finite = v[np.isfinite(v)]
        lo, hi = (float(finite.min()), float(finite.max())) if len(finite) else (0.0, 1.0)
        hi = hi if hi > lo else lo + 1.0
        sc = ax.scatter(d["x"], d["y"], c=v, cmap="viridis", vmin=lo, vmax=hi, s=60, edgecolor="#444", lw=0.3,
                        plotnonfinite=False)
    else:
        lim = limit if limit is not None else (float(np.nanmax(np.abs(v))) if np.isfinite(v).any() else 1.0)
        lim = lim if lim > 0 else 1.0
        sc = ax.scatter(d["x"], d["y"], c=v, cmap="RdBu_r", vmin=-lim, vmax=lim, s=60, edgecolor="#444", lw=0.3)
    named = labelled(v, sequential)
    for name, x, y in zip(d.index[named], d["x"].to_numpy(float)[named], d["y"].to_numpy(float)[named], strict=True):
        ax.annotate(str(name), (x, y), fontsize=5, ha="center", va="bottom", xytext=(0, 4), textcoords="offset points")
    if not named.all():
        which = "highest and lowest" if sequential else "furthest from zero"
        ax.set_title(f"named: the {int(named.sum())} {which} of {len(v)}", fontsize=6, loc="left", color="#444")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.colorbar(sc, ax=ax, label=label, shrink=0.8)
    return png(fig)


def page(title: str, sections: list[tuple[str, str]], intro: str = "") -> str:
    body = "".join(f"<h2>{html.escape(h)}</h2>{content}" for h, content in sections)
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{STYLE}</style></head><body><h1>{html.escape(title)}</h1>{intro}{body}</body></html>")
