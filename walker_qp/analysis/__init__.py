"""The thesis's chapter 5 analysis, reproducible: ``python -m walker_qp.analysis {sysid,stability}``.

Submodules
----------
sysid
    Platform velocity model (eq 5.3) from a step: eqs 5.4-5.5 or a least-squares fit.
stability
    Closed loop (eq 5.8), Routh-Hurwitz bounds (eqs 5.10-5.23), margins, and
    :func:`check_admittance` for the run-time config.
plots
    Bode plot (fig 5.4) and the stable region of (J, b).

Only :mod:`stability` is imported here (it is what start-up needs); import
:mod:`walker_qp.analysis.sysid` and :mod:`walker_qp.analysis.plots` explicitly.
"""

from walker_qp.analysis.stability import (
    LoopParams,
    Margins,
    StabilityReport,
    analyse,
    b_min_any_j,
    b_min_given_j,
    check_admittance,
    stable_b_intervals,
)

__all__ = [
    "LoopParams",
    "Margins",
    "StabilityReport",
    "analyse",
    "b_min_any_j",
    "b_min_given_j",
    "check_admittance",
    "stable_b_intervals",
]
