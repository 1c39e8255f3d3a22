"""One QP interface for every backend (in the style of qpsolvers).

The problem is ``min 1/2 x'Px + q'x  s.t.  l <= A x <= u`` with dense arrays;
rows with ``l == u`` are equalities and infinite bounds are allowed.  Backends
keep their own workspace between calls (:meth:`Backend.solve` sets it up on the
first call and only updates and warm-starts it afterwards) as long as the
problem's shape does not change.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

#: Finite stand-in for an infinite bound, for backends that want one.
INF = 1e20


@dataclass
class Problem:
    """A dense convex QP ``min 1/2 x'Px + q'x  s.t.  l <= A x <= u``.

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

    def violation(self, x: Array) -> Array:
        """Per-row constraint violation ``max(l - Ax, Ax - u, 0)``."""
        ax = self.A @ x
        return np.maximum(np.maximum(self.l - ax, ax - self.u), 0.0)

    def objective(self, x: Array) -> float:
        return float(0.5 * x @ self.P @ x + self.q @ x)


@dataclass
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
        Seconds spent building/updating the backend's workspace and solving.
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


class Backend(ABC):
    """A QP solver behind the common interface."""

    name: str = "?"
    #: Absolute accuracy the backend promises on our QP (agreement tests use it).
    tolerance: float = 1e-6

    def __init__(self, **options: Any) -> None:
        self.options = options

    @abstractmethod
    def solve(self, problem: Problem) -> Solution:
        """Solve ``problem``; reuse the workspace when the shape is unchanged."""

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget any workspace and warm start."""


def not_found(n: int, status: str, **kw: Any) -> Solution:
    """A 'no solution' result with NaNs, so nothing downstream mistakes it for a point."""
    return Solution(False, np.full(n, np.nan), status, **kw)


def timed() -> float:
    """Monotonic clock for solve timing [s]."""
    return time.perf_counter()
