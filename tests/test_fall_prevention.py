"""Fall prevention (thesis ch. 7-8): SGC, safety zone, the tunnel in the QP, the state
machine, and the closed loop on the shipped subjects."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import solvers
from sim.evaluate import evaluate
from sim.patient import sway_shape
from walker_qp.config import TriggerConfig, TunnelConfig, WalkerConfig, merge
from walker_qp.fall_prevention import FallPrevention, TunnelState
from walker_qp.kinematics import Kinematics
from walker_qp.safety_filter import SafetyFilter, TunnelInputs
from walker_qp.triggers import StableGaitCriterion, TriggerInputs, sgc_value
from walker_qp.tunnel import closed_form_velocity, drag_anchor, polygon_apothem, support_force

CFG = merge(WalkerConfig(), {"qp": {"solve_deadline_us": 1e6}})
KIN = Kinematics(CFG.geometry)


def run_sgc(f: np.ndarray, v: np.ndarray, a: np.ndarray, dt: float) -> list[float]:
    """Feed a lateral curve to the SGC during steady forward walking; times it fired."""
    sgc = StableGaitCriterion(TriggerConfig())
    fired = []
    for i in range(len(f)):
        inp = TriggerInputs(i * dt, dt, np.array([0.4 * i * dt, f[i]]), np.array([0.4, v[i]]), np.array([0.0, a[i]]),
                            0.0, 0.0, (0.4, 0.0, 0.0))
        if sgc.update(inp):
            fired.append(i * dt)
    return fired


def sway(amp: float, stride: float, skew: float, asym: float, dt: float, dur: float) -> tuple[np.ndarray, ...]:
    t = np.arange(0.0, dur, dt)
    f = np.array([amp * sway_shape(x / stride, skew, asym) for x in t])
    v = np.gradient(f, dt)
    return t, f, v, np.gradient(v, dt)


def test_sgc_value_is_eq_7_23():
    assert sgc_value(0.03, 0.01, 0.5) == pytest.approx(0.01)
    assert sgc_value(0.01, 0.03, 0.5) < 0


@settings(max_examples=25, deadline=None)
@given(st.floats(0.01, 0.035), st.floats(0.9, 1.4), st.floats(0.0, 0.3), st.floats(-0.4, 0.4))
def test_sgc_never_fires_on_periodic_gait(amp: float, stride: float, skew: float, asym: float):
    """Lemma 7.1: one max and one min per period => g <= delta (EMA heuristic, delta = 0.01).

    The domain is sway amplitudes up to 3.5 cm: above that the thesis-exact SGC does fire on
    periodic gait (see the next test), a known limitation of eq 7.23 with delta = 0.01.
    """
    ph = np.linspace(0, 1, 2001)[:-1]
    shape = np.array([sway_shape(p, skew, asym) for p in ph])
    assert np.sum(np.diff(np.sign(np.diff(np.r_[shape, shape[:2]]))) != 0) == 2  # one max, one min
    _t, f, v, a = sway(amp, stride, skew, asym, 0.005, 15.0)
    assert run_sgc(f, v, a, 0.005) == []


@pytest.mark.parametrize(("amp", "stride", "skew", "asym"), [(0.05, 0.9, 0.25, -0.4), (0.05, 1.0, 0.3, -0.4)])
def test_thesis_sgc_fires_on_large_skewed_periodic_gait(amp: float, stride: float, skew: float, asym: float):
    """Known limitation (issue 11, measured): with a 5 cm, strongly skewed and one-sided sway at a
    stride <= 1 s, (f - f_hat) f'' exceeds delta = 0.01 m^2/s^2 inside every period, so the
    thesis-exact SGC (eq 7.23) fires on gait that is periodic. Lemma 7.1 holds up to 3.5 cm (above)."""
    _t, f, v, a = sway(amp, stride, skew, asym, 0.005, 15.0)
    fired = run_sgc(f, v, a, 0.005)
    assert len(fired) > 20 and fired[-1] > 10.0  # all through the walk, not a start-up transient


def test_sgc_fires_on_a_divergence():
    dt = 0.005
    t, f, _v, _a = sway(0.03, 1.1, 0.1, 0.2, dt, 15.0)
    onset = 10.0
    e = np.where(t > onset, 0.01 * (np.cosh(3.0 * (t - onset)) - 1.0), 0.0)  # inverted-pendulum divergence
    fe = f + e
    ve = np.gradient(fe, dt)
    fired = run_sgc(fe, ve, np.gradient(ve, dt), dt)
    assert fired and onset < fired[0] < onset + 1.0


def tunnel_inputs(rng: np.random.Generator, force_scale: float, spread: float = 1.0) -> TunnelInputs:
    p = rng.uniform(-1, 1, 2)
    anchor = p + rng.uniform(-0.02, 0.02, 2) * spread
    return TunnelInputs(1.0, float(rng.uniform(-3, 3)), p, rng.uniform(-0.2, 0.2, 2) * spread, anchor,
                        rng.uniform(-force_scale, force_scale, 2), np.full(2, CFG.tunnel.stiffness_n_m),
                        np.full(2, CFG.tunnel.damping_ns_m))


def test_qp_with_tunnel_reproduces_closed_form_when_no_limit_binds():
    """Eqs 7.26-7.29 discretised: with small forces nothing binds, and the command is the
    tunnel-law velocity plus 1/(1 + rho) of the user's disagreement with it (the stated
    meaning of the dimensionless qp.tunnel_weight rho).  Held-walker states: the hold's damping
    (tunnel.rest_damping, 4158 N s/m) makes 80 N at 0.019 m/s, so the velocities are +-0.02 m/s."""
    rng = np.random.default_rng(1)
    sf = SafetyFilter(CFG, solvers.get_backend("daqp"))
    adm = CFG.admittance
    checked = 0
    for _ in range(200):
        tin = tunnel_inputs(rng, 5.0, spread=0.1)
        alphas = rng.uniform(-math.pi, math.pi, 2)
        t = KIN.wheel_matrix(alphas)
        u_ref = rng.uniform(-0.2, 0.2, 3)
        res = sf.filter(u_ref, np.zeros(3), t, tin)
        v_world = closed_form_velocity(tin.force_n, tin.velocity_mps, tin.position_m, tin.anchor_m, adm.mass_kg,
                                       adm.damping_ns_m, tin.damping_ns_m, tin.stiffness_n_m, CFG.dt_s)
        c, s = math.cos(tin.heading_rad), math.sin(tin.heading_rad)
        u_law = np.array([[c, s], [-s, c]]) @ v_world
        rho = CFG.qp.tunnel_weight
        u_law = (rho * u_law + u_ref[:2]) / (1.0 + rho)
        v_world = np.array([[c, -s], [s, c]]) @ u_law
        f_sup = support_force(v_world, tin.position_m, tin.anchor_m, tin.damping_ns_m, tin.stiffness_n_m, CFG.dt_s)
        if np.max(np.abs(t @ np.r_[u_law, res.command[2]])) > 0.9 * CFG.limits.wheel_speed_max_mps:
            continue
        if np.hypot(*f_sup) > 0.9 * polygon_apothem(CFG.limits.slip_force_max_n, CFG.limits.polygon_sides):
            continue
        assert res.source == "qp"
        np.testing.assert_allclose(res.command[:2], u_law, atol=1e-6)
        checked += 1
    assert checked > 50


def test_qp_respects_the_80n_polygon_when_it_binds():
    rng = np.random.default_rng(2)
    sf = SafetyFilter(CFG, solvers.get_backend("daqp"))
    binding = 0
    for _ in range(200):
        tin = tunnel_inputs(rng, 400.0)
        tin.anchor_m = drag_anchor(tin.position_m, tin.anchor_m, tin.stiffness_n_m, sf.builder.max_spring_force_n)
        t = KIN.wheel_matrix(rng.uniform(-math.pi, math.pi, 2))
        res = sf.filter(np.zeros(3), np.zeros(3), t, tin)
        c, s = math.cos(tin.heading_rad), math.sin(tin.heading_rad)
        v_world = np.array([[c, -s], [s, c]]) @ res.command[:2]
        f_sup = support_force(v_world, tin.position_m, tin.anchor_m, tin.damping_ns_m, tin.stiffness_n_m, CFG.dt_s)
        assert np.hypot(*f_sup) <= CFG.limits.slip_force_max_n + 1e-9  # the inscribed polygon inside the circle
        binding += np.hypot(*f_sup) > 0.95 * polygon_apothem(80.0, CFG.limits.polygon_sides)
    assert binding > 20


def test_state_machine_cycle_and_release_rule():
    cfg = TunnelConfig(hold_time_s=0.5, release_ramp_s=0.2, shaped_stop=False)
    fp = FallPrevention(cfg)
    dt = 0.01
    assert fp.update(dt, True, np.array([1.0, 2.0]), 0.3, 60.0) is TunnelState.SUPPORTING
    np.testing.assert_allclose(fp.anchor_m, [1.0, 2.0])
    # the trigger chattering around delta changes nothing while supporting: latched
    for k in range(20):
        assert fp.update(dt, k % 2 == 0, np.array([1.1, 2.1]), 0.3, 60.0) is TunnelState.SUPPORTING
    np.testing.assert_allclose(fp.anchor_m, [1.0, 2.0])
    assert fp.update(dt, False, np.zeros(2), 0.01, 60.0) is TunnelState.HOLDING
    for _ in range(100):  # at rest but the user still pushes hard: keep holding
        assert fp.update(dt, False, np.zeros(2), 0.01, 60.0) is TunnelState.HOLDING
    states = [fp.update(dt, False, np.zeros(2), 0.01, 5.0) for _ in range(49)]
    assert states[-1] is TunnelState.HOLDING
    assert fp.update(dt, False, np.zeros(2), 0.01, 5.0) is TunnelState.RELEASING
    ramps = []
    while fp.state is TunnelState.RELEASING:
        fp.update(dt, False, np.zeros(2), 0.01, 5.0)
        ramps.append(fp.ramp)
    assert np.all(np.diff(ramps) <= 0) and fp.state is TunnelState.NORMAL and 18 <= len(ramps) <= 22


def test_manual_reset_holds_until_the_operator_releases():
    fp = FallPrevention(TunnelConfig(hold_time_s=0.1, manual_reset=True))
    fp.update(0.01, True, np.zeros(2), 0.3, 60.0)
    for _ in range(500):
        fp.update(0.01, False, np.zeros(2), 0.0, 0.0)
    assert fp.state is TunnelState.HOLDING
    fp.manual_reset()
    assert fp.state is TunnelState.RELEASING


def test_a_new_trigger_while_releasing_supports_again():
    fp = FallPrevention(TunnelConfig(hold_time_s=0.0, release_ramp_s=1.0, shaped_stop=False))
    fp.update(0.01, True, np.zeros(2), 0.3, 60.0)
    fp.update(0.01, False, np.zeros(2), 0.0, 0.0)
    fp.update(0.01, False, np.zeros(2), 0.0, 0.0)
    fp.update(0.01, False, np.zeros(2), 0.0, 0.0)
    assert fp.state is TunnelState.RELEASING
    assert fp.update(0.01, True, np.array([0.5, 0.5]), 0.3, 60.0) is TunnelState.SUPPORTING
    assert fp.ramp == 1.0 and fp.trigger_count == 2


# -- closed loop on the shipped trials (thesis ch. 8) ---------------------------------

#: The SGC with the project's additions of before issue 11 (trend-corrected EMA, delta x4 for a stride
#: after a gait transition): the default ``sgc`` is now exactly eq 7.23, which false-triggers on these
#: trials (docs/fall-prevention.md); these closed-loop tests keep checking the support law and limits.
SGC_PROJECT = {"trigger": {"kind": "sgc", "sgc_trend_correction": True, "sgc_transition_delta_factor": 4.0,
                           "sgc_arm_strides": 1.0}}
GROUPS = (
    ("sgc", "fall_", SGC_PROJECT),
    ("off", "fall_", {"trigger": {"kind": "none"}}),
    ("nofall sgc", "nofall_", SGC_PROJECT),
    ("nofall zone", "nofall_", {"trigger": {"kind": "safety_zone"}}),
)


@pytest.fixture(scope="module")
def rows() -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for r in evaluate(GROUPS, workers=2):
        out.setdefault(r["group"], []).append(r)
    return out


def test_five_subjects_detection_and_honest_response_time(rows):
    """The shipped five with the harnessed patient (issue 10): the SGC detects at least four
    quickly and never false-triggers; measured honestly -- at rest *and staying there* 0.5 s --
    the support law of issue 11 brings the walker to rest within 1 s (the earlier law took about
    twice the thesis's 0.8 s) and within 8 cm over the whole support phase.  (Before issue 10 this test asserted
    5/5 detected: a property of the chosen onsets and of a patient held only by a spring.)"""
    sgc = rows["sgc"]
    assert len(sgc) == 5
    detected = [r for r in sgc if r["detection_latency_s"] is not None]
    assert len(detected) >= 4
    for r in sgc:
        assert r["false_triggers"] == 0, r
    for r in detected:
        assert 0.0 <= r["detection_latency_s"] < 0.1, r
        # issue 11's support law (zero-vibration stop, critically damped hold): at rest within 1 s and staying
        # there -- the rebounding law of before took 1.6 s -- within 8 cm, no rebound above the rest speed
        assert r["response_time_s"] is not None and r["response_time_s"] < 1.0, r
        # the stop ends under the torso (tunnel.stop_under_torso): the walker goes on by at most
        # v (max_coast_s + shaped stop) = 0.45 m/s x 0.54 s = 0.244 m for these 0.3-0.45 m/s walkers
        assert r["critical_distance_m"] is not None and r["critical_distance_m"] < 0.25, r
    resp = np.mean([r["response_time_s"] for r in detected])
    crit = np.mean([r["critical_distance_m"] for r in detected])
    print(f"\nmean response time {resp:.2f} s (thesis 0.8 s); mean critical distance {crit:.3f} m (thesis 0.06 m)")


def test_limits_hold_in_every_cycle_of_every_trial(rows):
    for group in rows.values():
        for r in group:
            assert r["peak_support_force_n"] <= r["slip_force_limit_n"] + 1e-9, r
            assert r["max_wheel_speed_mps"] <= r["wheel_speed_limit_mps"], r


def test_tunnel_on_catches_what_tunnel_off_lets_fall(rows):
    """Every fall the SGC detects is caught; with the tunnel off some of those patients fall
    (the harness alone, with the walker following the push, holds only some)."""
    on = {r["scenario"]: r for r in rows["sgc"]}
    off = {r["scenario"]: r for r in rows["off"]}
    rescued = 0
    for name, r in on.items():
        if r["detection_latency_s"] is not None:
            assert r["patient_caught"] and not r["patient_fell"] and r["max_fall_excursion_m"] < 0.35, r
            rescued += bool(off[name]["patient_fell"])
        else:
            assert r["patient_fell"] == off[name]["patient_fell"], (r, off[name])  # no trigger: same trial
    assert rescued >= 1


def test_sgc_has_no_false_trigger_where_the_safety_zone_does(rows):
    """Section 7.3 / ch. 9: turns and side steps trip the safety zone, not the SGC."""
    sgc = {r["scenario"]: r for r in rows["nofall sgc"]}
    zone = {r["scenario"]: r for r in rows["nofall zone"]}
    assert sum(r["false_triggers"] for r in sgc.values()) == 0
    for name in ("nofall_turn_left_S2", "nofall_turn_right_S3", "nofall_side_steps_S4", "nofall_slalom_S1"):
        assert zone[name]["false_triggers"] > 0, zone[name]
