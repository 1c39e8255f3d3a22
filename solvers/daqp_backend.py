"""DAQP backend: dense dual active-set solver, its model reused between cycles."""

from __future__ import annotations

import math
import time
from typing import Any, ClassVar

import daqp
import numpy as np

from solvers.base import Backend, Problem, Solution, not_found, timed

#: ``info`` of a solve that was not run (set-up failed); typed, so ``info.get`` type-checks.
_NO_INFO: dict[str, Any] = {}

#: DAQP sense flags (``daqp.solve`` docstring).
SENSE_INEQUALITY = 0
SENSE_EQUALITY = 5

#: DAQP exit flags (https://darnstrom.github.io/daqp/parameters).
EXITFLAGS: dict[int, str] = {
    1: "optimal",
    2: "soft optimal",
    -1: "infeasible",
    -2: "cycling",
    -3: "unbounded",
    -4: "iteration limit",
    -5: "nonconvex",
    -6: "initial working set overdetermined",
    -7: "time limit",
}

#: Options the backend applies unless told otherwise: a primal tolerance well
#: below the safety filter's 1e-6 hard-row tolerance (DAQP's default is 1e-6).
DEFAULTS: dict[str, Any] = {"primal_tol": 1e-9}

#: Below this magnitude in every entry, ``x @ x`` of a QP's point (a few entries) cannot overflow,
#: in any order of summation: its finiteness is the entries' (see :func:`finite_point`).
_SMALL = 1e150


def finite_point(x: Any) -> bool:
    """``math.isfinite(x @ x)``, the same answer without the BLAS call in the usual case (issue #13).

    Every entry finite and below :data:`_SMALL` in magnitude: the sum of a few squares is finite
    whatever the order (n * 1e300 < 1.8e308 for any n here).  Otherwise (NaN, inf, a huge entry)
    ``x @ x`` itself decides, as before.
    """
    if all(map(_SMALL.__gt__, map(abs, x.tolist()))):  # NaN compares False: the general check
        return True
    with np.errstate(over="ignore", invalid="ignore"):  # a huge finite entry: the overflow is the answer
        return math.isfinite(x @ x)


class DAQPBackend(Backend):
    """DAQP (Arnström et al.), exact up to its primal tolerance on small dense QPs.

    The workspace (:class:`daqp.Model`) is set up once on arrays the backend
    owns; every later cycle calls ``update`` with the new data (DAQP takes what
    it needs during the call, see :meth:`_update`) and only what changed (``H`` when the cost changed, ``sense``
    only when the equality pattern changed), so DAQP keeps the previous
    cycle's active set as its warm start.  A warm-started solve that fails is
    retried once from a cold start before giving up.

    Options are DAQP settings (``primal_tol``, ``iter_limit``, ``time_limit``, ...)
    plus ``warm_start`` (default True; False resets the working set every cycle,
    which the benchmark uses to show what the warm start buys).
    """

    name = "daqp"
    tolerance = 1e-7
    exact = True
    warm_start = True

    defaults: ClassVar[dict[str, Any]] = DEFAULTS
    wrapper_options = ("warm_start",)

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        self.warm_start = bool(self.options.get("warm_start", True))
        self.reset()

    def reset(self) -> None:
        self._model: Any = None
        self._shape: tuple[int, int] | None = None
        self.cold_retries = 0
        self._bounds_from: tuple[Any, Any] | None = None  # see :meth:`_update`
        self._p_from: Any = None  # the cost array :attr:`_mv_p` views

    # -- workspace --------------------------------------------------------------------------
    def _setup(self, problem: Problem) -> int:
        """Allocate the owned arrays, copy ``problem`` in and set up a new model."""
        m, n = problem.m, problem.n
        self._H = np.array(problem.P, dtype=float, order="C")
        self._mv_H = memoryview(self._H)  # type: ignore[arg-type]  # numpy stubs give ndarray __buffer__ for 3.12+ only
        self._f = np.array(problem.q, dtype=float)
        self._A = np.array(problem.A, dtype=float, order="C")
        self._bu = np.array(problem.u, dtype=float)
        self._bl = np.array(problem.l, dtype=float)
        self._eq = np.empty(m, dtype=bool)
        np.equal(self._bl, self._bu, out=self._eq)
        self._eq_set = self._eq.copy()  # the equality pattern the model's sense was set for
        self._mv_eq, self._mv_eq_set = memoryview(self._eq), memoryview(self._eq_set)  # type: ignore[arg-type]  # numpy stubs give ndarray __buffer__ for 3.12+ only
        self._sense = np.where(self._eq, SENSE_EQUALITY, SENSE_INEQUALITY).astype(np.int32)
        model = daqp.Model()
        model.settings = dict(self.settings)
        flag, _ = model.setup(self._H, self._f, self._A, self._bu, self._bl, self._sense)
        self._model = model
        self._shape = (m, n)
        self._bounds_from = None  # the model reads its own copies: the next update hands it the caller's
        self._p_from = None
        return int(flag)

    def _update(self, problem: Problem) -> None:
        """Hand DAQP this cycle's data; tell it only what changed.

        ``model.update`` derives its LDP data (``M = A R^-1``, the shifted bounds) from the arrays
        during the call and reads none of them afterwards (checked on 6000 closed-loop QPs: the
        arrays overwritten with NaN after the update, every solve the same bits), so ``f``, ``A``
        and the bounds are passed as the caller's arrays, no copy (issue #13).  ``H`` is still
        copied into an owned array: the copy is what a changed cost is detected against.

        The bounds are passed only when they are other arrays than the last update's: DAQP's
        model keeps a pointer to the arrays it was last given and re-derives its shifted bounds
        from them whenever ``f`` changes (every update here), so the same arrays, overwritten in
        place by the builder, are read again at this update (``tests/test_solvers.py`` holds the
        two ways to the same bits over in-place changes of the bounds).
        """
        H = self._H
        p = problem.P
        if p is not self._p_from:  # a memoryview of the caller's cost, made once per array
            self._p_from, self._mv_p = p, memoryview(p)  # type: ignore[arg-type]  # as above
        if self._mv_H != self._mv_p:
            H[:] = p
            self._model.update(H=H)
        eq = self._eq
        np.equal(problem.l, problem.u, out=eq)
        # equality rows changed (a buffer comparison, no bytes object): new sense, cold active set
        if self._mv_eq != self._mv_eq_set or not self.warm_start:
            self._eq_set[:] = eq
            self._sense = np.where(eq, SENSE_EQUALITY, SENSE_INEQUALITY).astype(np.int32)
            self._model.update(f=problem.q, A=problem.A, bupper=problem.u, blower=problem.l, sense=self._sense)
            self._bounds_from = (problem.u, problem.l)
        elif self._bounds_from is not None and problem.u is self._bounds_from[0] and problem.l is self._bounds_from[1]:
            self._model.update(f=problem.q, A=problem.A)  # the bounds: re-read through the model's pointers
        else:
            self._model.update(f=problem.q, A=problem.A, bupper=problem.u, blower=problem.l)
            self._bounds_from = (problem.u, problem.l)

    # -- solve ------------------------------------------------------------------------------
    def solve(self, problem: Problem) -> Solution:
        # the thread's CPU clock twice per solve (``timed`` is a system call, ~1-3 us here): its total
        # is what the deadline reads; the split into update and solve is the wall clock's, within it
        c0 = timed()
        self.solve_started_s = c0
        t0 = time.perf_counter()
        retried = False
        flag = 1
        if self._model is None or self._shape != (problem.m, problem.n):
            flag = self._setup(problem)
        else:
            try:
                self._update(problem)
            except (ValueError, TypeError, BufferError):  # non-contiguous or odd dtype: start afresh
                flag = self._setup(problem)
        t1 = time.perf_counter()
        x, fval, exitflag, info = self._model.solve() if flag >= 0 else (None, math.nan, flag, _NO_INFO)
        if exitflag < 1 or x is None or not finite_point(x):
            # a warm start can cycle or stall: one cold retry from the same data
            retried = True
            self.cold_retries += 1
            flag = self._setup(problem)
            x, fval, exitflag, info = self._model.solve() if flag >= 0 else (None, math.nan, flag, _NO_INFO)
            if exitflag < 1 or x is None or not finite_point(x):
                total = timed() - c0
                build = min(t1 - t0, total)
                self.reset()
                return not_found(
                    problem.n,
                    EXITFLAGS.get(int(exitflag), f"exitflag {exitflag}"),
                    iterations=int(info.get("iterations", 0)),
                    build_time=build,
                    solve_time=total - build,
                    extras={"exitflag": int(exitflag), "retried": True},
                )
        total = timed() - c0
        build = min(t1 - t0, total)
        return Solution(
            True,
            x,
            "optimal" if exitflag == 1 else EXITFLAGS.get(int(exitflag), f"exitflag {exitflag}"),
            info["iterations"],
            build,
            total - build,
            {"lam": info["lam"], "fval": fval, "exitflag": exitflag, "retried": retried},
        )
