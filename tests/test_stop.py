"""The safe stop's step (walker_qp/stop.py): deceleration bound and wheel box together (issue #12).

The 1 h soak found a stop whose command changed by 0.00504 m/s in one cycle against the
0.005 m/s bound: the wheel-box scaling at fast caster rotation added to the ramp.  These
properties check the step over wide states (caster angles, caster rates up to 14 rad/s,
speeds up to the box, every accepted deceleration and rate): the wheel box always holds,
and the deceleration bound holds whenever any command can satisfy both — decided by an
independent LP (scipy's HiGHS) on the same rows.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import assume, event, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from walker_qp.config import WalkerConfig
from walker_qp.controller import Controller
from walker_qp.kinematics import Kinematics
from walker_qp.stop import STOP_MARGIN, StopStep, decel_step, stop_problem
from walker_qp.types import Measurement

CFG = WalkerConfig()
KIN = Kinematics(CFG.geometry)
W = CFG.limits.wheel_speed_max_mps
L = CFG.geometry.asoc_distance_l_m

angles = st.floats(-math.pi, math.pi)
unit = st.floats(-1.0, 1.0)


def lp_margin(p: np.ndarray, t: np.ndarray, step: float) -> float:
    """Smallest ``max_r |T_r u| / w'`` over the stop problem's deceleration rows, by HiGHS (< 1: both can hold)."""
    pr = stop_problem(p, t, W, step, L)
    w = pr.u[0]
    # variables (u, tau): min tau s.t. |T u| <= tau w', the polygon and yaw rows of the stop problem
    rows, rhs = [], []
    for r in t:
        rows += [[*r, -w], [*(-r), -w]]
        rhs += [0.0, 0.0]
    for a, lo, up in zip(pr.A[4:], pr.l[4:], pr.u[4:], strict=True):
        rows.append([*a, 0.0])
        rhs.append(up)
        if lo > -1e19:
            rows.append([*(-a), 0.0])
            rhs.append(-lo)
    res = linprog([0, 0, 0, 1], A_ub=rows, b_ub=rhs, bounds=[(None, None)] * 3 + [(0, None)], method="highs")
    assert res.status == 0, res.message
    return float(res.x[3])


def check_stop(p: np.ndarray, t1: np.ndarray, step: float) -> str:
    """One stop step from ``p`` at the wheel matrix ``t1``: the invariants, and how it was decided."""
    assume(np.all(np.isfinite(p)))  # a subnormal direction scaled to the box (a non-finite one: the last test)
    stop = StopStep(W, step, L)
    u = stop(p, t1)
    event(stop.last)
    assert np.all(np.isfinite(u))
    assert np.max(np.abs(t1 @ u)) <= W  # the wheel box, always
    du = u - p
    within = math.hypot(du[0], du[1]) <= step * (1 + 1e-12) and abs(du[2]) <= step / L * (1 + 1e-12)
    if stop.last == "ramp":  # the plain rate-limited step fitted: nothing changed
        assert np.array_equal(u, decel_step(p, step, L))
        assert within
        return stop.last
    margin = lp_margin(p, t1, step)
    if margin <= 1.0 - 1e-6:  # a command within both bounds exists: the step found one
        assert stop.last == "projected", margin
        assert within
    elif margin > 1.0 + 1e-6:  # none exists: the wheel box won, the cycle is marked
        assert stop.last == "box_first"
    return stop.last


@settings(max_examples=400, deadline=None)
@given(
    a1=angles,
    a2=angles,
    r1=st.floats(-3.0, 3.0) | st.floats(-14.0, 14.0),
    r2=st.floats(-3.0, 3.0) | st.floats(-14.0, 14.0),
    d=st.tuples(unit, unit, unit),
    speed=st.floats(0.97, 1.0) | st.floats(0.0, 1.0),  # mostly at the box's edge, where the casters matter
    decel=st.floats(0.1, 1.5) | st.floats(0.1, 20.0),
    rate_hz=st.floats(100.0, 1000.0),
)
def test_a_stop_while_the_casters_turn_keeps_the_wheel_box_and_the_deceleration_bound_whenever_both_can_hold(
    a1: float,
    a2: float,
    r1: float,
    r2: float,
    d: tuple[float, float, float],
    speed: float,
    decel: float,
    rate_hz: float,
) -> None:
    """Last cycle's command inside the box at the old caster angles; the casters turn at up to 14 rad/s."""
    dt = 1.0 / rate_hz
    t0 = KIN.wheel_matrix(np.array([a1, a2]))
    p = np.array(d, dtype=float) * np.array([1.0, 1.0, 1.0 / L])
    n = float(np.max(np.abs(t0 @ p)))
    p = p * (speed * W / n) if n > 0 else np.zeros(3)
    check_stop(p, KIN.wheel_matrix(np.array([a1 + r1 * dt, a2 + r2 * dt])), decel * dt)


@settings(max_examples=400, deadline=None)
@given(
    a1=angles,
    a2=angles,
    d=st.tuples(unit, unit, unit),
    over=st.floats(0.0, 0.03),
    decel=st.floats(0.1, 1.5) | st.floats(0.1, 20.0),
    rate_hz=st.floats(100.0, 1000.0),
)
def test_a_stop_from_just_outside_the_box_finds_the_command_within_both_bounds_whenever_one_exists(
    a1: float, a2: float, d: tuple[float, float, float], over: float, decel: float, rate_hz: float
) -> None:
    """The edge case itself: last cycle's command up to 3 % outside the box at the caster angles now,
    where the plain step leaves the box and a step in another direction may still fit."""
    t1 = KIN.wheel_matrix(np.array([a1, a2]))
    p = np.array(d, dtype=float) * np.array([1.0, 1.0, 1.0 / L])
    n = float(np.max(np.abs(t1 @ p)))
    # a direction of subnormal size would scale by inf (inf * 0 = NaN): taken as rest
    p = p * ((1.0 + over) * W / n) if n > 1e-300 else np.zeros(3)
    check_stop(p, t1, decel / rate_hz)


def test_the_stop_step_moves_within_the_disc_not_only_the_polygon() -> None:
    """The polygon is inscribed: every point it admits is within the true step (radius s)."""
    p = np.array([0.3, -0.2, 0.5])
    pr = stop_problem(p, KIN.wheel_matrix(np.array([0.1, 0.2])), W, 0.005, L)
    normals, bound = pr.A[4:-1, :2], pr.u[4:-1] - pr.A[4:-1, :2] @ p[:2]
    # the polygon's vertices are the farthest points it admits
    k = len(normals)
    ang = np.arange(k) * 2 * math.pi / k
    apothem = float(bound[0])
    vertices = (apothem / math.cos(math.pi / k)) * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    assert np.all(normals @ vertices.T <= apothem * (1 + 1e-12) + 1e-15)
    assert np.max(np.hypot(vertices[:, 0], vertices[:, 1])) <= 0.005 * (1 - STOP_MARGIN) * (1 + 1e-12)


def test_a_controller_stop_at_fast_caster_rotation_stays_within_both_bounds() -> None:
    """The soak's case through the controller: a stop from the box's edge while the casters turn."""
    c = Controller(CFG)
    step = CFG.control.decel_mps2 * CFG.dt_s
    rng = np.random.default_rng(12)
    projected = 0
    for _ in range(200):
        a = rng.uniform(-math.pi, math.pi, 2)
        c.odometry.frame.set(float(a[0]), float(a[1]))
        t0 = c.odometry.frame.t.copy()
        p = rng.normal(size=3) * np.array([1.0, 1.0, 1.0 / L])
        p *= W / float(np.max(np.abs(t0 @ p)))
        c.u_prev = p
        da = rng.uniform(-1.8, 1.8, 2) * CFG.dt_s
        c.odometry.frame.set(float(a[0] + da[0]), float(a[1] + da[1]))
        cmd = c._safe_stop(0.0, ["bus_error"], 0.0)
        assert cmd.stop and np.max(np.abs(cmd.wheel_velocities_mps)) <= W
        u = np.asarray(cmd.velocity_base, dtype=float)
        if c.stop_step.last != "box_first":
            assert math.hypot(*(u[:2] - p[:2])) <= step * (1 + 1e-12)
            assert "stop_decel_exceeded" not in c.record["faults"]
        else:
            assert "stop_decel_exceeded" in c.record["faults"]
        projected += c.stop_step.last == "projected"
    assert projected > 0  # the states the soak found are among them


def test_a_stop_from_a_nonsense_command_is_a_stop_inside_the_box() -> None:
    c = Controller(CFG)
    c.u_prev = np.array([math.nan, 1e300, -math.inf])
    cmd = c.step(Measurement(t_s=0.0, wrench_base=np.zeros(3), wheel_positions_m=np.zeros(4), age_s=5.0))
    assert cmd.stop and np.all(np.isfinite(cmd.velocity_base))
    assert np.max(np.abs(cmd.wheel_velocities_mps)) <= W
