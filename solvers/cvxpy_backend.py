"""cvxpy backend: re-solves the generic QP from scratch (a reference, not real time)."""

from __future__ import annotations

from typing import Any

import cvxpy as cp
import numpy as np

from solvers.base import Backend, Problem, Solution, not_found, timed


class CvxpyBackend(Backend):
    """Builds and solves a fresh cvxpy model every call (option ``solver``, default CLARABEL)."""

    name = "cvxpy"
    tolerance = 1e-6

    def solve(self, problem: Problem) -> Solution:
        t0 = timed()
        x = cp.Variable(problem.n)
        cons = []
        eq = problem.l == problem.u
        if np.any(eq):
            cons.append(problem.A[eq] @ x == problem.u[eq])
        up = ~eq & np.isfinite(problem.u)
        lo = ~eq & np.isfinite(problem.l)
        if np.any(up):
            cons.append(problem.A[up] @ x <= problem.u[up])
        if np.any(lo):
            cons.append(problem.A[lo] @ x >= problem.l[lo])
        p_sym = 0.5 * (problem.P + problem.P.T)
        prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, cp.psd_wrap(p_sym)) + problem.q @ x), cons)
        t1 = timed()
        solver = self.options.get("solver", "CLARABEL")
        try:
            prob.solve(solver=solver)
        except cp.error.SolverError as e:
            return not_found(problem.n, f"solver error: {e}", build_time=t1 - t0, solve_time=timed() - t1)
        t2 = timed()
        kw: dict[str, Any] = {"build_time": t1 - t0, "solve_time": t2 - t1}
        if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or x.value is None:
            return not_found(problem.n, str(prob.status), **kw)
        return Solution(True, np.array(x.value), str(prob.status), extras={"objective": prob.value}, **kw)
