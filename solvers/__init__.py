"""QP solver backends behind one interface (see :mod:`solvers.base`).

Each backend registers itself only when its import works, so a machine without
one of them still runs with the rest; asking for a missing one raises
:class:`~solvers.base.SolverNotAvailableError` naming the package to install.

Registry names: ``daqp`` (the real-time default, chosen by measurement: see
``python -m solvers.bench`` and docs/qp-and-solvers.md), ``osqp``, ``cvxpy`` (generic
re-solve; registered lazily, so ``import solvers`` does not import cvxpy), ``qpsolvers`` (any qpsolvers solver:
``get_backend("qpsolvers", solver="clarabel")``) and one ``qpsolvers:<name>``
entry per qpsolvers solver installed here (registered on first use or :func:`available`, so
``import solvers`` imports neither cvxpy nor qpsolvers).
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any

from solvers.base import INF, Backend, Problem, Solution, SolverNotAvailableError

#: name -> backend class; filled below by the backends whose import works.
BACKENDS: dict[str, type[Backend]] = {}
#: name -> pip requirement, for the error message when a backend is missing.
INSTALL_HINTS: dict[str, str] = {
    "osqp": "osqp",
    "daqp": "daqp",
    "cvxpy": "cvxpy",
    "qpsolvers": "qpsolvers",
}
_IMPORT_ERRORS: dict[str, str] = {}

try:
    from solvers.daqp_backend import DAQPBackend

    BACKENDS["daqp"] = DAQPBackend
except ImportError as e:  # pragma: no cover - depends on the machine
    _IMPORT_ERRORS["daqp"] = str(e)

try:
    from solvers.osqp_backend import OSQPBackend

    BACKENDS["osqp"] = OSQPBackend
except ImportError as e:  # pragma: no cover
    _IMPORT_ERRORS["osqp"] = str(e)

#: Backends registered without importing them (cvxpy takes ~2 s to import and the real-time
#: path never needs it): name -> module, imported by :func:`get_backend` on first use.
LAZY: dict[str, str] = {}
if importlib.util.find_spec("cvxpy") is not None:
    LAZY["cvxpy"] = "solvers.cvxpy_backend"
else:  # pragma: no cover - depends on the machine
    _IMPORT_ERRORS["cvxpy"] = "No module named 'cvxpy'"

#: qpsolvers registers itself on first use too (its import, with scipy.sparse and every solver
#: it finds, is about a third of the run's start-up): ``qpsolvers`` and ``qpsolvers:<name>`` are
#: resolved by :func:`backend_class` and listed by :func:`available`, which import it then.
_qps: Any = None
if importlib.util.find_spec("qpsolvers") is not None:
    LAZY["qpsolvers"] = "solvers.qpsolvers_backend"
else:  # pragma: no cover
    _IMPORT_ERRORS["qpsolvers"] = "No module named 'qpsolvers'"


def _load_qpsolvers() -> None:
    """Import the qpsolvers backend once and register it with every solver it finds."""
    global _qps
    if "qpsolvers" not in LAZY:
        return
    LAZY.pop("qpsolvers")
    try:
        from solvers import qpsolvers_backend as module
    except ImportError as e:  # pragma: no cover
        _IMPORT_ERRORS["qpsolvers"] = str(e)
        return
    _qps = module
    BACKENDS["qpsolvers"] = module.QpsolversBackend
    for name in module.installed():
        BACKENDS[f"qpsolvers:{name}"] = module.backend_class(name)


def available() -> list[str]:
    """Names of the backends whose import works on this machine (cvxpy listed, not imported; qpsolvers
    imported to list its solvers)."""
    _load_qpsolvers()
    return sorted({*BACKENDS, *LAZY})


def backend_class(name: str) -> type[Backend]:
    """The class registered as ``name``, importing a lazy backend's module on first use.

    Raises
    ------
    solvers.base.SolverNotAvailableError
        If ``name`` is unknown or its package is not installed.
    """
    if name not in BACKENDS and name.partition(":")[0] == "qpsolvers":
        _load_qpsolvers()
    if name not in BACKENDS and name in LAZY:
        try:
            module = importlib.import_module(LAZY[name])
        except ImportError as e:
            _IMPORT_ERRORS[name] = str(e)
            LAZY.pop(name)
            raise SolverNotAvailableError(_missing(name)) from e
        BACKENDS[name] = module.BACKEND
        LAZY.pop(name)
    if name not in BACKENDS:
        raise SolverNotAvailableError(_missing(name))
    return BACKENDS[name]


def _missing(name: str) -> str:
    """The "not available" message for ``name``: why, and what to install."""
    base, _, sub = name.partition(":")
    if base == "qpsolvers" and sub:
        if _qps is not None:
            return _qps.missing_message(sub)
        why = _IMPORT_ERRORS.get("qpsolvers", "not installed")
        pkg = f"qpsolvers {sub}"
        return f"QP backend {name!r} is not available ({why}). Install it with: pip install {pkg}"
    hint = INSTALL_HINTS.get(name)
    why = _IMPORT_ERRORS.get(name, "not installed" if hint else "unknown backend")
    msg = f"QP backend {name!r} is not available ({why})."
    if hint:
        msg += f" Install it with: pip install {hint}."
    return msg + f" Available: {', '.join(available()) or 'none'}"


def get_backend(name: str, **options: Any) -> Backend:
    """Instantiate backend ``name`` with backend-specific ``options``.

    Raises
    ------
    solvers.base.SolverNotAvailableError
        If ``name`` is unknown or its package is not installed.
    """
    return backend_class(name)(**options)


__all__ = [
    "BACKENDS",
    "INF",
    "LAZY",
    "Backend",
    "Problem",
    "Solution",
    "SolverNotAvailableError",
    "available",
    "backend_class",
    "get_backend",
]
