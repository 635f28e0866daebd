"""Which fitted parameters the replays actually fix: a parameter that never acted.

A fit reports a value for every parameter it searched, but some only act under conditions
the replayed draw never meets. Brow wear's width cap (`max_width_m`) limits an opening only
once w0 + rate x kt drawn reaches it; at a low fitted wear rate no opening gets there in the
whole schedule, and any cap above the widest opening replays exactly alike. Blind brow-wear
seed 12 (README, Diagnose) was fitted at 2.58 m/kt and a cap of 9.37 m: at that rate no
opening reached the ring of cells at 7 m, so the replays with the truth's 6.6 m were the
same to the bit. A planner reading "9.37 m" would take it for a measurement; it is only the
search's stopping point.

The test (`never_acted`): the selected model is replayed with one fitted parameter moved to
an end of its search range, the others as fitted, on the same seeds (common random numbers:
the realisations are paired, so a parameter with no effect gives the same draw table to
the bit). Where the draw tables are identical, the parameter did not act between its fitted
value and that end: the recordings bound it only on the other side, and the report says so
rather than quoting the value as fitted. The converse does not hold: a parameter that acted
may still be poorly fixed (see the candidates' evidence).
"""

from __future__ import annotations

from typing import Any

from .calibrate import FitParameter, overrides_for
from .ensemble import Ensemble, run_ensembles
from .executor import Executor


def same_replays(a: Ensemble, b: Ensemble) -> bool:
    """True if every realisation of `a` drew exactly what the same realisation of `b` drew
    (the per-shift draw tables equal, value for value), over the realisations both have."""
    k = min(a.k, b.k)
    return k > 0 and all(x.draw.equals(y.draw) for x, y in zip(a.results[:k], b.results[:k], strict=True))


BISECTIONS = 4  # halvings of the interval between the fitted value and an end where the replays differ


def never_acted(case_path: str, seed: int, realisations: int, executor: Executor, fixed: tuple[str, ...],
                params: list[FitParameter], values: list[float],
                reference: Ensemble) -> tuple[dict[str, dict[str, Any]], int]:
    """The fitted `params` (at `values`, with the option overrides `fixed`) that did not act
    towards an end of their search range, and the replays run. `reference` is the fitted
    model replayed in full on the case seed `seed` (its first `realisations` are compared).

    Each parameter is replayed at each end of its range not at its fitted value
    (`realisations` replays an end). Where exactly one end replays like the fitted model, the
    edge of the stretch that replays alike is found by `BISECTIONS` halvings (on the
    parameter's search scale) of the interval from the fitted value to the other end, all
    parameters' together: this takes the replays to change once between them, at a
    threshold, as a cap's do (an opening gains its next ring or not). Returns {key:
    {"fitted": value, "same_at": [the ends that replay alike], "same_over": [low, high], the
    stretch found to replay alike}} for the parameters with such an end."""
    def conf(i: int, v: float) -> tuple[str, ...]:
        moved = list(values)
        moved[i] = float(round(v)) if params[i].integer else v
        return tuple(fixed) + overrides_for(params, moved)

    ref = Ensemble(reference.case_path, reference.overrides, reference.results[:realisations])
    runs = 0

    def alike(confs: list[tuple[str, ...]]) -> list[bool]:
        nonlocal runs
        runs += realisations * len(confs)
        return [same_replays(e, ref) for e in run_ensembles(case_path, seed, realisations, confs, executor)] \
            if confs else []

    ends = [(i, end) for i, p in enumerate(params) for end in (p.lower, p.upper)
            if abs(end - values[i]) > 1e-9 * max(1.0, abs(end))]
    out: dict[str, dict[str, Any]] = {}
    differs: dict[int, float] = {}
    for (i, end), same in zip(ends, alike([conf(i, end) for i, end in ends]), strict=True):
        if same:
            out.setdefault(params[i].key, {"fitted": values[i], "same_at": []})["same_at"].append(end)
        else:
            differs[i] = end
    # the edge of the stretch that replays alike, between the fitted value and the end that differs
    edges = {i: [params[i].to_unit(values[i]), params[i].to_unit(differs[i])] for i in differs
             if params[i].key in out}
    for _ in range(BISECTIONS if edges else 0):
        mids = {i: params[i].from_unit((same + diff) / 2) for i, (same, diff) in edges.items()}
        for (i, mid), same in zip(mids.items(), alike([conf(i, m) for i, m in mids.items()]), strict=True):
            edges[i][0 if same else 1] = params[i].to_unit(mid)
    for i, p in enumerate(params):
        if p.key in out:
            lo_hi = out[p.key]["same_at"] + ([p.from_unit(edges[i][0])] if i in edges else [])
            out[p.key]["same_over"] = [min(lo_hi), max(lo_hi)]
    return out, runs


def describe(key: str, finding: dict[str, Any]) -> str:
    """A sentence for the report: what the recordings do and do not say of the parameter."""
    name = key.split(".")[-1]
    fitted, ends = finding["fitted"], sorted(finding["same_at"])
    if len(ends) == 2:
        return (f"{name} = {fitted:g} did not act: with it at {ends[0]:g} or at {ends[1]:g} (the ends of its search "
                f"range) the replays are the same to the bit, so the recordings do not fix it at all")
    lo, hi = finding["same_over"]
    side = "above" if ends[0] > fitted else "below"
    return (f"{name} = {fitted:g} did not act: the replays are the same to the bit with it anywhere from {lo:g} to "
            f"{hi:g} (tested at that stretch's ends and by halving), so the recordings do not fix it {side} "
            f"{lo if side == 'above' else hi:g}; {fitted:g} is where the search stopped, not a measurement")


def parameters_text(parameters: dict[str, float], quiet: dict[str, Any], sep: str = "=") -> str:
    """Fitted parameters as `name=value, ...`, those in `quiet` (`never_acted`) marked."""
    return ", ".join(f"{k.split('.')[-1]}{sep}{v:g}" + (" (did not act)" if k in quiet else "")
                     for k, v in parameters.items())
