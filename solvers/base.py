"""One QP interface for every backend (in the style of qpsolvers).

The problem is ``min 1/2 x'Px + q'x  s.t.  l <= A x <= u`` with dense arrays;
rows with ``l == u`` are equalities and infinite bounds are allowed (``±inf``
or ``±INF``; a row with both bounds infinite is free).  Backends keep their own
workspace between calls (:meth:`Backend.solve` sets it up on the first call and
only updates and warm-starts it afterwards) as long as the problem's shape does
not change.  A backend never keeps a reference to the caller's arrays: the
caller (the QP builder) may overwrite them in place for the next cycle.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import sys
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

#: Finite stand-in for an infinite bound, for backends that want one.
INF = 1e20


class SolverNotAvailableError(ImportError):
    """The requested backend is not installed (the message says what to install)."""


@dataclass
class Problem:
    """A dense convex QP: ``min 1/2 x'Px + q'x`` subject to ``l <= A x <= u``.

    Attributes
    ----------
    P, q
        Cost (``P`` symmetric positive definite here), shapes (n, n) and (n,).
    A, l, u
        Constraints, shapes (m, n), (m,), (m,).
    hard_rows
        Boolean mask (m,) of rows that are hard safety limits (checked after the solve).
    """

    P: Array
    q: Array
    A: Array
    l: Array
    u: Array
    hard_rows: NDArray[np.bool_] | None = None

    @property
    def n(self) -> int:
        return int(self.P.shape[0])

    @property
    def m(self) -> int:
        return int(self.A.shape[0])

    def copy(self) -> Problem:
        """Deep copy (the builder reuses its arrays every cycle)."""
        hr = None if self.hard_rows is None else self.hard_rows.copy()
        return Problem(self.P.copy(), self.q.copy(), self.A.copy(), self.l.copy(), self.u.copy(), hr)

    def check(self) -> None:
        """Raise ``ValueError`` when shapes disagree or data is not finite where it must be."""
        n, m = self.n, self.m
        if self.P.shape != (n, n) or self.q.shape != (n,) or self.A.shape != (m, n):
            raise ValueError(f"QP shapes disagree: P {self.P.shape}, q {self.q.shape}, A {self.A.shape}")
        if self.l.shape != (m,) or self.u.shape != (m,):
            raise ValueError(f"QP bounds must have shape ({m},): l {self.l.shape}, u {self.u.shape}")
        if not (np.all(np.isfinite(self.P)) and np.all(np.isfinite(self.q)) and np.all(np.isfinite(self.A))):
            raise ValueError("QP data P, q, A must be finite")
        if np.any(np.isnan(self.l)) or np.any(np.isnan(self.u)) or np.any(self.l > self.u):
            raise ValueError("QP bounds must satisfy l <= u (no NaN)")

    def equalities(self) -> NDArray[np.bool_]:
        """Rows with ``l == u`` (finite)."""
        return (self.l == self.u) & np.isfinite(self.u)

    def free_rows(self) -> NDArray[np.bool_]:
        """Rows with both bounds infinite (``|bound| >= INF``): no constraint at all."""
        return (self.l <= -INF) & (self.u >= INF)

    def violation(self, x: Array) -> Array:
        """Per-row constraint violation ``max(l - Ax, Ax - u, 0)``."""
        ax = self.A @ x
        return np.maximum(np.maximum(self.l - ax, ax - self.u), 0.0)

    def max_violation(self, x: Array, rows: NDArray[np.bool_] | None = None) -> float:
        """Largest violation over ``rows`` (all rows by default); inf for a non-finite ``x``."""
        if not np.all(np.isfinite(x)):
            return float("inf")
        v = self.violation(x)
        if rows is not None:
            v = v[rows]
        return float(np.max(v)) if v.size else 0.0

    def objective(self, x: Array) -> float:
        return float(0.5 * x @ self.P @ x + self.q @ x)

    # -- the hard rows: the one description of them (the safety filter's checks and guard) --------
    def hard_halfspaces(self, cols: int | None = None) -> tuple[Array, Array]:
        """The hard rows as half-spaces ``G x <= h``: each finite side of each row in ``hard_rows``.

        ``cols`` keeps the first ``cols`` columns of ``G`` (the hard rows of our QP involve
        the twist only, not the slack).  Empty when no row is hard.
        """
        n = self.n if cols is None else cols
        if self.hard_rows is None or not np.any(self.hard_rows):
            return np.zeros((0, n)), np.zeros(0)
        a = self.A[self.hard_rows, :n]
        lo, up = self.l[self.hard_rows], self.u[self.hard_rows]
        has_up, has_lo = up < INF, lo > -INF
        return np.vstack([a[has_up], -a[has_lo]]), np.concatenate([up[has_up], -lo[has_lo]])

    def hard_violation(self, x: Array) -> float:
        """Largest violation of a hard row at ``x``, relative to ``max(1, |bound|)`` (<= 0: all hold)."""
        g, h = self.hard_halfspaces(min(self.n, len(x)))
        return halfspace_violation(g, h, x)


def halfspace_violation(g: Array, h: Array, x: Array) -> float:
    """Largest violation of ``G x <= h`` at ``x``, relative to ``max(1, |h|)`` (<= 0: all hold; inf if
    ``x`` is not finite).  Only the first ``G.shape[1]`` entries of ``x`` are read."""
    if not h.size:
        return 0.0
    if not np.all(np.isfinite(x)):
        return float("inf")
    with np.errstate(over="ignore", invalid="ignore"):  # a huge finite x: overflow is a violation, not a warning
        v = float(np.max((g @ x[: g.shape[1]] - h) / np.maximum(1.0, np.abs(h))))
    # inf - inf inside G x (a finite x near the float limit) is NaN, which no comparison rejects: a violation
    return v if not math.isnan(v) else float("inf")


@dataclass(slots=True)
class Solution:
    """What a backend returns.

    Attributes
    ----------
    found
        True when the backend reports an optimal point.
    x
        The primal point (NaNs when not found).
    status
        Backend status string.
    iterations
        Iterations used (0 if unknown).
    build_time, solve_time
        Seconds spent building/updating the backend's workspace and solving, on the calling
        thread's CPU clock (:func:`timed`).
    extras
        Backend-specific details (duals, raw status codes, ...).
    """

    found: bool
    x: Array
    status: str = ""
    iterations: int = 0
    build_time: float = 0.0
    solve_time: float = 0.0
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def total_time(self) -> float:
        """``build_time + solve_time`` [s] (what the safety filter's deadline applies to; CPU time: :func:`timed`)."""
        return self.build_time + self.solve_time


class Backend(ABC):
    """A QP solver behind the common interface.

    Class attributes describe the backend for the registry, the benchmark and
    the agreement tests: ``tolerance`` is the absolute accuracy on our QP that
    the backend promises with its default options, ``exact`` says whether it
    returns a vertex of the active set (active-set / direct methods) rather than
    an approximate interior or first-order point, and ``warm_start`` whether
    consecutive solves reuse the previous one.
    """

    name: str = "?"
    #: Absolute accuracy the backend promises on our QP (agreement tests use it).
    tolerance: float = 1e-6
    #: True for active-set/direct solvers whose answer is exact up to rounding.
    exact: bool = False
    #: True when consecutive solves reuse the previous workspace/solution.
    warm_start: bool = False
    #: :func:`timed` when the last :meth:`solve` began (NaN before one); what a solve that raised
    #: has spent of the deadline is ``timed() - solve_started_s`` (the safety filter's second solver)
    solve_started_s: float = float("nan")

    #: Options applied unless the caller gives them (backend-specific).
    defaults: ClassVar[dict[str, Any]] = {}
    #: Other spellings accepted for an option (e.g. OSQP's pre-1.0 ``polish``): alias -> name.
    aliases: ClassVar[dict[str, str]] = {}
    #: Options that belong to the wrapper, not to the solver (kept out of :attr:`settings`).
    wrapper_options: tuple[str, ...] = ()

    def __init__(self, **options: Any) -> None:
        opts = dict(self.defaults)
        for k, v in options.items():
            opts[self.aliases.get(k, k)] = v
        #: every option in force (defaults, then the caller's, aliases resolved)
        self.options = opts
        #: what is passed on to the solver library
        self.settings = {k: v for k, v in opts.items() if k not in self.wrapper_options}

    @abstractmethod
    def solve(self, problem: Problem) -> Solution:
        """Solve ``problem``; reuse the workspace when the shape is unchanged."""

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget any workspace and warm start."""

    def describe(self) -> str:
        """One line naming the backend and its options (for tables and logs)."""
        opts = ", ".join(f"{k}={v}" for k, v in sorted(self.options.items()))
        return f"{self.name}({opts})" if opts else self.name


def not_found(n: int, status: str, **kw: Any) -> Solution:
    """A 'no solution' result with NaNs, so nothing downstream mistakes it for a point."""
    return Solution(False, np.full(n, np.nan), status, **kw)


def timed() -> float:
    """The clock every backend times its build and solve on [s]: the calling thread's CPU time.

    ``qp.solve_deadline_us`` (the safety filter's check of :attr:`Solution.total_time`) is there
    to reject a solver that works too long on a cycle's QP: iterations, a stalled active set.
    Time the control thread spends *not running* inside the call (preempted by another process,
    or waiting for the interpreter lock while the log writer or the CAN threads run) says
    nothing about the solve, and a correct solution delayed by it is still correct: lateness is
    the real-time loop's own figure (late SYNCs are the ``deadline`` fault, ``late_cycles``).
    On the wall clock the default 200 Hz run rejected 10 correct solves on an idle machine
    (871 us wall for a solve of ~60 us CPU); on the thread's CPU clock none (issue #13).
    ``clock_gettime(CLOCK_THREAD_CPUTIME_ID)``, 1 ns resolution, ~0.5-1.6 us a call.
    """
    return time.thread_time()


@contextlib.contextmanager
def silenced_c_stdout() -> Iterator[None]:
    """Silence standard output for the block: file descriptor 1 and Python's ``sys.stdout``.

    OSQP 1.x prints "Polishing not needed - no active set detected at optimal
    point" on every polished solve without active constraints, even with
    ``verbose=False`` (osqp/osqp#785), through its C printer *or* Python's
    ``sys.stdout`` depending on the build.  Both are redirected, so a ``--json``
    run's stdout stays JSON.  Process-wide: another thread printing inside the
    block loses that output.
    """
    with contextlib.redirect_stdout(io.StringIO()):
        try:
            fd = sys.__stdout__.fileno() if sys.__stdout__ is not None else -1
        except (AttributeError, OSError, ValueError):  # no real stdout: Python level only
            fd = -1
        if fd < 0:
            yield
            return
        sys.__stdout__.flush()  # type: ignore[union-attr]
        saved = os.dup(fd)
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, fd)
            yield
        finally:
            os.dup2(saved, fd)
            os.close(saved)
            os.close(devnull)
