"""Brow wear: a drawpoint's opening widens with the tonnes drawn through it.

The brow, the roof edge of the drawpoint on the production level, is eroded by the rock
flowing past it and by secondary blasting; the opening widens, and the draw reaches further
sideways (FlowSim: "changes from solid to granular may be used to simulate ... brow wear";
Laubscher (2000), *Block caving manual*: worn brows widen drawpoints and move their draw
zones; Castro & Paredes (2014) attribute part of early dilution at El Salvador to it).

Here, before each shift, a drawpoint in scope has the width

    w = min(w0 + rate x (cumulative tonnes drawn / 1000 t), max_width)

where w0 is its width in the drawpoints table (or `flow.drawpoint_width`). Its opening is
every cell of its extraction level whose centre lies within the square of side w (as in
`model.openings.square_cells`, never less than the opening as laid). Cells that join the opening and were `solid` (a pillar or brow
left in the block model) turn granular: the worn rock joins the flow with its own in-situ
identity. Each time an opening gains cells a `brow_worn` event records the new width (m).
Only the worn drawpoints change directly; neighbours feel it through their shared flow.
"""

from __future__ import annotations

import numpy as np

from caveflow.core.inputs.tables import first_shifts
from caveflow.core.model.grid import GRANULAR, SOLID
from caveflow.core.model.openings import opening_widths, square_cells, widens
from caveflow.core.plugin.hookspecs import hookimpl
from caveflow.core.plugin.rules import DiagnosisHints, Parameter, RuleSet
from caveflow.core.plugin.scope import nearest_drawpoints, scope_option


class BrowWear(RuleSet):
    """Openings widen with cumulative tonnes, up to a maximum width (worn brows)."""

    name = "brow_wear"
    summary = "a drawpoint's opening widens by `rate_m_per_kt` per kt drawn, up to `max_width_m`"
    source = ("Castro, Gonzalez & Arancibia (2009), J. SAIMM 109(7) (solid-to-granular cells); "
              "Laubscher (2000) Block caving manual, brow wear and drawpoint widening")
    parameters = (
        Parameter("rate_m_per_kt", "m/kt", default=0.05, lower=0.0, upper=100.0,
                  doc="widening of the opening per thousand tonnes drawn", fittable=True),
        Parameter("max_width_m", "m", default=9.0, lower=0.5, upper=60.0,
                  doc="largest width the opening reaches (the drift and pillar limit it)",
                  fittable=True),
    )
    options = (scope_option(),)
    # The diagnosis fits the rate and the cap (the cap sets the later, held-out shifts); the
    # scope is tried on the drawpoints located out of bounds and their neighbourhoods. An
    # opening gains a ring of cells each time w0 + rate x kt passes the next cell centre,
    # after tonnes that go as 1/rate, so the rate is searched on its logarithm. Its objective
    # is rough at the scale of its whole effect (a few drawpoints gaining a ring each, seen
    # through sparse samples), so a fit gets three times the evaluations.
    diagnosis = DiagnosisHints(parameters={"rate_m_per_kt": (0.2, 8.0), "max_width_m": (3.0, 12.0)},
                               log_scale=("rate_m_per_kt",), effort=3)

    @classmethod
    def conceal_at_random(cls, case, rng):
        """3-5 neighbouring drawpoints wearing at 1.5-4 m/kt to a width of 6-9 m."""
        dps = case.drawpoints
        chosen = nearest_drawpoints(dps, int(rng.integers(len(dps))), int(rng.integers(3, 6)))
        return {"rate_m_per_kt": round(float(rng.uniform(1.5, 4.0)), 2),
                "max_width_m": round(float(rng.uniform(6.0, 9.0)), 1), "scope": chosen}
    reads = ("state",)
    writes = ("state",)

    def replay_key(self, case, n_shifts):
        """None where no opening in scope can gain a cell in the shifts replayed: then the
        rule changes nothing. With the draw as scheduled a drawpoint draws at most its
        scheduled tonnes and half a cell more (what it owes carries over, and a cell is drawn
        while it owes half of one), so its width stays below w0 + rate x that / 1000 t; an
        opening gains a cell only when the square of that width takes a cell centre beyond
        the opening as laid. Otherwise the settings as given."""
        if case.config["draw_control"]["mode"] != "scheduled":
            return super().replay_key(case, n_shifts)
        dps = case.drawpoints
        schedule = case.schedule if n_shifts is None else first_shifts(case.schedule, n_shifts)
        tonnes = schedule.groupby("drawpoint")["tonnes"].sum()
        geom = case.block_model.geometry
        half_cell_t = 0.5 * float(np.max(case.block_model.mass))
        w0 = opening_widths(dps, case.config["flow"]["drawpoint_width"], geom.cell_size)
        cap = self["max_width_m"]
        for d in np.flatnonzero(self.settings["scope"].drawpoints_of(case, self.name)):
            drawn_t = float(tonnes.get(dps["id"].iloc[d], 0.0)) + half_cell_t
            widest = min(w0[d] + self["rate_m_per_kt"] * drawn_t / 1000.0, max(cap, w0[d]))
            if widens(geom, float(dps["x"].iloc[d]), float(dps["y"].iloc[d]), w0[d], widest):
                return super().replay_key(case, n_shifts)
        return None

    def setup(self, run) -> None:
        fp = run.footprint
        self.in_scope = self.settings["scope"].drawpoints(run, self.name)
        self.initial = fp.width.copy()
        self.laid = [o[o >= 0].copy() for o in fp.openings]  # the openings as laid
        geom = run.grid.geometry
        dx, dy, _ = geom.cell_size
        widest = max(self["max_width_m"], float(fp.width.max()))
        need = (int(np.ceil(widest / dx)) + 2) * (int(np.ceil(widest / dy)) + 2)
        if need > fp.openings.shape[1]:  # room for the widest opening, -1 padded
            grown = np.full((fp.n, need), -1, np.int64)
            grown[:, : fp.openings.shape[1]] = fp.openings
            fp.openings = grown
        dps = run.case.drawpoints
        self.x = dps["x"].to_numpy(float)
        self.y = dps["y"].to_numpy(float)
        # the width at which each opening next gains cells: only then is it recomputed
        self.next_change = np.array([self._next_change(geom, d, w) for d, w in enumerate(fp.width)])

    def _next_change(self, geom, d: int, width: float) -> float:
        """The smallest width above `width` at which drawpoint d's opening gains cells: where
        the square's half-side reaches the next cell centre along x or y."""
        steps = np.concatenate([2 * np.abs(geom.centres(0) - self.x[d]), 2 * np.abs(geom.centres(1) - self.y[d])])
        above = steps[steps > width + 1e-9]
        return float(above.min()) if len(above) else np.inf

    def before_shift(self, run, shift: int) -> None:
        fp = run.footprint
        grown = np.minimum(self.initial + self["rate_m_per_kt"] * run.cum_tonnes / 1000.0,
                           np.maximum(self["max_width_m"], self.initial))
        wider = self.in_scope & (grown > fp.width + 1e-9)
        fp.width[wider] = grown[wider]
        geom = run.grid.geometry
        for d in np.flatnonzero(wider & (grown >= self.next_change - 1e-9)):
            self.next_change[d] = self._next_change(geom, d, grown[d])
            # worn evenly on every side, and never smaller than the opening as laid
            square = square_cells(geom, float(self.x[d]), float(self.y[d]), grown[d], int(fp.level[d]))
            cells = np.union1d(self.laid[d], square)
            if len(cells) == (fp.openings[d] >= 0).sum():
                continue
            flat_state = run.grid.state.reshape(-1)
            worn = cells[flat_state[cells] == SOLID]
            flat_state[worn] = GRANULAR  # the brow rock joins the flow, as its own in-situ rock
            fp.openings[d, :] = -1
            fp.openings[d, : len(cells)] = cells
            run.add_event(d, "brow_worn", grown[d],
                          f"opening widened to {grown[d]:.1f} m ({len(cells)} cells) after "
                          f"{run.cum_tonnes[d]:.0f} t")


@hookimpl
def caveflow_rule_sets():
    return [BrowWear]
