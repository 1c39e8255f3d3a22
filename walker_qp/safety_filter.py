"""Per-cycle QP safety filter (DESIGN.md 'The per-cycle QP'), in scaled form.

Decision ``z = [v_x, v_y, Omega, sigma_x, sigma_y]``: the base-frame twist for
the next cycle and the tunnel law's *velocity residual* ``sigma`` [m/s] per
world axis.  Cost::

    1/2 (u - u_ref)' W (u - u_ref) + 1/2 rho W_xy r |sigma|^2 + 1/2 lambda |u - u_prev|^2

with ``rho`` (``qp.tunnel_weight``) dimensionless and ``r`` the release ramp in
``[0, 1]``.  Rows (fixed layout so backends only ever update values), every row
in m/s:

===========  ========================================================  ==========
rows         meaning                                                   kind
===========  ========================================================  ==========
0-3          ``-w_max <= T(alpha) u <= w_max`` (eqs 4.4, 4.6)          hard
4-5          tunnel law ``R(psi) u_xy - sigma = v_tunnel``,            soft (eq.)
             eqs 7.26-7.29 divided by their gain ``c``
6..6+N-1     ``n_k . F_sup(u) <= F_max cos(pi/N)`` (section 7.2.1.1),  hard
             divided by ``|n_k . dF_sup/du|``
===========  ========================================================  ==========

The unscaled law ``c v+ - s = F + (M0/dt) v - K (p - p*)`` (``s`` in newtons,
``c = M0/dt + b0 + b + K dt`` ~ 1.3e4 N s/m) is the same row divided by ``c``:
``sigma = s / c``, ``v_tunnel`` the closed-form tunnel-law velocity, and
``rho W = rho_N c^2`` (``rho_N`` the old weight in 1/N^2).  Same optimum, a
well-conditioned KKT system (docs/qp-and-solvers.md, "Scaling").

Rows 4.. are free (infinite bounds, zero coefficients) while the tunnel is off.
``u = 0`` satisfies every hard row whenever the anchor is kept within reach
(:func:`walker_qp.tunnel.drag_anchor`), so the problem is feasible by
construction.  Whatever the solver returns, :func:`enforce_hard_limits` makes
the command that leaves the filter satisfy the hard rows exactly.
"""

from __future__ import annotations

import math
import operator
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

import solvers
from solvers import Backend, Problem
from solvers.base import INF, halfspace_violation, silenced_c_stdout, timed
from walker_qp.config import WalkerConfig
from walker_qp.errors import ConfigError, SolverNotAvailableError
from walker_qp.log import logger
from walker_qp.tunnel import (
    closed_form_velocity,
    polygon_apothem,
    polygon_normals,
    support_force_gain,
    tunnel_gain,
    tunnel_rhs,
)

Array = NDArray[np.float64]

N_VARS = 5
WHEEL_ROWS = slice(0, 4)
TUNNEL_ROWS = slice(4, 6)


@dataclass
class TunnelInputs:
    """What the tunnel rows need, all in the world frame of the latched anchor.

    Attributes
    ----------
    ramp
        1 while supporting/holding, falling to 0 while releasing [-].
    heading_rad
        Platform heading ``psi`` (base -> world rotation).
    position_m, velocity_mps
        Estimated platform position and velocity, world ``(x, y)``.
    anchor_m
        Latched ``(x*, y*)`` (eq 7.28-7.29).
    force_n
        User's force at the handle, world ``(F_x, F_y)``.
    stiffness_n_m, damping_ns_m
        Per-axis ``K`` and ``b`` of the support law (eq 7.28-7.29; the safety
        zone's eq 7.6 uses ``K = b = 0`` forward and ``b+-`` laterally).
    """

    ramp: float
    heading_rad: float
    position_m: Array
    velocity_mps: Array
    anchor_m: Array
    force_n: Array
    stiffness_n_m: Array
    damping_ns_m: Array


#: Placeholder of a :class:`FilterResult` field that :meth:`SafetyFilter.filter` always sets before
#: it returns (saves allocating arrays that are replaced anyway; never seen by a caller).
_PENDING: Array = np.zeros(0)
_PENDING.setflags(write=False)


@dataclass(slots=True)
class FilterResult:
    """One cycle's safety-filter outcome (all of it goes to the cycle log)."""

    command: Array
    source: str  # "qp", "secondary" (the primary was rejected) or "fallback"
    reason: str = ""  # why the primary's answer was rejected ('' when accepted)
    secondary_reason: str = ""  # why the secondary's was (fallback only)
    solve_us: float = 0.0
    build_us: float = 0.0
    iterations: int = 0
    slack_n: Array = field(default_factory=lambda: np.zeros(2))
    scale: float = 1.0
    hard_violation: float = 0.0
    status: str = ""


#: Below this magnitude (the point's Euclidean norm) the guard's products ``G x`` of a solver's point
#: cannot overflow (``|G|`` entrywise at most the wheel matrix's, a few units, or 1 for a slip face):
#: larger finite points take :func:`solvers.base.halfspace_violation`, which silences the overflow.
_SMALL_POINT = 1e150

#: Relative margin the ratio-test guard keeps inside every hard row, so that the support
#: force and wheel speeds recomputed from the command by other code (other rounding) still
#: hold: 1e-9 of the bound is ~1e-7 N on the slip rows, far above float rounding (~1e-14 N).
GUARD_MARGIN = 1e-9


def wheel_box(t: Array, w_max: float) -> tuple[Array, Array]:
    """The wheel box ``-w_max <= T u <= w_max`` as half-spaces ``G u <= h`` (eqs 4.4, 4.6)."""
    return np.vstack([t, -t]), np.full(2 * t.shape[0], w_max)


def scale_into(u: Array, g: Array, h: Array, margin: float = GUARD_MARGIN) -> tuple[Array, float]:
    """Scale ``u`` towards 0 (a ratio test) until every hard row holds with a margin: ``g_r u <= (1 - margin) h_r``.

    Every hard row has ``h >= 0`` (``u = 0`` feasible), so ``lambda u`` with
    ``lambda = min(1, min_r (1 - margin) h_r / (g_r . u))`` satisfies all of them
    (the set is convex and contains 0); a final loop absorbs rounding.

    Returns
    -------
    (u_safe, lambda)
    """
    if not np.all(np.isfinite(u)):
        return np.zeros_like(u), 0.0
    hm = h * (1.0 - margin)
    gu = g @ u
    over = gu > hm
    if not np.any(over):
        return u, 1.0
    return _ratio_test(hm, gu, over, lambda lam: lam * u, g, hm)


def _ratio_test(
    slack: Array, gd: Array, over: NDArray[np.bool_], point: Callable[[float], Array], g: Array, hm: Array
) -> tuple[Array, float]:
    """The largest ``mu`` in [0, 1] with ``g_r point(mu) <= hm_r`` on every row, the point moving by
    ``gd`` per unit of ``mu`` against each row's ``slack`` (``over``: the rows it would cross at 1;
    at least one); a final loop absorbs rounding.  The one ratio test of :func:`scale_into` (towards
    0) and :func:`step_into` (along a step)."""
    mu = max(0.0, min(1.0, float(np.min(slack[over] / gd[over]))))
    out = point(mu)
    while mu > 0.0 and np.any(g @ out > hm):  # rounding in g @ point(mu): shrink until exact
        mu = mu * (1.0 - 1e-9) if mu > 1e-300 else 0.0
        out = point(mu)
    return out, mu


def step_into(u_from: Array, u_to: Array, g: Array, h: Array, margin: float = GUARD_MARGIN) -> tuple[Array, float]:
    """The farthest point of the segment from ``u_from`` to ``u_to`` inside the hard rows (a ratio test).

    ``u_from + mu (u_to - u_from)`` with the largest ``mu`` in [0, 1] such that
    ``g_r u <= (1 - margin) h_r`` for every row.  The QP fallback's step: ``u_from`` is last
    cycle's command and ``u_to`` the rate-limited step from it, so every point of the segment is
    within the deceleration bound, and the result keeps both bounds -- where :func:`scale_into`
    (towards 0) could add to the step (the safe stop's finding, :mod:`walker_qp.stop`).  When
    ``u_from`` is itself outside the rows (the caster angles or the slip polygon moved under it) no
    point of the segment need be inside: the hard rows win, ``scale_into(u_to)``, ``mu = nan``.

    Returns
    -------
    (u_safe, mu)
    """
    if not (np.all(np.isfinite(u_from)) and np.all(np.isfinite(u_to))):
        return scale_into(u_to, g, h, margin)[0], math.nan
    hm = h * (1.0 - margin)
    gf = g @ u_from
    if np.any(gf > hm):
        return scale_into(u_to, g, h, margin)[0], math.nan
    d = u_to - u_from
    gd = g @ d
    slack = hm - gf
    over = gd > slack
    if not np.any(over):
        return u_to, 1.0
    return _ratio_test(slack, gd, over, lambda mu: u_from + mu * d, g, hm)  # mu = 0 is u_from, inside


def enforce_hard_limits(
    u: Array, t: Array, w_max: float, problem: Problem | None = None, halfspaces: tuple[Array, Array] | None = None
) -> tuple[Array, float]:
    """``u`` scaled into the hard rows: ``halfspaces`` (this cycle's ``problem.hard_halfspaces()``,
    computed once by the caller) or those of ``problem`` when given, else the wheel box alone (the
    safe stop, which has no QP); see :func:`scale_into`.  The hard rows involve the twist only, so
    the first three columns are used."""
    if halfspaces is None and problem is not None:
        halfspaces = problem.hard_halfspaces(3)
    g, h = halfspaces if halfspaces is not None else wheel_box(t, w_max)
    return scale_into(u, g[:, :3], h)


class HardRows:
    """This cycle's hard rows as half-spaces ``G x <= h``, in arrays allocated once (issue #13).

    The same half-spaces as :meth:`solvers.base.Problem.hard_halfspaces` -- each finite side of
    each hard row: both sides of the wheel box (rows 0-3), the upper side of each slip-polygon
    face in use (rows 6.. while the tunnel is on) -- in another order: the wheel rows' upper
    sides, their lower sides, then the faces.  That changes no number: :meth:`violation` is a
    max and :meth:`enforce` a ratio test (a min) over rows, each row's product comes from the
    same BLAS call on the same values, and every elementwise step is the one
    :func:`solvers.base.halfspace_violation` and :func:`scale_into` take
    (``tests/test_hard_rows.py`` checks both bit for bit).  What it saves is the masking,
    stacking and temporaries of building and reading them (~10 small numpy calls per use).

    Parameters
    ----------
    n_vars
        Columns of ``G`` (the QP's variables: the twist and the slacks).
    wheel_rows, poly_rows
        The wheel-box rows (always hard, both bounds finite) and the slip-polygon rows
        (hard while the tunnel is on, lower bound ``-INF``) of the builder's layout.
    margin
        The guard's relative margin (:data:`GUARD_MARGIN`).
    """

    def __init__(self, problem: Problem, wheel_rows: slice, poly_rows: slice, margin: float = GUARD_MARGIN) -> None:
        a, lo, up = problem.A, problem.l, problem.u
        self.problem = problem
        nw = wheel_rows.stop - wheel_rows.start
        npoly = poly_rows.stop - poly_rows.start
        # the builder writes the wheel box's bounds once (they never change): read them once here
        if not (np.all(np.abs(up[wheel_rows]) < INF) and np.all(np.abs(lo[wheel_rows]) < INF)):
            raise ValueError("the wheel rows' bounds must be finite")
        self.margin = margin
        rows = 2 * nw + npoly
        self.g = np.zeros((rows, problem.n))
        self.h = np.zeros(rows)
        self.h[:nw], self.h[nw : 2 * nw] = up[wheel_rows], -lo[wheel_rows]
        self._denom = np.maximum(1.0, np.abs(self.h))  # max(1, |h|): the violation's scale
        # the wheel box's sides share one bound (+-w_max): its rows' largest violation is that of its
        # largest product (see :meth:`violation`); None for a box whose sides differ
        hw, dw = self.h[: 2 * nw].tolist(), self._denom[: 2 * nw].tolist()
        self._wheel_hd = (hw[0], dw[0]) if hw[0] > 0.0 and hw == [hw[0]] * len(hw) and dw == [dw[0]] * len(dw) else None
        self._hm = self.h * (1.0 - margin)  # the guard's bound
        self._gx = np.zeros(rows)
        self._over = np.zeros(rows, dtype=bool)
        # views made once: of the problem's rows, and of these arrays per row count in use
        self._a_w, self._a_p, self._up_p = a[wheel_rows], a[poly_rows], up[poly_rows]
        self._g_up, self._g_lo, self._g_p = self.g[:nw], self.g[nw : 2 * nw], self.g[2 * nw :]
        self._h_p, self._d_p, self._hm_p = self.h[2 * nw :], self._denom[2 * nw :], self._hm[2 * nw :]
        self._poly0 = poly_rows.start
        self._hard = problem.hard_rows
        self._arrays = (a, lo, up, problem.hard_rows)  # the views above are of these very arrays
        self._views: dict[int, tuple[Array, ...]] = {}
        self.k = 2 * nw  # rows in use this cycle
        self._n = problem.n  # columns of G
        self._base = 2 * nw
        self._set_k(self._base)

    def _set_k(self, k: int) -> None:
        v = self._views.get(k)
        if v is None:
            g = self.g[:k]
            v = self._views[k] = (g, g[:, :3], self.h[:k], self._denom[:k], self._hm[:k], self._gx[:k], self._over[:k])
        self.k = k
        self._g, self._g3, self._h, self._d, self._hmk, self._gxk, self._overk = v
        self._refresh_rows()

    @property
    def g_k(self) -> Array:
        """This cycle's ``G`` (a view: the rows in use)."""
        return self._g

    @property
    def h_k(self) -> Array:
        """This cycle's ``h`` (a view)."""
        return self._h

    def _refresh_rows(self) -> None:
        """The rows' bounds and scales as floats (refreshed with the faces)."""
        self._hm_rows = self._hmk.tolist()  # the guard's bounds
        self._h_rows, self._d_rows = self._h.tolist(), self._d.tolist()  # the violation's

    def update(self, problem: Problem) -> tuple[Array, Array]:
        """Read this cycle's hard rows off the builder's ``problem``; return ``(G, h)`` (views)."""
        arrays = self._arrays
        if problem is not self.problem or not (
            problem.A is arrays[0]
            and problem.l is arrays[1]
            and problem.u is arrays[2]
            and problem.hard_rows is arrays[3]
        ):  # the views would be stale: refuse (the controller then stops safely) rather than guard old rows
            raise ValueError("HardRows reads the arrays of the builder's problem it was made for")
        self._g_up[...] = self._a_w
        np.negative(self._a_w, out=self._g_lo)
        hard = self._hard
        k = self._base
        if hard is not None and hard[self._poly0]:  # the faces are hard together (the tunnel is on)
            faces = self._up_p
            if all(map(INF.__gt__, faces.tolist())):  # every face in use (< INF, no NaN): the usual case
                self._g_p[...] = self._a_p
                h = self._h_p
                h[...] = faces
                k += h.shape[0]
                d = self._d_p
            else:  # faces freed along an axis with no support force (the safety zone's forward axis)
                keep = np.flatnonzero(faces < INF)
                n = keep.size
                self._g_p[:n] = self._a_p[keep]
                h = self._h_p[:n]
                h[...] = faces[keep]
                k += n
                d = self._d_p[:n]
            np.abs(h, out=d)
            np.maximum(1.0, d, out=d)
            np.multiply(h, 1.0 - self.margin, out=self._hm_p[: h.shape[0]])
        if k != self.k:
            self._set_k(k)
        if k > self._base:
            self._refresh_rows()
        return self._g, self._h

    def violation(self, x: Array) -> float:
        """:func:`solvers.base.halfspace_violation` of this cycle's rows at ``x`` (same number).

        With the wheel box alone (the tunnel off) every row has the same bound ``h`` and scale ``d``:
        ``v -> (v - h) / d`` rounds monotonically (``d > 0``), so the largest row's violation is that
        of the largest product, ``(max_r g_r x - h) / d``, the same float (``h > 0``: no signed zero
        to tell apart), and the rows' finiteness is their products' (``h``, ``d`` finite, ``d >= 1``).
        """
        gx = self._gxk
        n = self._n
        np.dot(self._g, x if x.shape[0] == n else x[:n], out=gx)  # the same product (x[:n] is x then)
        wheel = self._wheel_hd
        if wheel is not None and self.k == self._base:
            g = gx.tolist()
            if math.isfinite(sum(g)):
                return (max(g) - wheel[0]) / wheel[1]
            return halfspace_violation(self._g, self._h, x)
        # (G x - h) / max(1, |h|) per row in floats (the two elementwise operations numpy made), and a
        # Python max of a few floats: exact, and a fraction of numpy's calls and reduction
        rows = list(map(operator.truediv, map(operator.sub, gx.tolist(), self._h_rows), self._d_rows))
        if math.isfinite(sum(rows)):
            return max(rows)
        # a non-finite x makes every row NaN or inf (its zero coefficients too): the general function
        return halfspace_violation(self._g, self._h, x)

    def step_within(self, u_from: Array, u_to: Array) -> Array:
        """:func:`step_into` on this cycle's rows (the QP fallback's step, within both bounds)."""
        return step_into(u_from, u_to, self._g3, self._h, self.margin)[0]

    def enforce(self, u: Array) -> tuple[Array, float]:
        """:func:`scale_into` of the twist ``u`` on this cycle's rows (same result; no scaling: no copy)."""
        u0, u1, u2 = u.tolist()
        if not math.isfinite(u0 + u1 + u2):  # NaN, inf or overflow: the general function decides
            return scale_into(u, self._g3, self._h, self.margin)
        np.dot(self._g3, u, out=self._gxk)
        if not any(map(operator.gt, self._gxk.tolist(), self._hm_rows)):  # = np.any(g @ u > (1 - m) h)
            return u, 1.0
        return scale_into(u, self._g3, self._h, self.margin)  # a limit binds (rare): the ratio test itself


class QPBuilder:
    """Writes the per-cycle QP into preallocated arrays (no allocation per cycle).

    Parameters
    ----------
    cfg
        Whole configuration (QP weights, limits, tunnel, admittance, rate).
    """

    def __init__(self, cfg: WalkerConfig) -> None:
        self.cfg = cfg
        q, lim = cfg.qp, cfg.limits
        self.dt_s = cfg.dt_s
        self.sides = lim.polygon_sides
        self.m = 6 + self.sides
        self.poly_rows = slice(6, 6 + self.sides)
        self.w_diag = np.array([q.weight_xy, q.weight_xy, q.weight_yaw])
        self.smoothing = q.smoothing
        #: dimensionless tunnel weight rho, or None when the deprecated newton weight is set
        self.rho_n = q.slack_weight_rho if q.slack_weight_rho > 0.0 else None
        self.rho = q.tunnel_weight
        if self.rho_n is not None:
            logger.info(
                "qp.slack_weight_rho = %g 1/N^2 (deprecated) replaces qp.tunnel_weight: "
                "slack weight rho_N c_i^2 per axis",
                self.rho_n,
            )
        self.w_max = lim.wheel_speed_max_mps
        self.normals = polygon_normals(self.sides)
        self.apothem_n = polygon_apothem(lim.slip_force_max_n, self.sides)
        self.max_spring_force_n = lim.anchor_force_fraction * self.apothem_n
        self.problem = Problem(
            P=np.zeros((N_VARS, N_VARS)),
            q=np.zeros(N_VARS),
            A=np.zeros((self.m, N_VARS)),
            l=np.zeros(self.m),
            u=np.zeros(self.m),
            hard_rows=np.zeros(self.m, dtype=bool),
        )
        assert self.problem.hard_rows is not None
        self.problem.hard_rows[WHEEL_ROWS] = True
        self.tunnel_active = False
        # this cycle's tunnel-law gains c_x, c_y [N s/m] as floats (:attr:`tunnel_c`)
        self._c = (0.0, 0.0)
        self._sigma_w_off = self.rho * q.weight_xy if self.rho_n is None else 1.0
        # constant parts of the layout, written once: the wheel box bounds and the
        # free tunnel/polygon rows (rows 4.. hold zeros and infinite bounds while off)
        pr = self.problem
        pr.l[WHEEL_ROWS] = -self.w_max
        pr.u[WHEEL_ROWS] = self.w_max
        pr.l[TUNNEL_ROWS.start :] = -INF
        pr.u[TUNNEL_ROWS.start :] = INF
        pr.P[3, 3] = pr.P[4, 4] = self._sigma_w_off
        self._w = tuple(float(w) for w in self.w_diag)
        # preallocated views and scratch arrays of the hot path (build() allocates no arrays)
        self._q_u = pr.q[:3]
        self._a_wheel = pr.A[WHEEL_ROWS, :3]
        self._a_poly_x, self._a_poly_y = pr.A[self.poly_rows, 0], pr.A[self.poly_rows, 1]
        self._u_poly = pr.u[self.poly_rows]
        self._gd = np.zeros((2, 3))  # [diag(b + K dt) R(psi) | K (p - p*)]: support force = G u_xy + d
        self._ngd = np.zeros((self.sides, 3))  # normals @ _gd
        self._ngd_x, self._ngd_y, self._ngd_d = self._ngd[:, 0], self._ngd[:, 1], self._ngd[:, 2]
        self._nsq = self.normals**2
        self._g2 = np.zeros(2)
        self.poly_row_norm = np.zeros(self.sides)
        self._neg_w = -self.w_diag
        self._tmp3 = np.zeros(3)
        #: this cycle's hard half-spaces, read off the problem once per cycle by the safety filter
        self.hard = HardRows(pr, WHEEL_ROWS, self.poly_rows)

    def build(self, u_ref: Array, u_prev: Array, t: Array, tunnel: TunnelInputs | None) -> Problem:
        """Fill the QP for this cycle and return it (the same object every cycle).

        Parameters
        ----------
        u_ref
            Admittance reference twist ``(m/s, m/s, rad/s)``, base frame.
        u_prev
            Twist sent last cycle.
        t
            Wheel matrix ``T(alpha)`` (4, 3) at the current caster angles.
        tunnel
            Tunnel inputs, or None while the tunnel is off.
        """
        pr = self.problem
        P, A, l, u = pr.P, pr.A, pr.l, pr.u
        # cost: W + lambda I on u; q_u = -(W u_ref + lambda u_prev)
        lam = self.smoothing
        wx, wy, wz = self._w
        P[0, 0], P[1, 1], P[2, 2] = wx + lam, wy + lam, wz + lam
        np.multiply(self._neg_w, u_ref, out=self._q_u)
        if lam:
            np.multiply(u_prev, -lam, out=self._tmp3)
            self._q_u += self._tmp3
        # wheel box (hard, always): -w_max <= T u <= w_max (bounds are constant)
        self._a_wheel[...] = t
        active = tunnel is not None and tunnel.ramp > 0.0
        if active != self.tunnel_active:
            self.tunnel_active = active
            assert pr.hard_rows is not None
            pr.hard_rows[self.poly_rows] = active
            if not active:  # back to free rows: zero coefficients, infinite bounds
                A[TUNNEL_ROWS.start :] = 0.0
                l[TUNNEL_ROWS] = -INF
                u[TUNNEL_ROWS.start :] = INF
                P[3, 3] = P[4, 4] = self._sigma_w_off
                self._c = (0.0, 0.0)
        if not active:
            return pr
        assert tunnel is not None
        c, s = math.cos(tunnel.heading_rad), math.sin(tunnel.heading_rad)
        adm = self.cfg.admittance
        m0, b0, dt = adm.mass_kg, adm.damping_ns_m, self.dt_s
        kx, ky = float(tunnel.stiffness_n_m[0]), float(tunnel.stiffness_n_m[1])
        bx, by = float(tunnel.damping_ns_m[0]), float(tunnel.damping_ns_m[1])
        px, py = float(tunnel.position_m[0]), float(tunnel.position_m[1])
        ax_, ay_ = float(tunnel.anchor_m[0]), float(tunnel.anchor_m[1])
        # tunnel law, soft, divided by its gain c (eq 7.26-7.27): R u_xy - sigma = rhs / c
        cx, cy = tunnel_gain(m0, b0, bx, kx, dt), tunnel_gain(m0, b0, by, ky, dt)
        self._c = (float(cx), float(cy))
        if self.rho_n is None:
            P[3, 3] = P[4, 4] = self.rho * wx * tunnel.ramp
        else:  # deprecated newton weight: 1/2 rho_N |s|^2 = 1/2 rho_N c^2 |sigma|^2, exactly
            P[3, 3], P[4, 4] = self.rho_n * cx * cx * tunnel.ramp, self.rho_n * cy * cy * tunnel.ramp
        A[4, 0], A[4, 1] = c, -s
        A[5, 0], A[5, 1] = s, c
        A[4, 3] = A[5, 4] = -1.0
        rx = tunnel_rhs(float(tunnel.force_n[0]), float(tunnel.velocity_mps[0]), px, ax_, m0, kx, dt)
        ry = tunnel_rhs(float(tunnel.force_n[1]), float(tunnel.velocity_mps[1]), py, ay_, m0, ky, dt)
        l[4] = u[4] = rx / cx
        l[5] = u[5] = ry / cy
        # slip polygon, hard: n_k . (diag(b + K dt) R u_xy + K (p - p*)) <= F_max cos(pi/N),
        # row k divided by |n_k . diag(b + K dt) R| = |(n_kx g_x, n_ky g_y)| (R is a rotation),
        # so each row reads in m/s; one product N [G | d] with G = diag(b + K dt) R, d = K (p - p*)
        gx, gy = support_force_gain(bx, kx, dt), support_force_gain(by, ky, dt)
        gd = self._gd
        gd[0, 0], gd[0, 1], gd[0, 2] = gx * c, -gx * s, kx * (px - ax_)
        gd[1, 0], gd[1, 1], gd[1, 2] = gy * s, gy * c, ky * (py - ay_)
        nw = self._ngd
        np.dot(self.normals, gd, out=nw)
        self._g2[0], self._g2[1] = gx * gx, gy * gy
        rn = self.poly_row_norm
        np.dot(self._nsq, self._g2, out=rn)
        np.sqrt(rn, out=rn)
        floor = 1e-9 * max(gx, gy, 1.0)
        np.maximum(rn, floor, out=rn)
        np.subtract(self.apothem_n, self._ngd_d, out=self._u_poly)
        self._u_poly /= rn
        np.divide(self._ngd_x, rn, out=self._a_poly_x)
        np.divide(self._ngd_y, rn, out=self._a_poly_y)
        if min(gx, gy) <= floor:  # no force along an axis (the safety zone's forward axis): the faces
            # normal to it cannot be reached by F_sup (n . d <= apothem by drag_anchor), so free them
            # rather than hand solvers a zero row with a bound of ~1e8
            for k in range(self.sides):
                if rn[k] <= floor:
                    self._a_poly_x[k] = self._a_poly_y[k] = 0.0
                    self._u_poly[k] = INF
        return pr

    @property
    def tunnel_c(self) -> Array:
        """This cycle's tunnel-law gains ``c_x, c_y`` [N s/m] (slack in newtons = c * sigma; 0 while off)."""
        return np.array(self._c)

    def slack_n(self, sigma: Sequence[float] | Array) -> Array:
        """The tunnel slack in newtons, ``s = c sigma`` (the unscaled law's residual)."""
        c0, c1 = self._c
        return np.array([c0 * float(sigma[0]), c1 * float(sigma[1])])


#: ``qp.secondary`` / ``qp.solver`` names -> solver registry names (and the options from config).
REGISTRY_NAMES: dict[str, str] = {"quadprog": "qpsolvers:quadprog", "clarabel": "qpsolvers:clarabel"}


def make_backend(cfg: WalkerConfig, name: str | None = None) -> Backend:
    """The QP backend named by config (``qp.solver``, or ``name``), with its configured options.

    Raises
    ------
    walker_qp.errors.SolverNotAvailableError
        If the backend (or its package) is not installed; the message names the package.
    """
    name = name or cfg.qp.solver
    opts: dict[str, object] = {}
    if name == "osqp":
        q = cfg.qp
        opts = {
            "eps_abs": q.osqp_eps_abs,
            "eps_rel": q.osqp_eps_rel,
            "polishing": q.osqp_polish,
            "max_iter": q.osqp_max_iter,
        }
    try:
        return solvers.get_backend(REGISTRY_NAMES.get(name, name), **opts)
    except solvers.SolverNotAvailableError as e:
        raise SolverNotAvailableError(str(e)) from e


def make_secondary(cfg: WalkerConfig) -> Backend | None:
    """The certified second solver of ``qp.secondary`` (None for ``"none"``).

    Raises
    ------
    walker_qp.errors.ConfigError
        If it is the primary itself (it would fail the same way).
    """
    name = cfg.qp.secondary
    if name == "none":
        return None
    if name == "auto":  # a named dependency, always installed, and another algorithm than the primary's
        name = "daqp" if cfg.qp.solver == "osqp" else "osqp"
    if REGISTRY_NAMES.get(name, name) == REGISTRY_NAMES.get(cfg.qp.solver, cfg.qp.solver):
        raise ConfigError(f"qp.secondary = {name!r} is qp.solver itself; name a different backend or 'none'")
    return make_backend(cfg, name)


@dataclass
class FilterStats:
    """What the filter did, counted by reason (the keys are the reason before its ':')."""

    primary_rejected: dict[str, int] = field(default_factory=dict)
    secondary_used: int = 0
    secondary_rejected: dict[str, int] = field(default_factory=dict)
    fallbacks: int = 0

    @staticmethod
    def count(d: dict[str, int], reason: str) -> None:
        key = reason.split(":")[0]
        d[key] = d.get(key, 0) + 1


def rate_limited_step(u_prev: Array, target: Array, step_mps: float, lever_m: float) -> Array:
    """The move from ``u_prev`` towards ``target`` within the deceleration bound [m/s, m/s, rad/s].

    ``|du_xy| <= step_mps`` (the direction kept) and ``|dOmega| <= step_mps / lever_m`` (the ASOC
    lever ``l'`` turns the yaw rate into m/s); a non-finite ``u_prev`` or ``target`` counts as rest.
    One home for the QP fallback (:meth:`SafetyFilter.fallback`) and the safe stop
    (:func:`walker_qp.stop.decel_step`).
    """
    cand = target if np.all(np.isfinite(target)) else np.zeros(3)
    prev = u_prev if np.all(np.isfinite(u_prev)) else np.zeros(3)
    if max(map(abs, cand.tolist())) < _SMALL_STEP and max(map(abs, prev.tolist())) < _SMALL_STEP:
        return _rate_limited(prev, cand, step_mps, lever_m)
    # a finite target or command near the float limit: the same arithmetic, whose overflow (the
    # difference, its hypot) is then part of the answer, not a warning
    with np.errstate(over="ignore", invalid="ignore"):
        return _rate_limited(prev, cand, step_mps, lever_m)


#: Below this magnitude nothing in :func:`rate_limited_step` can overflow (``|d| < 2e300``).
_SMALL_STEP = 1e300


def _rate_limited(prev: Array, cand: Array, step_mps: float, lever_m: float) -> Array:
    """The arithmetic of :func:`rate_limited_step` on finite ``prev`` and ``cand``."""
    d = cand - prev
    n = float(np.hypot(d[0], d[1]))
    if n > step_mps:
        d[:2] *= step_mps / n
    lever = max(lever_m, 1e-3)
    d[2] = float(np.clip(d[2], -step_mps / lever, step_mps / lever))
    return prev + d


class SafetyFilter:
    """QP safety filter with a checked result, a certified second solver and a safe fallback.

    A solve that fails, returns non-finite values, exceeds the deadline or
    violates a hard row by more than the tolerance is rejected.  The second
    backend (``qp.secondary``) then solves the same QP within what is left of
    the deadline, and its answer passes the same checks; when it is rejected
    too (or there is none, or no time is left) the fallback is the candidate
    (closed-form tunnel law or the reference), rate-limited from the last
    command and cut where that step leaves the hard set (:func:`step_into`).  Whatever is sent passes
    :func:`enforce_hard_limits`.
    """

    def __init__(self, cfg: WalkerConfig, backend: Backend, secondary: Backend | str | None = "config") -> None:
        self.cfg = cfg
        self.backend = backend
        self.secondary = make_secondary(cfg) if isinstance(secondary, str) else secondary
        self.builder = QPBuilder(cfg)
        self.deadline_s = cfg.qp.solve_deadline_us * 1e-6
        self.tol = cfg.limits.hard_row_tolerance
        self.decel_step = cfg.control.decel_mps2 * cfg.dt_s
        self.last_problem: Problem | None = None
        self._x: list[float] = []  # the last judged point, as floats
        self.stats = FilterStats()
        self.warm_up()

    def warm_up(self) -> None:
        """Solve a dummy problem so the backends' one-off costs are not paid in a real cycle.

        The primary solves it twice: the first solve sets its workspace up, the second takes the
        update path every real cycle takes, whose first call on a new workspace costs several times
        a warm one (measured on DAQP, in memory at the default 200 Hz, load 2-4: the first real
        update ~49 us and solve ~27-41 us of CPU against ~15 and ~10 us at the second; see
        docs/outputs.md, "The first cycle's solve").  The dummy's optimum is the
        origin with no constraint active, so the second solve leaves the workspace's warm start as
        the first did (``benchmarks/records_bitwise.py``: the same numbers).  The secondary is
        warmed once per call, as before: it is solved at construction and again at each
        :meth:`walker_qp.controller.Controller.reset`, which does not reset it.
        """
        for b, times in ((self.backend, 2), (self.secondary, 1)):
            self._dummy_solves(b, times)

    def warm_primary(self) -> None:
        """One more dummy solve with the primary, on its update path (the run's loop calls it right
        before the first cycle, after the backend's start-up has left the caches cold: see
        :meth:`walker_qp.controller.Controller.warm_up`).  Only on a workspace the warm-up left:
        after a real solve it would replace that solve's warm start."""
        self._dummy_solves(self.backend, 1)

    def _dummy_solves(self, backend: Backend | None, times: int) -> None:
        """Solve the dummy problem ``times`` times (zero reference, no tunnel: the origin, no row active)."""
        if backend is None:
            return
        t = np.zeros((4, 3))
        t[:, 0] = 1.0
        try:
            with silenced_c_stdout():
                for _ in range(times):
                    backend.solve(self.builder.build(np.zeros(3), np.zeros(3), t, None))
        except Exception:
            pass

    def fallback(self, candidate: Array, u_prev: Array) -> Array:
        """Rate-limited move from ``u_prev`` towards ``candidate`` (deceleration bound)."""
        return rate_limited_step(u_prev, candidate, self.decel_step, self.cfg.geometry.asoc_distance_l_m)

    @staticmethod
    def _spent_by_raise(backend: Backend) -> float:
        """What a solve that raised spent of the deadline [s]: :func:`solvers.base.timed` (the thread's
        CPU time, the clock of :attr:`Solution.total_time`) since the backend's ``solve_started_s``;
        0 when it raised before its clock started."""
        started = getattr(backend, "solve_started_s", math.nan)
        return timed() - started if math.isfinite(started) else 0.0

    def _judge(self, backend: Backend, problem: Problem, budget_s: float, res: FilterResult) -> tuple[Any, str]:
        """Solve with ``backend`` and check the answer: ``(solution or None, rejection reason or '')``."""
        backend.solve_started_s = math.nan  # set by the backend's solve (a stale start would count twice)
        try:
            sol = backend.solve(problem)
        except Exception as e:  # a backend bug must not escape the control loop
            return None, f"solver exception: {type(e).__name__}: {e}"
        spent = sol.total_time
        res.solve_us += spent * 1e6
        res.iterations, res.status = sol.iterations, sol.status
        if not sol.found:
            return sol, f"solver failed: {sol.status}"
        xs = self._x = sol.x.tolist()  # the point as floats: the accepted path reads it (filter)
        if len(xs) != problem.n:  # a backend's bug, named here rather than met as an unpacking error
            return sol, f"solution of wrong size: {len(xs)} entries, expected {problem.n}"
        # |x| < 1e150 (math.hypot does not overflow; NaN or inf fail the test): every entry finite, and
        # G x cannot overflow (|G| <= max(|T|, 1) entrywise): one call in the usual case
        small = math.hypot(*xs) < _SMALL_POINT
        if not small and not all(map(math.isfinite, xs)):
            return sol, "non-finite solution"
        if spent > budget_s:
            return sol, f"deadline: {spent * 1e6:.0f} us > {budget_s * 1e6:.0f} us"
        # = solvers.base.halfspace_violation on the hard rows; a finite point near the float limit through
        # that function itself (the same number, its overflow silenced: a violation, not a warning)
        hard = self.builder.hard
        viol = hard.violation(sol.x) if small else halfspace_violation(hard.g_k, hard.h_k, sol.x)
        res.hard_violation = max(viol, 0.0)
        if not viol <= self.tol:  # NaN included
            return sol, f"hard row violated: {viol:.2e} > {self.tol:.0e}"
        return sol, ""

    def filter(
        self, u_ref: Array, u_prev: Array, t: Array, tunnel: TunnelInputs | None, candidate: Array | None = None
    ) -> FilterResult:
        """Solve this cycle's QP and return a command that satisfies the hard rows.

        Parameters
        ----------
        candidate
            What the fallback steers to (default: :meth:`fallback_target`).
        """
        b = self.builder
        t0 = time.perf_counter()
        problem = b.build(u_ref, u_prev, t, tunnel)
        t1 = time.perf_counter()
        self.last_problem = problem
        # positional, in the dataclass's field order (keywords cost a third more per call)
        res = FilterResult(_PENDING, "qp", "", "", 0.0, (t1 - t0) * 1e6, 0, _PENDING)
        # once a cycle, into preallocated arrays: the judge's check and the guard read the same rows
        b.hard.update(problem)  # = problem.hard_halfspaces(), rows in another order
        sol, reason = self._judge(self.backend, problem, self.deadline_s, res)
        if reason:
            res.reason = reason
            self.stats.count(self.stats.primary_rejected, reason)
            if self.secondary is not None:
                # what is left of the deadline, on the clock the deadline check itself reads (the
                # primary's reported solve time), so a replay that reproduces it decides the same
                # (a solve that raised: the thread's CPU time since it began, the deadline's clock)
                spent = sol.total_time if sol is not None else self._spent_by_raise(self.backend)
                left = self.deadline_s - spent
                if left > 0.0:
                    sol, why = self._judge(self.secondary, problem, left, res)
                else:
                    why = "deadline: no time left"
                if why:
                    res.secondary_reason = why
                    self.stats.count(self.stats.secondary_rejected, why)
                else:
                    res.source = "secondary"
                    self.stats.secondary_used += 1
        if reason and res.source != "secondary":  # neither solver's answer is usable
            res.source = "fallback"
            self.stats.fallbacks += 1
            target = self.fallback_target(u_ref, tunnel) if candidate is None else candidate
            prev = np.array(u_prev, dtype=float)
            # along the rate-limited step, not towards 0: the hard rows and the deceleration bound both hold
            u_cmd = b.hard.step_within(prev, self.fallback(np.array(target, dtype=float), prev))
            res.slack_n = np.zeros(2)
        else:
            assert sol is not None
            x0, x1, x2, x3, x4 = self._x  # sol.x as floats (_judge): the same numbers as np.array(sol.x[:3])
            u_cmd = np.array((x0, x1, x2))
            c0, c1 = b._c
            res.slack_n = np.array((c0 * x3, c1 * x4))  # = b.slack_n(sol.x[3:5])
        res.command, res.scale = b.hard.enforce(u_cmd)  # = enforce_hard_limits(u_cmd, t, w_max, problem)
        return res

    def fallback_target(self, u_ref: Array, tunnel: TunnelInputs | None) -> Array:
        """What the fallback steers to: the closed-form tunnel law (eqs 7.26-7.29) while the
        tunnel is on, the admittance reference otherwise; computed only when a solve is rejected."""
        if tunnel is None:
            return np.array(u_ref, dtype=float)
        adm = self.cfg.admittance
        v_next = np.asarray(
            closed_form_velocity(
                tunnel.force_n,
                tunnel.velocity_mps,
                tunnel.position_m,
                tunnel.anchor_m,
                adm.mass_kg,
                adm.damping_ns_m,
                tunnel.damping_ns_m,
                tunnel.stiffness_n_m,
                self.builder.dt_s,
            )
        )
        c, s = math.cos(tunnel.heading_rad), math.sin(tunnel.heading_rad)
        return np.array([c * v_next[0] + s * v_next[1], -s * v_next[0] + c * v_next[1], u_ref[2]])
