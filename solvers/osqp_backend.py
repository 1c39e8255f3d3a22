"""OSQP backend: set up once, then ``update`` of vectors and matrix values and warm start."""

from __future__ import annotations

from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from solvers.base import INF, Backend, Problem, Solution, not_found, timed


class OSQPBackend(Backend):
    """ADMM solver OSQP (osqp >= 1.0 API).

    The sparsity pattern is taken dense (every entry stored, zeros included) so
    that any later matrix values fit the same pattern and ``update(Px=, Ax=)``
    never needs a new setup.  Options: ``eps_abs``, ``eps_rel``, ``polishing``,
    ``max_iter``, ``time_limit`` and any other OSQP setting.
    """

    name = "osqp"
    tolerance = 1e-4

    def __init__(self, **options: Any) -> None:
        defaults = {"eps_abs": 1e-7, "eps_rel": 1e-7, "polishing": True, "max_iter": 4000, "verbose": False}
        defaults.update(options)
        if "polish" in defaults:  # accept the pre-1.0 name
            defaults["polishing"] = bool(defaults.pop("polish"))
        super().__init__(**defaults)
        self.tolerance = max(10 * float(defaults["eps_abs"]), 1e-6) if defaults.get("polishing") else 1e-4
        self.reset()

    def reset(self) -> None:
        self._solver: osqp.OSQP | None = None
        self._shape: tuple[int, int] | None = None

    @staticmethod
    def _dense_csc(m: np.ndarray) -> sp.csc_matrix:
        """Every entry stored (zeros too), column-major: data order is ``m.flatten('F')``."""
        rows, cols = m.shape
        indptr = np.arange(0, rows * cols + 1, rows)
        indices = np.tile(np.arange(rows), cols)
        return sp.csc_matrix((m.flatten(order="F"), indices, indptr), shape=m.shape)

    @staticmethod
    def _upper_pattern(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Full upper-triangle CSC pattern: column j holds rows 0..j."""
        indptr = np.concatenate([[0], np.cumsum(np.arange(1, n + 1))])
        indices = np.concatenate([np.arange(j + 1) for j in range(n)])
        cols = np.concatenate([np.full(j + 1, j) for j in range(n)])
        return indptr, indices, cols

    def solve(self, problem: Problem) -> Solution:
        t0 = timed()
        l = np.maximum(problem.l, -INF)
        u = np.minimum(problem.u, INF)
        shape = (problem.m, problem.n)
        if self._solver is None or self._shape != shape:
            indptr, indices, cols = self._upper_pattern(problem.n)
            self._p_rows, self._p_cols = indices, cols
            p_csc = sp.csc_matrix((problem.P[indices, cols], indices, indptr), shape=(problem.n, problem.n))
            self._solver = osqp.OSQP()
            self._solver.setup(P=p_csc, q=problem.q, A=self._dense_csc(problem.A), l=l, u=u, **self.options)
            self._shape = shape
        else:
            self._solver.update(q=problem.q, l=l, u=u, Px=problem.P[self._p_rows, self._p_cols],
                                Ax=problem.A.flatten(order="F"))
        t1 = timed()
        res = self._solver.solve()
        t2 = timed()
        status = str(res.info.status)
        ok = res.info.status_val in (1, 2)  # solved, solved inaccurate
        kw = {"iterations": int(res.info.iter), "build_time": t1 - t0, "solve_time": t2 - t1}
        if not ok or res.x is None or not np.all(np.isfinite(res.x)):
            return not_found(problem.n, status, **kw)
        return Solution(True, np.array(res.x), status, extras={"y": np.array(res.y), "status_val": res.info.status_val}, **kw)
