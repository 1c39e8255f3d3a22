"""qpsolvers backend: any QP solver qpsolvers knows, by name (comparison, other solvers).

``get_backend("qpsolvers", solver="clarabel")`` or, for each solver installed
on this machine, the registry entry ``"qpsolvers:<name>"``.  Each solve
converts the problem to qpsolvers' form (``G x <= h``, ``A x = b``; free rows
dropped) and calls :func:`qpsolvers.solve_problem`; the previous answer is
passed as ``initvals`` (warm start) unless ``warm_start=False``.  A solver
that needs settings to solve our QP at all gets them from :data:`SETTINGS`
(set once, documented there and in docs/qp-and-solvers.md; ``own_defaults=True``
leaves them out, to show the solver at its own defaults).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse as sp

from solvers.base import INF, Backend, Problem, Solution, SolverNotAvailableError, not_found, timed

#: qpsolvers solver name -> pip requirement (for the "not installed" message).
PIP_NAMES: dict[str, str] = {
    "clarabel": "clarabel",
    "copt": "coptpy",
    "cvxopt": "cvxopt",
    "daqp": "daqp",
    "ecos": "ecos",
    "gurobi": "gurobipy",
    "highs": "highspy",
    "hpipm": "hpipm_python",
    "jaxopt_osqp": "jaxopt",
    "kvxopt": "kvxopt",
    "mosek": "mosek",
    "osqp": "osqp",
    "piqp": "piqp",
    "proxqp": "proxsuite",
    "qpalm": "qpalm",
    "qpax": "qpax",
    "qpoases": "qpoases",
    "qpswift": "qpSWIFT",
    "quadprog": "quadprog",
    "scs": "scs",
    "sip": "sip-python",
}

#: Settings a solver always gets here (unless ``own_defaults=True``): what it needs to solve our QP.
#:
#: HiGHS (its QP solver, QUASS): the phase-1 LP's starting point is rounded to zero wherever a
#: column value or row activity is at most 1e-4 in absolute value (``zero_activity_tolerance`` in
#: HiGHS's ``qpsolver/feasibility_highs.hpp``, hard-coded, no option).  An equality row with a
#: right-hand side below that - the tunnel rows of a walker nearly at rest, ~3e-5 m/s - then starts
#: and ends infeasible by its whole right-hand side, and HiGHS reports "QP solver claims optimality,
#: but with primal infeasibilities" (solve error) whenever that exceeds the primal feasibility
#: tolerance: 20 of the 1080 recorded fall-trial cycles.  Hence
#:
#: * ``user_bound_scale = user_objective_scale = 20``: HiGHS solves for ``2**20 x`` (bounds and row
#:   bounds times 2**20; the objective scaling keeps the Hessian as it is - bound scaling alone
#:   divides it by 2**20, and 2**10 of that alone put 1641 near-limit cycles > 1e-6 off) and
#:   unscales the answer, so the rounding threshold is 1e-4 / 2**20 = 9.5e-11 m/s in our units;
#: * ``primal_feasibility_tolerance = 1e-4`` (in the scaled model, 9.5e-11 m/s in ours), so a
#:   right-hand side rounded away is accepted, not reported as a solve error, and costs at most
#:   9.5e-11 on the answer (a sweep of the right-hand side over 1e-5..1e-20 m/s: every solve found,
#:   within 3e-11 of DAQP; with the scaling but the default 1e-7 tolerance, 3e-11..3e-13 m/s fail);
#: * ``qp_regularization_value = 0``: HiGHS adds 1e-7 I to the Hessian by default, which moved the
#:   near-limit answers by up to 9e-7 (our P is positive definite: it needs no regularisation).
SETTINGS: dict[str, dict[str, Any]] = {
    "highs": {
        "user_bound_scale": 20,
        "user_objective_scale": 20,
        "primal_feasibility_tolerance": 1e-4,
        "qp_regularization_value": 0.0,
    },
}

#: Settings that make a solver as exact as it goes, for ``tight=True``.
TIGHT: dict[str, dict[str, Any]] = {
    # 1e-10 left 6 of 2800 recorded near-limit cycles 1e-5 off; 1e-12 and a KKT-ratio bound: none
    "clarabel": {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12, "tol_ktratio": 1e-10, "max_iter": 400},
    "osqp": {"eps_abs": 1e-7, "eps_rel": 1e-7, "polishing": True, "max_iter": 20000},
    "scs": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 100000},
    "piqp": {"eps_abs": 1e-10, "eps_rel": 1e-10},
    "proxqp": {"eps_abs": 1e-10},
    # not the primal tolerance: in HiGHS's scaled model it is what SETTINGS sets (see there)
    "highs": {"dual_feasibility_tolerance": 1e-10},
    "daqp": {"primal_tol": 1e-10},
}

#: What each solver promises on our QP (absolute, on the twist ``u``), with its
#: own default settings and with ``tight=True``, measured on the scaled QP
#: (docs/qp-and-solvers.md) over random instances of every kind and the
#: recorded cycles of ``solvers/data``.  Solvers not installed when this was
#: measured (piqp, proxqp) keep conservative values.
DEFAULT_TOLERANCE: dict[str, float] = {
    "clarabel": 1e-5,
    "daqp": 1e-7,
    "highs": 1e-7,  # with SETTINGS; at its own defaults 9e-7 off, and no point on ~2 % of falls
    "osqp": 1e-2,
    "piqp": 1e-1,
    "proxqp": 1e-2,
    "quadprog": 1e-7,
    "scs": 1e-3,
}
TIGHT_TOLERANCE: dict[str, float] = {
    "clarabel": 1e-6,
    "daqp": 1e-7,
    "highs": 1e-7,
    "osqp": 1e-6,
    "piqp": 1e-1,
    "proxqp": 1e-4,
    "quadprog": 1e-7,
    "scs": 1e-6,
}

#: What a solver of :data:`SETTINGS` promises without them (``own_defaults=True``).
OWN_DEFAULTS_TOLERANCE: dict[str, float] = {"highs": 1e-5}

#: Solvers that take no ``initvals`` (qpsolvers warns on every call if given one).
NO_INITVALS = frozenset({"highs"})

#: Preference when ``QpsolversBackend()`` is given no solver: exact ones first.
PREFERRED = ("quadprog", "daqp", "proxqp", "clarabel", "piqp", "highs", "osqp", "scs")

#: Solvers that return an active-set (exact up to rounding) answer.
EXACT = frozenset({"daqp", "quadprog", "qpoases", "highs"})


def installed() -> list[str]:
    """qpsolvers backends importable on this machine."""
    return sorted(qpsolvers.available_solvers)


def missing_message(solver: str) -> str:
    pkg = PIP_NAMES.get(solver, f"qpsolvers[{solver}]")
    return (
        f"qpsolvers backend {solver!r} is not installed; install it with: pip install {pkg} "
        f"(installed: {', '.join(installed()) or 'none'})"
    )


class QpsolversBackend(Backend):
    """Any qpsolvers solver behind our interface.

    Parameters
    ----------
    solver
        qpsolvers solver name (see :func:`installed`); default: the first
        installed of :data:`PREFERRED`.
    warm_start
        Pass the previous cycle's answer as ``initvals`` (default True).
    tight
        Apply :data:`TIGHT` settings for this solver (default False).
    own_defaults
        Leave out the :data:`SETTINGS` this solver needs for our QP (default False): the
        solver at its own default settings, for comparison.
    **settings
        Forwarded to the solver through :func:`qpsolvers.solve_problem`.
    """

    name = "qpsolvers"
    exact = False
    default_solver: str | None = None

    def __init__(
        self,
        solver: str | None = None,
        warm_start: bool = True,
        tight: bool = False,
        own_defaults: bool = False,
        **settings: Any,
    ) -> None:
        solver = solver or self.default_solver or next((n for n in PREFERRED if n in qpsolvers.available_solvers), None)
        if solver is None:
            raise SolverNotAvailableError(
                f"no qpsolvers backend installed; install one, e.g. pip install quadprog "
                f"(installed: {', '.join(installed()) or 'none'})"
            )
        if solver not in qpsolvers.available_solvers:
            raise SolverNotAvailableError(missing_message(solver))
        opts: dict[str, Any] = {} if own_defaults else dict(SETTINGS.get(solver, {}))
        if tight:
            opts.update(TIGHT.get(solver, {}))
        opts.update(settings)
        super().__init__(solver=solver, warm_start=warm_start, tight=tight, own_defaults=own_defaults, **opts)
        self.solver = solver
        self.settings = opts
        self.warm_start = bool(warm_start) and solver not in NO_INITVALS
        self.sparse = solver in qpsolvers.sparse_solvers and solver not in qpsolvers.dense_solvers
        self.exact = solver in EXACT
        self.tolerance = (TIGHT_TOLERANCE if tight else DEFAULT_TOLERANCE).get(solver, 1.0)
        if own_defaults and solver in SETTINGS:
            self.tolerance = max(self.tolerance, OWN_DEFAULTS_TOLERANCE.get(solver, 1.0))
        self.name = f"qpsolvers:{solver}"
        self.reset()

    def reset(self) -> None:
        self._x_prev: np.ndarray | None = None

    def to_qpsolvers(self, problem: Problem) -> qpsolvers.Problem:
        """The same QP as a :class:`qpsolvers.Problem` (``G x <= h``, ``A x = b``)."""
        l, u, A = problem.l, problem.u, problem.A
        eq = (l == u) & (np.abs(u) < INF)
        up = ~eq & (u < INF)
        lo = ~eq & (l > -INF)
        G = np.vstack([A[up], -A[lo]])
        h = np.concatenate([u[up], -l[lo]])
        P = 0.5 * (problem.P + problem.P.T)
        Ae: Any
        be: Any
        Ae, be = (A[eq], u[eq]) if np.any(eq) else (None, None)
        Gm: Any = G if G.shape[0] else None  # no inequality rows: qpsolvers takes None
        hm: Any = h if G.shape[0] else None
        Pm: Any = P
        if self.sparse:
            Pm = sp.csc_matrix(P)
            Gm = None if Gm is None else sp.csc_matrix(Gm)
            Ae = None if Ae is None else sp.csc_matrix(Ae)
        return qpsolvers.Problem(Pm, np.array(problem.q, dtype=float), Gm, hm, Ae, be)

    def solve(self, problem: Problem) -> Solution:
        t0 = timed()
        self.solve_started_s = t0
        qp = self.to_qpsolvers(problem)
        init = self._x_prev if self.warm_start and self._x_prev is not None else None
        t1 = timed()
        try:
            with warnings.catch_warnings():  # wrappers' deprecation noise (e.g. osqp's raise_error)
                warnings.simplefilter("ignore", DeprecationWarning)
                warnings.simplefilter("ignore", PendingDeprecationWarning)
                sol = qpsolvers.solve_problem(qp, solver=self.solver, initvals=init, **self.settings)
        except Exception as e:  # solver-specific errors (ValueError, solver exceptions)
            self._x_prev = None
            return not_found(problem.n, f"{type(e).__name__}: {e}", build_time=t1 - t0, solve_time=timed() - t1)
        t2 = timed()
        kw = {"build_time": t1 - t0, "solve_time": t2 - t1}
        iters = _iterations(sol.extras)
        if not sol.found or sol.x is None or not np.all(np.isfinite(sol.x)):
            self._x_prev = None
            return not_found(problem.n, "not found", iterations=iters, extras={"qpsolvers": sol.extras}, **kw)
        x = np.array(sol.x, dtype=float)
        self._x_prev = x
        return Solution(True, x, "optimal", iterations=iters, extras={"y": sol.y, "z": sol.z, "obj": sol.obj}, **kw)


def _iterations(extras: dict[str, Any]) -> int:
    """Best effort: the iteration count out of a solver's ``extras``."""
    for key in ("iterations", "iter", "num_iters", "iter_count", "simplex_iteration_count"):
        v = extras.get(key)
        if isinstance(v, (int, np.integer)):
            return int(v)
    info = extras.get("info")
    for key in ("iter", "iterations"):
        v = getattr(info, key, None)
        if isinstance(v, (int, np.integer)):
            return int(v)
    return 0


def backend_class(solver: str) -> type[QpsolversBackend]:
    """A registry class for ``"qpsolvers:<solver>"`` (the solver fixed by default)."""
    cls = type(
        f"Qpsolvers_{solver}",
        (QpsolversBackend,),
        {
            "default_solver": solver,
            "name": f"qpsolvers:{solver}",
            "exact": solver in EXACT,
            "tolerance": DEFAULT_TOLERANCE.get(solver, 1.0),
            "__module__": __name__,
        },
    )
    return cls
