"""How far the replays fix each fitted parameter: the stretch of values that replay alike.

A fit reports one value for every parameter it searched, but the replays may not tell that
value from its neighbours. Brow wear's width cap (`max_width_m`) limits an opening only once
w0 + rate x kt drawn reaches it, and then only through the ring of cells it lets the opening
gain: on 1 m cells a 2 m opening gains rings at 3, 5, 7 and 9 m, so every cap between two
rings replays alike, and at a low fitted wear rate no opening reaches the cap at all, so
every cap above the widest opening replays alike. A fit at a low rate that reports a cap
of, say, 9.4 m when no opening got past 7 m replays exactly as any cap from 5 m up: a
planner reading "9.4 m" would take it for a measurement; it is where the search stopped.

The test (`unfixed`): the selected model is replayed with one fitted parameter moved to an
end of its search range, the others as fitted, on the same seeds (common random numbers:
the realisations are paired, so a change with no effect gives the same draw table to the
bit). Where one end replays alike, the edge of the stretch that does is found by halving
towards the other end; where both do, the parameter did not act at all. The report then
gives the stretch, not the value alone. The converse does not hold: a parameter whose
replays change may still be poorly fixed by noisy recordings (see the candidates' evidence).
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


def unfixed(case_path: str, seed: int, realisations: int, executor: Executor, fixed: tuple[str, ...],
            params: list[FitParameter], values: list[float],
            reference: Ensemble) -> tuple[dict[str, dict[str, Any]], int]:
    """The fitted `params` (at `values`, with the option overrides `fixed`) whose replays stay
    the same to the bit towards an end of their search range, and the replays run.
    `reference` is the fitted model replayed in full on the case seed `seed` (its first
    `realisations` are compared).

    Each parameter is replayed at each end of its range not at its fitted value
    (`realisations` replays an end). Where exactly one end replays like the fitted model, the
    edge of the stretch that replays alike is found by `BISECTIONS` halvings (on the
    parameter's search scale) of the interval from the fitted value to the other end, all
    parameters' together: this takes the replays to change once between them, at a
    threshold, as a cap's do (an opening gains its next ring or not). Returns {key:
    {"fitted": value, "same_at": [the ends that replay alike], "same_over": [low, high], the
    stretch found to replay alike}} for the parameters with such an end."""
    def conf(i: int, v: float) -> tuple[str, ...]:  # an integer's ends and halvings come rounded (`from_unit`)
        return tuple(fixed) + overrides_for(params, values[:i] + [v] + values[i + 1:])

    ref = Ensemble(reference.case_path, reference.overrides, reference.results[:realisations])
    runs = 0

    def alike(confs: list[tuple[str, ...]]) -> list[bool]:
        nonlocal runs
        runs += realisations * len(confs)
        return [same_replays(e, ref) for e in run_ensembles(case_path, seed, realisations, confs, executor)]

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
    """A sentence for the report: what the replays do and do not fix of the parameter."""
    name = key.split(".")[-1]
    fitted, ends = finding["fitted"], sorted(finding["same_at"])
    lo, hi = finding["same_over"]
    if len(ends) == 2:
        return (f"{name} = {fitted:g} did not act: with it anywhere in its search range, {lo:g} to {hi:g}, the "
                f"replays are the same to the bit, so the recordings do not fix it")
    bound = f"at least about {lo:g}" if ends[0] > fitted else f"at most about {hi:g}"
    return (f"{name} = {fitted:g} is not fixed: the replays are the same to the bit with it anywhere from {lo:g} to "
            f"{hi:g} ({ends[0]:g} is the end of its search range), so the recordings say only that it is {bound}; "
            f"{fitted:g} is where the search stopped, not a measurement")


def parameters_text(parameters: dict[str, float], loose: dict[str, Any], sep: str = "=") -> str:
    """Fitted parameters as `name=value, ...`, each in `loose` (`unfixed`) with the stretch
    of values that replays alike."""
    def text(k: str, v: float) -> str:
        if k not in loose:
            return f"{k.split('.')[-1]}{sep}{v:g}"
        lo, hi = loose[k]["same_over"]
        return f"{k.split('.')[-1]}{sep}{v:g} (any of {lo:g}-{hi:g} replays alike)"

    return ", ".join(text(k, v) for k, v in parameters.items())
