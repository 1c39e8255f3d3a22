"""cvxpy backend: re-solves the generic QP from scratch (a reference, not real time)."""

from __future__ import annotations

from typing import Any

import cvxpy as cp
import numpy as np

from solvers.base import INF, Backend, Problem, Solution, not_found, timed

#: Solver settings per cvxpy solver name when the caller gives none: tight, so
#: the re-solve can serve as a reference (CLARABEL's defaults are 1e-8).
TIGHT: dict[str, dict[str, Any]] = {
    "CLARABEL": {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12, "tol_ktratio": 1e-10, "max_iter": 400},
}


class CvxpyBackend(Backend):
    """Builds and solves a fresh cvxpy model every call.

    Options: ``solver`` (default CLARABEL), ``tight`` (default True: the
    settings of :data:`TIGHT` for that solver), and any other keyword is passed
    to ``cvxpy.Problem.solve`` as a solver setting.  Rows whose bound is at or
    beyond :data:`~solvers.base.INF` are dropped (free), rows with ``l == u``
    become equalities.  ``build_time`` is the model construction, ``solve_time``
    cvxpy's canonicalisation plus the solver.
    """

    name = "cvxpy"
    #: on the scaled QP, CLARABEL at the tight settings is within ~2e-8 m/s (measured;
    #: before the scaling, a relative gap on a cost of ~1e7 left up to 5e-2 m/s)
    tolerance = 1e-6
    exact = False
    warm_start = False

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        self.solver = str(options.get("solver", "CLARABEL")).upper()
        settings = dict(TIGHT.get(self.solver, {})) if options.get("tight", True) else {}
        settings.update({k: v for k, v in options.items() if k not in ("solver", "tight")})
        self.settings = settings

    def solve(self, problem: Problem) -> Solution:
        t0 = timed()
        self.solve_started_s = t0
        x = cp.Variable(problem.n)
        l, u, A = problem.l, problem.u, problem.A
        cons = []
        eq = (l == u) & (np.abs(u) < INF)
        if np.any(eq):
            cons.append(A[eq] @ x == u[eq])
        up = ~eq & (u < INF)
        lo = ~eq & (l > -INF)
        if np.any(up):
            cons.append(A[up] @ x <= u[up])
        if np.any(lo):
            cons.append(A[lo] @ x >= l[lo])
        p_sym = 0.5 * (problem.P + problem.P.T)
        prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, cp.psd_wrap(p_sym)) + problem.q @ x), cons)
        t1 = timed()
        try:
            prob.solve(solver=self.solver, **self.settings)
        except cp.error.SolverError as e:
            return not_found(problem.n, f"solver error: {e}", build_time=t1 - t0, solve_time=timed() - t1)
        t2 = timed()
        kw: dict[str, Any] = {"build_time": t1 - t0, "solve_time": t2 - t1}
        stats = prob.solver_stats
        if stats is not None and stats.num_iters is not None:
            kw["iterations"] = int(stats.num_iters)
        if prob.status != cp.OPTIMAL or x.value is None:
            return not_found(problem.n, str(prob.status), **kw)
        return Solution(True, np.array(x.value), str(prob.status), extras={"objective": prob.value}, **kw)


#: What :mod:`solvers` registers as ``"cvxpy"`` when this module is first asked for.
BACKEND = CvxpyBackend
