"""DAQP backend: dense dual active-set solver, its model reused between cycles."""

from __future__ import annotations

from typing import Any

import daqp
import numpy as np

from solvers.base import INF, Backend, Problem, Solution, not_found, timed

_EQUALITY = 5  # DAQP sense flag for an equality row


class DAQPBackend(Backend):
    """DAQP (Arnström et al.), exact up to its primal tolerance on small dense QPs.

    The workspace (:class:`daqp.Model`) is set up once and afterwards updated in
    place; the previous active set warm-starts the next cycle.  Options are DAQP
    settings (``primal_tol``, ``iter_limit``, ...).
    """

    name = "daqp"
    tolerance = 1e-7

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        self.reset()

    def reset(self) -> None:
        self._model: Any = None
        self._shape: tuple[int, int] | None = None

    def solve(self, problem: Problem) -> Solution:
        t0 = timed()
        A = np.ascontiguousarray(problem.A, dtype=float)
        bu = np.minimum(problem.u, INF)
        bl = np.maximum(problem.l, -INF)
        sense = np.where(problem.l == problem.u, _EQUALITY, 0).astype(np.int32)
        shape = (problem.m, problem.n)
        H = np.ascontiguousarray(problem.P, dtype=float)
        if self._model is None or self._shape != shape:
            self._model = daqp.Model()
            self._model.setup(H, problem.q.astype(float), A, bu, bl, sense)
            for k, v in self.options.items():
                self._model.settings[k] = v
            self._shape = shape
        else:
            self._model.update(H=H, f=problem.q.astype(float), A=A, bupper=bu, blower=bl, sense=sense)
        t1 = timed()
        x, fval, exitflag, info = self._model.solve()
        t2 = timed()
        kw = {"iterations": int(info.get("iterations", 0)), "build_time": t1 - t0, "solve_time": t2 - t1}
        if exitflag < 1 or x is None or not np.all(np.isfinite(x)):
            return not_found(problem.n, f"exitflag {exitflag}", **kw)
        return Solution(True, np.array(x), "optimal" if exitflag == 1 else f"exitflag {exitflag}",
                        extras={"lam": np.array(info.get("lam", [])), "fval": fval}, **kw)
