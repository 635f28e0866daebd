"""caveflow: a draw-control simulator for block and panel caving (FlowSim's cellular automaton).

The Python API, for notebooks and scripts::

    import caveflow
    case = caveflow.load_case("schedules/teniente_30x15")
    result = caveflow.simulate(case, seed=3, shifts=500)
    result.draw            # a DataFrame: one row per drawpoint per shift (tonnes, grade, hod_m, ...)

    case = caveflow.Case.from_frames(block_model=bm, drawpoints=dps, schedule=sched,
                                     config={"dilution_materials": ["waste"]})
    comparison = caveflow.compare(case, recorded, realisations=8)
    diagnosis = caveflow.diagnose(case, recorded)

Names are loaded on first use, so `import caveflow` is cheap. The command line is `caveflow`
(or `python -m caveflow`); the packages are `caveflow.core` (the engine and analyses, in
layers) and `caveflow.plugins` (the built-in rule sets).
"""

from __future__ import annotations

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("caveflow")
except PackageNotFoundError:  # pragma: no cover - run from a source tree that is not installed
    __version__ = "0+unknown"

_API = {
    "load_case": "caveflow.core.inputs.case:load_case",
    "Case": "caveflow.core.inputs.case:Case",
    "CaseError": "caveflow.core.errors:CaseError",
    "simulate": "caveflow.core.api:simulate",
    "compare": "caveflow.core.api:compare",
    "diagnose": "caveflow.core.api:diagnose",
    "write_outputs": "caveflow.core.reporting.outputs:write_outputs",
}
__all__ = ["__version__", *_API]


def __getattr__(name: str):
    if name in _API:
        module, _, attr = _API[name].partition(":")
        value = getattr(import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'caveflow' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
