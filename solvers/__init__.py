"""QP solver backends behind one interface (see :mod:`solvers.base`).

Each backend registers itself only when its import works, so a machine without
one of them still runs with the rest; asking for a missing one raises
:class:`SolverNotAvailableError` naming the package to install.
"""

from __future__ import annotations

from typing import Any

from solvers.base import Backend, Problem, Solution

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
    from solvers.osqp_backend import OSQPBackend

    BACKENDS["osqp"] = OSQPBackend
except ImportError as e:  # pragma: no cover - depends on the machine
    _IMPORT_ERRORS["osqp"] = str(e)

try:
    from solvers.daqp_backend import DAQPBackend

    BACKENDS["daqp"] = DAQPBackend
except ImportError as e:  # pragma: no cover
    _IMPORT_ERRORS["daqp"] = str(e)

try:
    from solvers.cvxpy_backend import CvxpyBackend

    BACKENDS["cvxpy"] = CvxpyBackend
except ImportError as e:  # pragma: no cover
    _IMPORT_ERRORS["cvxpy"] = str(e)


class SolverNotAvailableError(ImportError):
    """The requested backend is not installed (the message says what to install)."""


def available() -> list[str]:
    """Names of the backends whose import works on this machine."""
    return sorted(BACKENDS)


def get_backend(name: str, **options: Any) -> Backend:
    """Instantiate backend ``name`` with backend-specific ``options``.

    Raises
    ------
    SolverNotAvailableError
        If ``name`` is unknown or its package is not installed.
    """
    if name not in BACKENDS:
        hint = INSTALL_HINTS.get(name)
        why = _IMPORT_ERRORS.get(name, "unknown backend")
        msg = f"QP backend {name!r} is not available ({why})."
        if hint:
            msg += f" Install it with: pip install {hint}"
        msg += f" Available: {', '.join(available()) or 'none'}"
        raise SolverNotAvailableError(msg)
    return BACKENDS[name](**options)


__all__ = ["BACKENDS", "Backend", "Problem", "Solution", "SolverNotAvailableError", "available", "get_backend"]
