"""Safety properties over wide input ranges (hypothesis): whatever the state and the
forces, the command that leaves the controller is finite and inside the wheel-speed
box, and while the tunnel is on its support force is inside the slip polygon and the
80 N circle -- exactly, recomputed from the command the way the metrics do."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import solvers
from solvers.base import Backend, Problem, Solution
from walker_qp.config import WalkerConfig, merge
from walker_qp.controller import Controller
from walker_qp.kinematics import Kinematics
from walker_qp.safety_filter import SafetyFilter, TunnelInputs, enforce_hard_limits, scale_into, wheel_box
from walker_qp.tunnel import polygon_apothem, polygon_normals, support_force
from walker_qp.types import Measurement

CFG = WalkerConfig()
#: Same limits with a deadline no shared test machine can miss (timing is benchmarked, not unit-tested).
CFG_NO_DEADLINE = merge(CFG, {"qp": {"solve_deadline_us": 1e6}})
KIN = Kinematics(CFG.geometry)
W_MAX = CFG.limits.wheel_speed_max_mps
F_MAX = CFG.limits.slip_force_max_n
NORMALS = polygon_normals(CFG.limits.polygon_sides)
APOTHEM = polygon_apothem(F_MAX, CFG.limits.polygon_sides)

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True), finite)
angle = st.floats(-10.0, 10.0, allow_nan=False)
vec = lambda n, s=finite: st.lists(s, min_size=n, max_size=n).map(np.array)  # noqa: E731

tunnels = st.one_of(
    st.none(),
    st.builds(
        TunnelInputs,
        ramp=st.floats(0.0, 1.0),
        heading_rad=angle,
        position_m=vec(2, st.floats(-5, 5)),
        velocity_mps=vec(2, st.floats(-3, 3)),
        anchor_m=vec(2, st.floats(-5, 5)),
        force_n=vec(2, st.floats(-500, 500)),
        stiffness_n_m=st.just(np.full(2, CFG.tunnel.stiffness_n_m)),
        damping_ns_m=st.just(np.full(2, CFG.tunnel.damping_ns_m)),
    ),
)


def _reachable(tunnel: TunnelInputs | None, sf: SafetyFilter) -> TunnelInputs | None:
    """What the controller does before every build: keep the anchor within the spring's reach."""
    from walker_qp.tunnel import drag_anchor

    if tunnel is not None:
        tunnel.anchor_m = drag_anchor(tunnel.position_m, tunnel.anchor_m, tunnel.stiffness_n_m,
                                      sf.builder.max_spring_force_n)
    return tunnel


def _assert_safe(u: np.ndarray, t: np.ndarray, sf: SafetyFilter, tunnel: TunnelInputs | None = None) -> None:
    assert np.all(np.isfinite(u))
    assert np.max(np.abs(t @ u)) <= W_MAX  # exact, no tolerance
    if sf.builder.tunnel_active:
        assert tunnel is not None
        # every hard row of this cycle's QP holds exactly
        g, h = sf.last_problem.hard_halfspaces(3)
        assert np.all(g @ u <= h)
        # and the support force of the command, recomputed as the metrics do (eqs 7.28-7.29), is
        # inside every face of the polygon and the 80 N circle: no float overshoot
        c, s = math.cos(tunnel.heading_rad), math.sin(tunnel.heading_rad)
        v_next = np.array([c * u[0] - s * u[1], s * u[0] + c * u[1]])
        f = support_force(v_next, tunnel.position_m, tunnel.anchor_m, tunnel.damping_ns_m, tunnel.stiffness_n_m,
                          CFG.dt_s)
        assert np.all(NORMALS @ f <= APOTHEM), float(np.max(NORMALS @ f) - APOTHEM)
        assert math.hypot(f[0], f[1]) <= F_MAX


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(vec(3, wild), vec(3, st.floats(-3, 3)), angle, angle, tunnels)
def test_filtered_command_is_finite_and_inside_the_wheel_box(u_ref, u_prev, a1, a2, tunnel):
    sf = SafetyFilter(CFG, solvers.get_backend("daqp"))
    t = KIN.wheel_matrix(np.array([a1, a2]))
    res = sf.filter(u_ref, u_prev, t, _reachable(tunnel, sf))
    _assert_safe(res.command, t, sf, tunnel)


@settings(max_examples=300, deadline=None)
@given(vec(3, st.floats(-3, 3)), vec(3, st.floats(-3, 3)), angle, angle, tunnels)
def test_problem_is_feasible_for_every_state(u_ref, u_prev, a1, a2, tunnel):
    """u = 0 (and s = the tunnel residual) satisfies every row: feasible by construction."""
    sf = SafetyFilter(CFG_NO_DEADLINE, solvers.get_backend("daqp"))
    t = KIN.wheel_matrix(np.array([a1, a2]))
    pr = sf.builder.build(u_ref, u_prev, t, _reachable(tunnel, sf))
    z = np.zeros(5)
    if sf.builder.tunnel_active:
        z[3:] = -pr.u[4:6]  # c R 0 - s = rhs  =>  s = -rhs
    assert np.all(pr.violation(z) <= 1e-9)
    res = sf.filter(u_ref, u_prev, t, tunnel)
    assert res.source == "qp", res.reason


class GarbageBackend(Backend):
    """Returns a point far outside every limit (a solver bug)."""

    name = "garbage"

    def __init__(self, x: np.ndarray) -> None:
        super().__init__()
        self.x = x

    def solve(self, problem: Problem) -> Solution:
        return Solution(True, self.x.copy(), "optimal")


@settings(max_examples=300, deadline=None)
@given(vec(5, wild), vec(3, st.floats(-3, 3)), angle, angle)
def test_a_bad_solver_answer_never_leaves_the_filter(x, u_ref, a1, a2):
    sf = SafetyFilter(CFG, GarbageBackend(x), secondary=None)
    t = KIN.wheel_matrix(np.array([a1, a2]))
    res = sf.filter(u_ref, np.zeros(3), t, None)
    _assert_safe(res.command, t, sf)
    g, h = wheel_box(t, W_MAX)
    with np.errstate(over="ignore", invalid="ignore"):  # a finite x near the float limit: G x overflows
        outside = not np.all(np.isfinite(x[:3])) or np.max(g @ x[:3] - h) > CFG.limits.hard_row_tolerance * W_MAX
    if outside:
        assert res.source == "fallback"



def test_a_finite_answer_near_the_float_limit_is_rejected_without_a_warning() -> None:
    """Finite solver answers and fallback targets near +-1.8e308 (what hypothesis draws): the guard's
    ``G x`` and the rate-limited step's difference and hypot overflow.  That is a violation and a
    (silent) part of the step's arithmetic, never a numpy ``RuntimeWarning``; the command is finite and
    inside the wheel box, and the step is the same numbers as the arithmetic with the overflow allowed."""
    import warnings

    from walker_qp.safety_filter import rate_limited_step

    t = KIN.wheel_matrix(np.array([0.3, -1.2]))
    points = ([1e308, 1e308, 0.0, 0.0, 0.0], [-1.7e308, 1.7e308, 1e308, 1e308, -1e308], [1.5e308] * 5, [3e153] * 5)
    step, lever = CFG.control.decel_mps2 * CFG.dt_s, CFG.geometry.asoc_distance_l_m
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for x in points:
            sf = SafetyFilter(CFG, GarbageBackend(np.array(x)), secondary=None)
            res = sf.filter(np.array([1.7e308, -1.7e308, 1e308]), np.array([0.2, 0.0, 0.1]), t, None)
            assert res.source == "fallback" and res.reason.startswith("hard row violated")
            _assert_safe(res.command, t, sf)
        for target, prev in (([1.5e308, 1.5e308, 0.0], [0.0] * 3), ([1.7e308, 0.0, 0.0], [-1.7e308, 0.0, 0.0])):
            got = rate_limited_step(np.array(prev), np.array(target), step, lever)
            with np.errstate(over="ignore", invalid="ignore"):
                d = np.array(target) - np.array(prev)
                n = float(np.hypot(d[0], d[1]))
                d[:2] *= step / n
                d[2] = float(np.clip(d[2], -step / lever, step / lever))
                want = np.array(prev) + d
            assert got.tobytes() == want.tobytes()

@settings(max_examples=500, deadline=None)
@given(vec(3, st.floats(-1, 1)), st.floats(0.0, 1.0), vec(3, st.floats(-3, 3)), angle, angle, tunnels)
def test_the_fallback_keeps_the_deceleration_bound_and_the_hard_rows(direction, depth, u_ref, a1, a2, tunnel):
    """A rejected solve's fallback from a last command inside this cycle's hard rows changes the
    twist by at most the deceleration step *and* stays inside every hard row (SAFETY.md H9).  The
    rate-limited step used to be scaled towards 0 afterwards, which could add to the step: from a
    command on the wheel box's edge towards a target across it, up to ~1.4 steps."""
    from walker_qp.stop import within_decel

    sf = SafetyFilter(CFG, GarbageBackend(np.full(5, np.nan)), secondary=None)
    t = KIN.wheel_matrix(np.array([a1, a2]))
    tunnel = _reachable(tunnel, sf)
    g, h = sf.builder.build(u_ref, np.zeros(3), t, tunnel).hard_halfspaces(3)  # this cycle's hard rows
    u_prev = scale_into(direction * 1e3, g, h)[0] * depth  # on their edge (depth 1) or inside
    res = sf.filter(u_ref, u_prev, t, tunnel)
    assert res.source == "fallback"
    _assert_safe(res.command, t, sf, tunnel)
    assert within_decel(res.command, u_prev, sf.decel_step, CFG.geometry.asoc_distance_l_m), (
        res.command - u_prev)


#: the tunnel on, pushes and walker speeds that drive the support force onto the polygon
tunnels_on = st.builds(
    TunnelInputs,
    ramp=st.floats(0.01, 1.0),
    heading_rad=angle,
    position_m=vec(2, st.floats(-5, 5)),
    velocity_mps=vec(2, st.floats(-3, 3)),
    anchor_m=vec(2, st.floats(-5, 5)),
    force_n=vec(2, st.floats(-500, 500)),
    stiffness_n_m=st.one_of(st.just(np.full(2, CFG.tunnel.stiffness_n_m)),
                            st.just(np.array([0.0, CFG.trigger.zone_stiffness_n_m]))),
    damping_ns_m=st.one_of(st.just(np.full(2, CFG.tunnel.damping_ns_m)),
                           st.just(np.array([0.0, CFG.trigger.zone_damping_ns_m])), st.just(np.zeros(2))),
)


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(vec(3, wild), vec(3, st.floats(-3, 3)), angle, angle, tunnels_on, vec(5, wild))
def test_support_force_never_exceeds_the_slip_limit(u_ref, u_prev, a1, a2, tunnel, garbage):
    """Slip rows exact, like the wheel rows: from the real solver, and from a solver bug."""
    t = KIN.wheel_matrix(np.array([a1, a2]))
    for backend in (solvers.get_backend("daqp"), GarbageBackend(garbage)):
        sf = SafetyFilter(CFG, backend, secondary=None)
        res = sf.filter(u_ref, u_prev, t, _reachable(tunnel, sf))
        assert sf.builder.tunnel_active
        _assert_safe(res.command, t, sf, tunnel)


@settings(max_examples=500, deadline=None)
@given(vec(3, st.floats(-1e6, 1e6)), angle, angle, tunnels_on)
def test_ratio_test_guard_covers_the_slip_rows(u, a1, a2, tunnel):
    """Any twist scaled by the guard into this cycle's hard rows: support force <= 80 N, no overshoot."""
    sf = SafetyFilter(CFG, solvers.get_backend("daqp"), secondary=None)
    t = KIN.wheel_matrix(np.array([a1, a2]))
    problem = sf.builder.build(np.zeros(3), np.zeros(3), t, _reachable(tunnel, sf))
    sf.last_problem = problem
    out, lam = enforce_hard_limits(u, t, W_MAX, problem)
    assert 0.0 <= lam <= 1.0
    np.testing.assert_allclose(out, lam * u)
    _assert_safe(out, t, sf, tunnel)
    g, h = problem.hard_halfspaces(3)
    if np.all(g @ u <= h * (1 - 1e-9)):
        assert lam == 1.0
    assert scale_into(np.full(3, np.nan), g, h)[1] == 0.0


@settings(max_examples=500, deadline=None)
@given(vec(3, st.floats(-1e6, 1e6)), angle, angle)
def test_enforce_hard_limits_is_exact_and_keeps_direction(u, a1, a2):
    t = KIN.wheel_matrix(np.array([a1, a2]))
    out, lam = enforce_hard_limits(u, t, W_MAX)
    assert np.max(np.abs(t @ out)) <= W_MAX
    assert 0.0 <= lam <= 1.0
    np.testing.assert_allclose(out, lam * u)
    if np.max(np.abs(t @ u)) <= W_MAX:
        assert lam == 1.0


measurements = st.builds(
    Measurement,
    t_s=st.floats(0, 100),
    wheel_positions_m=vec(4, wild),
    wrench_base=vec(3, wild),
    age_s=st.one_of(st.just(0.0), st.floats(allow_nan=True)),
    faults=st.sampled_from([(), ("bus_error",), ("frame_invalid",)]),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(measurements, min_size=1, max_size=30))
def test_controller_never_raises_and_always_commands_inside_the_box(seq):
    ctl = Controller(CFG)
    for m in seq:
        cmd = ctl.step(m)
        assert np.all(np.isfinite(cmd.wheel_velocities_mps))
        assert np.max(np.abs(cmd.wheel_velocities_mps)) <= W_MAX
        assert np.all(np.isfinite(cmd.velocity_base))
    assert ctl.stats.cycles == len(seq)


def test_bad_inputs_are_counted_and_logged(caplog):
    ctl = Controller(CFG)
    ok = Measurement(0.0, np.zeros(4), np.zeros(3))
    ctl.step(ok)
    cmd = ctl.step(Measurement(0.005, np.zeros(4), np.array([math.nan, 0.0, 0.0])))
    assert ctl.stats.faults["force_invalid"] == 1 and cmd.fault_bits & 1
    cmd = ctl.step(Measurement(0.010, np.full(4, math.inf), np.zeros(3)))
    assert ctl.stats.faults["encoder_invalid"] == 1 and cmd.stop
    cmd = ctl.step(Measurement(0.015, np.zeros(4), np.zeros(3), age_s=1.0))
    assert ctl.stats.faults["stale"] == 1 and cmd.stop
    assert any("faults" in r.message for r in caplog.records)


def test_safe_stop_decelerates_within_the_bound():
    """After a fault the walker comes to rest at no more than decel_mps2 (within the slip bound)."""
    ctl = Controller(CFG)
    ctl.step(Measurement(0.0, np.zeros(4), np.zeros(3)))
    ctl.u_prev = np.array([0.6, 0.0, 0.0])
    speeds = []
    for k in range(200):
        cmd = ctl.step(Measurement(0.005 * k, np.zeros(4), np.zeros(3), faults=("bus_error",)))
        speeds.append(cmd.velocity_base[0])
    dv = -np.diff([0.6, *speeds])
    assert np.all(dv <= CFG.control.decel_mps2 * CFG.dt_s + 1e-12)
    assert speeds[-1] == 0.0
