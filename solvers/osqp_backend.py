"""OSQP backend: set up once, then ``update`` of vectors and matrix values and warm start."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import osqp
import scipy.sparse as sp

from solvers.base import INF, Backend, Problem, Solution, not_found, silenced_c_stdout, timed

#: OSQP status values (osqp >= 1.0, ``osqp.SolverStatus``).
SOLVED, SOLVED_INACCURATE = 1, 2

#: Options applied unless told otherwise, tuned once on the scaled QP (docs/qp-and-solvers.md):
#: OSQP's own defaults (eps 1e-3, no polishing) stop ~1e-3 m/s from the optimum; eps 1e-7 with
#: polishing lands on the active set, within 1e-8 of the exact solvers, warm-started from the
#: last accepted point.
DEFAULTS: dict[str, Any] = {
    "eps_abs": 1e-7,
    "eps_rel": 1e-7,
    "polishing": True,
    "max_iter": 10000,
    # ADMM step size (OSQP's own rho, not the tunnel weight): 10 instead of 0.1 halves the
    # iterations on the scaled QP and is the only setting that converged cold on all of 300
    # random cycles (benchmarked in docs/qp-and-solvers.md)
    "rho": 10.0,
    "verbose": False,
    "warm_starting": True,
}

#: Options that belong to this wrapper, not to OSQP.
WRAPPER_OPTIONS = ("accept_inaccurate", "quiet")


class OSQPBackend(Backend):
    """ADMM solver OSQP (osqp >= 1.0 API).

    The sparsity pattern is taken dense (every entry stored, zeros included) so
    that any later matrix values fit the same pattern and ``update(Px=, Ax=)``
    never needs a new setup.  The new values are gathered into arrays the
    backend owns (no reference to the caller's arrays is kept).  Warm start is
    explicit: each solve starts from the last *accepted* primal-dual pair, so
    a failed solve never seeds the next cycle.

    Options: ``eps_abs``, ``eps_rel``, ``polishing``, ``max_iter``,
    ``time_limit`` [s], ``warm_starting`` and any other OSQP setting, plus
    ``accept_inaccurate`` (default False: "solved inaccurate" is not found).

    Quirks (osqp 1.1): with polishing on, a solve whose optimum has no active
    constraint prints "Polishing not needed ..." to stdout even when
    ``verbose=False`` (osqp/osqp#785; wrap batches in
    :func:`solvers.base.silenced_c_stdout`); a polished point can be accepted
    outside the requested tolerance (osqp/osqp#790), which is one reason the
    safety filter re-checks the hard rows of every answer.
    """

    name = "osqp"
    tolerance = 1e-6
    exact = False
    warm_start = True

    defaults: ClassVar[dict[str, Any]] = DEFAULTS
    aliases: ClassVar[dict[str, str]] = {"polish": "polishing", "warm_start": "warm_starting"}  # the pre-1.0 names
    wrapper_options = WRAPPER_OPTIONS

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        self.accept_inaccurate = bool(self.options.get("accept_inaccurate", False))
        # quiet (default): fd 1 silenced around polished solves, so a --json run's stdout stays JSON
        # (process-wide redirection; another thread printing in that window loses its output)
        self.quiet = bool(self.options.get("quiet", True))
        self.warm_start = bool(self.options["warm_starting"])
        # promised accuracy on the twist when a solve is accepted (measured on the scaled QP)
        tight = bool(self.options.get("polishing")) and float(self.options["eps_abs"]) <= 1e-6
        self.tolerance = 1e-6 if tight else 1e-2
        self.reset()

    def reset(self) -> None:
        self._solver: osqp.OSQP | None = None
        self._shape: tuple[int, int] | None = None
        self._x_good: np.ndarray | None = None
        self._y_good: np.ndarray | None = None

    def _setup(self, problem: Problem) -> None:
        m, n = problem.m, problem.n
        # upper triangle of P, column by column (CSC): column j holds rows 0..j
        p_indptr = np.concatenate([[0], np.cumsum(np.arange(1, n + 1))]).astype(np.int64)
        p_rows = np.concatenate([np.arange(j + 1) for j in range(n)]).astype(np.int64)
        p_cols = np.concatenate([np.full(j + 1, j) for j in range(n)]).astype(np.int64)
        self._p_take = p_rows * n + p_cols  # flat C-order index into P
        # every entry of A, column-major
        a_indptr = np.arange(0, m * n + 1, m, dtype=np.int64)
        a_rows = np.tile(np.arange(m, dtype=np.int64), n)
        a_cols = np.repeat(np.arange(n, dtype=np.int64), m)
        self._a_take = a_rows * n + a_cols
        self._Px = np.empty(self._p_take.size)
        self._Ax = np.empty(self._a_take.size)
        self._q, self._l, self._u = np.empty(n), np.empty(m), np.empty(m)
        self._inf = float(osqp.OSQP().constant("OSQP_INFTY"))
        self._gather(problem)
        solver = osqp.OSQP()
        solver.setup(
            P=sp.csc_matrix((self._Px.copy(), p_rows, p_indptr), shape=(n, n)),
            q=self._q.copy(),
            A=sp.csc_matrix((self._Ax.copy(), a_rows, a_indptr), shape=(m, n)),
            l=self._l.copy(),
            u=self._u.copy(),
            **self.settings,
        )
        self._solver = solver
        self._shape = (m, n)

    def _gather(self, problem: Problem) -> None:
        """Copy this cycle's data into the owned arrays (P upper triangle, A column-major)."""
        np.take(np.ascontiguousarray(problem.P).reshape(-1), self._p_take, out=self._Px)
        np.take(np.ascontiguousarray(problem.A).reshape(-1), self._a_take, out=self._Ax)
        self._q[:] = problem.q
        # bounds at or beyond our INF are infinite: OSQP must see its own infinity
        # (OSQP_INFTY = 1e30), or it takes 1e20 for a finite bound and mis-sets rho
        np.copyto(self._l, problem.l)
        np.copyto(self._u, problem.u)
        self._l[self._l <= -INF] = -self._inf
        self._u[self._u >= INF] = self._inf

    def solve(self, problem: Problem) -> Solution:
        t0 = timed()
        self.solve_started_s = t0
        if self._solver is None or self._shape != (problem.m, problem.n):
            self._setup(problem)
        else:
            self._gather(problem)
            self._solver.update(q=self._q, l=self._l, u=self._u, Px=self._Px, Ax=self._Ax)
        assert self._solver is not None
        if self.warm_start and self._x_good is not None:
            self._solver.warm_start(x=self._x_good, y=self._y_good)
        t1 = timed()
        if self.quiet and self.options.get("polishing"):
            with silenced_c_stdout():  # osqp/osqp#785: "Polishing not needed ..." despite verbose=False
                res = self._solver.solve(raise_error=False)
        else:
            res = self._solver.solve(raise_error=False)
        t2 = timed()
        info = res.info
        kw: dict[str, Any] = {"iterations": int(info.iter), "build_time": t1 - t0, "solve_time": t2 - t1}
        ok = info.status_val == SOLVED or (self.accept_inaccurate and info.status_val == SOLVED_INACCURATE)
        if not ok or res.x is None or not np.all(np.isfinite(res.x)):
            self._x_good = self._y_good = None  # next cycle starts cold
            return not_found(problem.n, str(info.status), extras={"status_val": info.status_val}, **kw)
        x, y = np.array(res.x), np.array(res.y)
        self._x_good, self._y_good = x, y
        return Solution(
            True,
            x,
            str(info.status),
            extras={"y": y, "status_val": info.status_val, "status_polish": info.status_polish},
            **kw,
        )
