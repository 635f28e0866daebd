"""Where on the footprint a rule acts: all drawpoints, a list of them, or a region in plan.

A rule that declares the `scope` option (`SCOPE_OPTION`) is given one of, in case.toml::

    scope = "all"                                   # the default
    scope = ["2912H", "2912F"]                      # these drawpoints (and their areas)
    scope = { polygon = [[0, 0], [60, 0], [60, 30], [0, 30]] }   # a region in plan, x y in m

`Scope.drawpoints(run)` gives a mask over the drawpoints (a drawpoint is in a polygon when its
centre is), `Scope.columns(run)` a mask over the grid's columns (a listed drawpoint brings its
area of influence; a polygon the columns whose centres it holds). Drawpoint names are checked
against the case when the rule is set up: an unknown one is a `CaseError` naming the key.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import CaseError
from .rules import Option

if TYPE_CHECKING:  # pragma: no cover
    from .context import RunContext


def points_in_polygon(x: np.ndarray, y: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd rule: True where (x, y) lies inside the closed `polygon` ((m, 2) vertices)."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    inside = np.zeros(np.broadcast(x, y).shape, bool)
    px, py = polygon[:, 0], polygon[:, 1]
    qx, qy = np.roll(px, -1), np.roll(py, -1)
    for ax, ay, bx, by in zip(px, py, qx, qy, strict=True):
        crosses = (ay > y) != (by > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = ax + (y - ay) * (bx - ax) / (by - ay)
        inside ^= crosses & (x < xc)
    return inside


@dataclass(frozen=True)
class Scope:
    """A parsed scope: `kind` is "all", "drawpoints" (with `names`) or "polygon" (`polygon`)."""

    kind: str
    names: tuple[str, ...] = ()
    polygon: np.ndarray | None = None

    @classmethod
    def parse(cls, value: Any) -> Scope:
        if value is None or value == "all":
            return cls("all")
        if isinstance(value, str):
            raise ValueError(f"scope must be \"all\", a list of drawpoints or {{polygon = [[x, y], ...]}}, "
                             f"got {value!r}")
        if isinstance(value, list | tuple):
            if not value or not all(isinstance(v, str) for v in value):
                raise ValueError("a scope list must name at least one drawpoint, as strings")
            return cls("drawpoints", tuple(value))
        if isinstance(value, dict):
            if set(value) == {"drawpoints"}:
                return cls.parse(list(value["drawpoints"]))
            if set(value) == {"polygon"}:
                try:
                    poly = np.asarray(value["polygon"], float)
                except (TypeError, ValueError) as exc:
                    raise ValueError("polygon must be a list of [x, y] pairs in metres") from exc
                if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3 or not np.isfinite(poly).all():
                    raise ValueError("polygon must be at least three finite [x, y] pairs in metres")
                return cls("polygon", polygon=poly)
        raise ValueError(f"scope must be \"all\", a list of drawpoints or {{polygon = [[x, y], ...]}}, "
                         f"got {value!r}")

    def describe(self) -> str:
        if self.kind == "all":
            return "all drawpoints"
        if self.kind == "drawpoints":
            return "drawpoints " + ", ".join(self.names)
        return f"polygon of {len(self.polygon)} vertices"

    def drawpoints(self, run: RunContext, rule: str = "") -> np.ndarray:
        """Mask over the run's drawpoints (index-aligned with `run.footprint.ids`)."""
        return self.drawpoints_of(run.case, rule)

    def drawpoints_of(self, case, rule: str = "") -> np.ndarray:
        """Mask over `case`'s drawpoints, in the order of its drawpoints table (a run's
        footprint keeps that order)."""
        dps = case.drawpoints
        ids = [str(i) for i in dps["id"]]
        if self.kind == "all":
            return np.ones(len(ids), bool)
        if self.kind == "drawpoints":
            unknown = sorted(set(self.names) - set(ids))
            if unknown:
                raise CaseError(case.path, f"rule '{rule}': scope names unknown drawpoint(s) {unknown}",
                                column=f"rules.{rule}.scope")
            return np.isin(np.array(ids, dtype=object), np.array(self.names, dtype=object))
        return points_in_polygon(dps["x"].to_numpy(float), dps["y"].to_numpy(float), self.polygon)

    def columns(self, run: RunContext, rule: str = "") -> np.ndarray:
        """Mask over the grid's columns, shape (nx, ny)."""
        geom = run.grid.geometry
        nx, ny, _ = geom.shape
        if self.kind == "all":
            return np.ones((nx, ny), bool)
        if self.kind == "drawpoints":
            chosen = np.flatnonzero(self.drawpoints(run, rule))
            return np.isin(run.footprint.influence, chosen)
        X, Y = np.meshgrid(geom.centres(0), geom.centres(1), indexing="ij")
        return points_in_polygon(X, Y, self.polygon)


SCOPE_DOC = 'where the rule acts: "all", a list of drawpoint ids, or {polygon = [[x, y], ...]} (m)'


def scope_option(default: Any = "all") -> Option:
    """The declared `scope` option of a rule set."""
    return Option("scope", default, SCOPE_DOC, Scope.parse)


def drawpoint_distances(drawpoints) -> np.ndarray:
    """Distances in plan (m) between the drawpoints of a drawpoints table (n x n), infinite on
    the diagonal."""
    xy = drawpoints[["x", "y"]].to_numpy(float)
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    return d


def drawpoint_spacing(drawpoints) -> float:
    """The drawpoints' spacing (m): the median distance from each to its nearest; 0 for one."""
    if len(drawpoints) < 2:
        return 0.0
    return float(np.median(drawpoint_distances(drawpoints).min(axis=1)))


def nearest_drawpoints(drawpoints, index: int, size: int) -> list[str]:
    """The drawpoint at row `index` of the drawpoints table and its `size` - 1 nearest in plan
    (ids, sorted): a neighbourhood to scope a rule on."""
    xy = drawpoints[["x", "y"]].to_numpy(float)
    near = np.argsort(np.hypot(*(xy - xy[index]).T), kind="stable")[:size]
    return sorted(str(drawpoints["id"].iloc[i]) for i in near)
