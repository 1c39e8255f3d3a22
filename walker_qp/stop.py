"""The safe stop's step: one cycle of the ramp to rest, inside the deceleration bound *and* the wheel box.

A stop moves the twist from last cycle's command ``p`` towards rest by at most the
deceleration step ``s = control.decel_mps2 * dt`` (linear, ``|du_xy| <= s``; yaw,
``|dOmega| <= s / l'``) and must satisfy the wheel box ``|T(alpha) u| <= w_max`` at the
caster angles *now*.  The two used to be applied one after the other (the rate-limited
step, then the box's ratio scaling towards 0), and the scaling added to the step: a caster
turning at ~1.8 rad/s during a stop made ``T(alpha) p`` leave the box and the scaled
command changed by 0.00504 m/s against the 0.005 m/s bound (found by ``python -m sim.soak
--hours 1 --seed 12``).

Here the step is one small convex problem (:func:`stop_problem`): the point of the
deceleration set ``D(p)`` (the disc as an inscribed polygon, so the bound holds exactly)
intersected with the wheel box ``B(T)`` nearest to rest, solved by DAQP (three variables, an
exact active-set method).  When the plain rate-limited step already lies in the box it *is*
that point (it is the point of ``D(p)`` nearest to rest), and it is used without a solve.

``D(p) & B(T)`` can be empty: when the casters turned so far in one cycle that no twist
within ``s`` of ``p`` fits the new box (checked against an independent LP in
``tests/test_safety_properties.py``; states like it need caster rates above ~1.8 rad/s with
``p`` on the box boundary).  No command then satisfies both; the wheel box wins (a drive
cannot exceed its limit anyway, and the box is the walker's hard limit), the step is the
rate-limited step scaled into the box as before, and the cycle is counted
(``stop_decel_exceeded``) so it is visible.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

import solvers
from solvers import INF, Backend, Problem
from walker_qp.safety_filter import GUARD_MARGIN, rate_limited_step, scale_into, wheel_box

Array = NDArray[np.float64]

#: Sides of the polygon inscribed in the deceleration disc (its apothem is ``s cos(pi/N)``: 0.5 % of
#: the step given away for a polytope an exact QP solver takes).
DISC_SIDES = 32
#: Relative margin the stop problem keeps inside both bounds, so a solver's primal tolerance (1e-9
#: absolute for DAQP here) never puts the answer outside them.
STOP_MARGIN = 1e-7
#: The twist at rest (read only).
_REST = np.zeros(3)
_REST.flags.writeable = False


def decel_step(u_prev: Array, step_mps: float, lever_m: float) -> Array:
    """The rate-limited move from ``u_prev`` towards rest: ``|du_xy| <= step``, ``|dOmega| <= step / lever``.

    The point of the deceleration set nearest to rest (in the metric ``|u_xy|^2 + (lever Omega)^2``):
    :func:`walker_qp.safety_filter.rate_limited_step` towards 0, the fallback's own arithmetic, so a
    stop that never meets the box's edge is bit for bit what it was.
    """
    return rate_limited_step(u_prev, _REST, step_mps, lever_m)


def within_decel(u: Array, u_prev: Array, step_mps: float, lever_m: float) -> bool:
    """``u`` within the deceleration bound of ``u_prev`` (what the soak checks, and the yaw part)."""
    d = u - u_prev
    return math.hypot(float(d[0]), float(d[1])) <= step_mps * (1.0 + 1e-12) and abs(float(d[2])) <= (
        step_mps / lever_m
    ) * (1.0 + 1e-12)


def in_box(u: Array, t: Array, w_max: float) -> bool:
    """``|T u| <= w_max (1 - GUARD_MARGIN)``: the wheel box as the safety filter's guard keeps it."""
    return bool(np.all(np.abs(t @ u) <= w_max * (1.0 - GUARD_MARGIN)))


def stop_problem(u_prev: Array, t: Array, w_max: float, step_mps: float, lever_m: float) -> Problem:
    """The stop step as a QP: nearest to rest inside the deceleration set and the wheel box.

    ``min 1/2 (|u_xy|^2 + lever^2 Omega^2)`` subject to

    - ``-w' <= T u <= w'`` (the wheel box, eqs 4.4 and 4.6; ``w' = w_max (1 - GUARD_MARGIN - STOP_MARGIN)``),
    - ``n_k . (u_xy - p_xy) <= s' cos(pi/N)`` for the ``N`` = :data:`DISC_SIDES` polygon normals
      (the disc ``|u_xy - p_xy| <= s`` from inside),
    - ``|Omega - p_Omega| <= s' / lever``, with ``s' = s (1 - STOP_MARGIN)``.
    """
    n = DISC_SIDES
    ang = (np.arange(n) + 0.5) * (2.0 * math.pi / n)
    normals = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    s = step_mps * (1.0 - STOP_MARGIN)
    w = w_max * (1.0 - GUARD_MARGIN - STOP_MARGIN)
    a = np.zeros((4 + n + 1, 3))
    lo = np.full(4 + n + 1, -INF)
    up = np.zeros(4 + n + 1)
    a[:4] = t
    lo[:4], up[:4] = -w, w
    a[4 : 4 + n, :2] = normals
    up[4 : 4 + n] = normals @ u_prev[:2] + s * math.cos(math.pi / n)
    a[-1, 2] = 1.0
    lo[-1], up[-1] = u_prev[2] - s / lever_m, u_prev[2] + s / lever_m
    p = np.diag([1.0, 1.0, lever_m * lever_m])
    return Problem(P=p, q=np.zeros(3), A=a, l=lo, u=up)


class StopStep:
    """One cycle of the safe stop (see the module docstring).

    Parameters
    ----------
    w_max
        Wheel-speed limit [m/s] (``limits.wheel_speed_max_mps``).
    step_mps
        Deceleration step ``control.decel_mps2 * dt`` [m/s].
    lever_m
        Lever turning the yaw rate into m/s (``geometry.asoc_distance_l_m``).
    solver
        The exact QP backend of the stop problem (default: DAQP, cold-started every solve so a
        replay decides the same whatever came before); None when it is not installed.
    """

    def __init__(self, w_max: float, step_mps: float, lever_m: float, solver: Backend | str | None = "daqp") -> None:
        self.w_max, self.step_mps, self.lever_m = w_max, step_mps, max(lever_m, 1e-3)
        if isinstance(solver, str):
            try:
                solver = solvers.get_backend(solver, warm_start=False)
            except solvers.SolverNotAvailableError:
                solver = None
        self.solver = solver
        #: how each stop cycle was decided: 'ramp' (the plain step fits the box), 'projected' (the
        #: stop problem's answer), 'box_first' (no command satisfies both: the wheel box won)
        self.counts = {"ramp": 0, "projected": 0, "box_first": 0}
        self.last = ""

    def __call__(self, u_prev: Array, t: Array) -> Array:
        """The next stop command from last cycle's ``u_prev`` at the wheel matrix ``t`` (caster angles now)."""
        p = np.asarray(u_prev, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            p = np.zeros(3)
        c = decel_step(p, self.step_mps, self.lever_m)
        if in_box(c, t, self.w_max):
            return self._done(c, "ramp")
        if self.solver is not None and np.all(np.isfinite(t)):
            try:
                sol = self.solver.solve(stop_problem(p, t, self.w_max, self.step_mps, self.lever_m))
            except Exception:  # a solver bug must not stop the stop: the box-first step below
                sol = None
            if sol is not None and sol.found:
                x = np.array(sol.x[:3], dtype=float)
                if (
                    np.all(np.isfinite(x))
                    and in_box(x, t, self.w_max)
                    and within_decel(x, p, self.step_mps, self.lever_m)
                ):
                    return self._done(x, "projected")
        g, h = wheel_box(t, self.w_max)
        u, _ = scale_into(c, g, h)
        return self._done(u, "box_first")

    def _done(self, u: Array, how: str) -> Array:
        self.counts[how] += 1
        self.last = how
        return u
