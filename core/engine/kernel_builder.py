"""Composing in-kernel rules into the compiled void walk, and caching the result.

numba caches a compiled function by its source file, so a kernel put together at run time
from a closure would compile afresh in every process (several seconds). Instead, for each
combination of kernel gates this module writes a small Python module into the cache folder:
the source of `kernel_template` followed by imports of the gates and a `climb_gate` that
calls them in turn (a void may climb only if every gate allows it). The file name carries a
hash of the template, of each gate's module source and of the numba version, so a change to
any of them makes a new file; numba then caches it like any module.

The cache folder is ``$CAVEFLOW_CACHE_DIR`` or ``~/.cache/caveflow``.
"""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import os
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no lock, each process compiles alone
    fcntl = None  # type: ignore[assignment]

import numba
import numpy as np

from ..model import streams, void_counts
from ..plugin.rules import resolve_gate
from . import kernel_template

_loaded: dict[str, ModuleType] = {}


def cache_dir() -> Path:
    """`$CAVEFLOW_CACHE_DIR/kernels`, else `~/.cache/caveflow/kernels`, else a folder in the
    temp folder: the first of them that is, or can be made, writable (made here)."""
    root = os.environ.get("CAVEFLOW_CACHE_DIR") or Path.home() / ".cache" / "caveflow"
    folder = Path(root) / "kernels"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if os.access(folder, os.W_OK):
            return folder
    except OSError:
        pass
    folder = Path(tempfile.gettempdir()) / f"caveflow-kernels-{os.getuid()}"
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _module_source(obj: object) -> str:
    module = inspect.getmodule(obj)
    try:
        return inspect.getsource(module) if module is not None else ""
    except (OSError, TypeError):
        return repr(obj)


def _gate_function(name: str, doc: str, calls: list[int]) -> list[str]:
    lines = ["", "", '@numba.njit(cache=True, inline="always")',
             f"def {name}(state, origin, i, j, k, rule_params):  # noqa: F811", f'    """{doc}"""']
    for r in calls:
        lines += [f"    if not _gate_{r}(state, origin, i, j, k, rule_params[{r}]):", "        return False"]
    lines.append("    return True")
    return lines


def composed_source(gates: list[str], releasable: list[bool] | None = None) -> str:
    """The source of a kernel with `gates` ("module:function" paths) compiled in.

    `releasable[r]` says whether a forced release at a hung-up opening may ignore gate r
    (true for an arch, false for a physical barrier); by default every gate is releasable.
    """
    src = inspect.getsource(kernel_template)
    if not gates:
        return src
    releasable = [True] * len(gates) if releasable is None else list(releasable)
    lines = ["", "", "# ---- composed by caveflow.core.engine.kernel_builder ----"]
    for r, path in enumerate(gates):
        module_name, _, func = path.partition(":")
        # the gate's Python source is compiled again, inlined into the walk: a call per void
        # step with array arguments would cost reference counting
        lines.append(f"from {module_name} import {func} as _imported_gate_{r}")
        lines.append(f'_gate_{r} = numba.njit(inline="always", nogil=True)(_imported_gate_{r}.py_func)')
    lines += ["", "HAS_GATE_RULES = True"]
    lines += _gate_function("climb_gate", "Every composed gate must allow the climb.", list(range(len(gates))))
    lines += _gate_function("hard_gate", "The gates a forced release must obey.",
                            [r for r in range(len(gates)) if not releasable[r]])
    return src + "\n".join(lines) + "\n"


@contextmanager
def compile_lock(name: str) -> Iterator[None]:
    """Hold the cache folder's lock for kernel module `name` (an exclusive `flock`, released
    when the block ends or the process dies).

    Compiling a kernel takes tens of seconds of one core; processes that start together (the
    workers of an ensemble, of pytest-xdist) would each compile the same module at once, on
    cores they share. Under this lock the first compiles and writes numba's cache; the others
    wait and then load it, in a fraction of the time compiling takes."""
    if fcntl is None:  # pragma: no cover
        yield
        return
    with open(cache_dir() / f"{name}.lock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def queue_bits(n_cells: int) -> np.ndarray:
    """The kernel's wake-queue flags: one bit per cell (n_cells / 8 bytes), all clear."""
    return np.zeros((n_cells + 7) // 8, np.uint8)


def load_kernel(gates: list[str], releasable: list[bool] | None = None) -> ModuleType:
    """Return the kernel module for `gates`, writing and importing it on first use."""
    source = composed_source(gates, releasable)
    # the template's compiled imports: numba's cache does not see a change to a callee's file
    key_material = [source, inspect.getsource(streams), inspect.getsource(void_counts),
                    numba.__version__, sys.version]
    key_material += [_module_source(resolve_gate(g)) for g in gates]
    digest = hashlib.sha256("\0".join(key_material).encode()).hexdigest()[:16]
    name = f"caveflow_kernel_{digest}"
    if name in _loaded:
        return _loaded[name]
    path = cache_dir() / f"{name}.py"
    if not path.exists():
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(source)
        os.replace(tmp, path)  # atomic: concurrent processes never see half a file
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # numba's cache reloads the module by name
    spec.loader.exec_module(module)
    _loaded[name] = module
    return module
