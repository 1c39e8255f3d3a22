"""The default fall detector (XCoM, walker_qp/xcom.py) and the support law (tunnel.py,
fall_prevention.py) of issue 11: physics and rate independence, on synthetic inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.patient import sway_shape
from sim.plant import second_order_zoh
from walker_qp.config import PlantConfig, TriggerConfig, TunnelConfig, WalkerConfig
from walker_qp.fall_prevention import FallPrevention, SpeedObserver, TunnelState
from walker_qp.triggers import TriggerInputs, make_trigger
from walker_qp.tunnel import critical_damping, shaped_stop_distance, stop_profile, zv_shaper
from walker_qp.xcom import StateVariableFilter, XcomTrigger, xcom

CFG = WalkerConfig()


# -- support law ----------------------------------------------------------------------

def test_critical_damping_of_the_held_walker():
    """b0 + b + b_i = 2 sqrt(M0 (K + K_i)): 349 N s/m from the thesis's M0 = b0 = 60, K_i = 150 (ch. 5).
    (The default hold damping is no longer this: tunnel.rest_damping, tests/test_support_law.py.)"""
    adm, tun, inter = CFG.admittance, CFG.tunnel, CFG.interaction
    b = critical_damping(adm.mass_kg, adm.damping_ns_m, tun.stiffness_n_m, inter.stiffness_n_m, inter.damping_ns_m)
    assert b == pytest.approx(2 * math.sqrt(60 * 750) - 75, rel=1e-12)
    # the whole loop of eq 5.9 (admittance + tunnel + platform eq 5.6): the tunnel pair is critically
    # damped (a double real pole within 3 %), the platform pair stays three times faster
    pl = CFG.plant
    poly = np.polymul([adm.mass_kg, adm.damping_ns_m + b + inter.damping_ns_m, 0.0],
                      [1.0, 2 * pl.zeta * pl.wn_rad_s, pl.wn_rad_s**2])
    poly[-1] += (tun.stiffness_n_m + inter.stiffness_n_m) * pl.wn_rad_s**2
    roots = sorted(np.roots(poly), key=abs)
    slow, fast = roots[:2], roots[2:]
    assert all(abs(r.imag) < 0.03 * abs(r.real) for r in slow)
    assert min(abs(r) for r in fast) > 2.5 * max(abs(r) for r in slow)


def test_zero_vibration_stop_leaves_no_rebound_where_a_step_reverses_the_platform():
    pl = PlantConfig()
    dt = 1e-3
    ad, bd = second_order_zoh(pl.zeta, pl.wn_rad_s, dt)
    a1, a2, t_half = zv_shaper(pl.zeta, pl.wn_rad_s)
    assert a1 + a2 == pytest.approx(1.0) and t_half == pytest.approx(0.2996, abs=1e-3)

    def run(shaped: bool) -> tuple[np.ndarray, float]:
        x = np.array([0.5, 0.0])
        vs, dist = [], 0.0
        for k in range(3000):
            u = stop_profile(k * dt, np.array([0.5]), pl.zeta, pl.wn_rad_s) if shaped else None
            x = ad @ x + bd * (0.0 if u is None else float(u[0]))
            vs.append(x[0])
            dist += x[0] * dt
        return np.array(vs), dist

    v_step, _ = run(False)
    v_zv, d_zv = run(True)
    assert v_step.min() < -0.25  # eq 5.5: 57 % overshoot, the platform reverses at 0.28 m/s
    after = v_zv[int(t_half / dt) + 5:]
    assert np.max(np.abs(after)) < 0.005 and v_zv.min() > -0.005
    assert d_zv == pytest.approx(0.5 * shaped_stop_distance(pl.zeta, pl.wn_rad_s), rel=0.02)


def test_shaped_stop_anchors_where_the_walker_stops_and_holds_only_after_it():
    fp = FallPrevention(TunnelConfig(shaped_stop=True), PlantConfig())
    dt = 0.005
    v0 = np.array([0.4, 0.0])
    fp.update(dt, True, np.zeros(2), 0.4, 20.0, v0)
    np.testing.assert_allclose(fp.anchor_m, v0 * shaped_stop_distance(0.17, 10.64))
    np.testing.assert_allclose(fp.law_velocity(v0), zv_shaper(0.17, 10.64)[1] * v0)
    t = 0.0
    while True:  # at rest from the first cycle, but no hold before the shaped stop is over
        state = fp.update(dt, False, np.zeros(2), 0.0, 20.0, v0, np.array([20.0, 0.0]))
        t += dt
        if not fp.stopping:
            break
        assert state is TunnelState.SUPPORTING
    assert t == pytest.approx(zv_shaper(0.17, 10.64)[2], abs=dt + 1e-9)
    assert state is TunnelState.HOLDING
    np.testing.assert_allclose(fp.law_velocity(v0), 0.0)  # the shaper's second step
    np.testing.assert_allclose(fp.law_velocity(v0), v0)  # then the law runs from the command sent
    np.testing.assert_allclose(fp.anchor_m, [-20.0 / 600.0, 0.0])  # the spring balances the push it feels


def test_an_invalid_force_is_never_a_calm_user_and_release_takes_hold_plus_ramp():
    cfg = TunnelConfig(shaped_stop=False, hold_time_s=1.0, release_ramp_s=1.0)
    fp = FallPrevention(cfg)
    dt = 0.01
    fp.update(dt, True, np.zeros(2), 0.3, 60.0)
    fp.update(dt, False, np.zeros(2), 0.0, 60.0)
    assert fp.state is TunnelState.HOLDING
    for _ in range(500):  # at rest, force invalid (NaN) for 5 s: never released
        assert fp.update(dt, False, np.zeros(2), 0.0, math.nan) is TunnelState.HOLDING
    n = 0
    while fp.state is not TunnelState.NORMAL:
        fp.update(dt, False, np.zeros(2), 0.0, 5.0)
        n += 1
    assert n * dt == pytest.approx(cfg.hold_time_s + cfg.release_ramp_s, abs=2.5 * dt)


def test_speed_observer_does_not_lag_by_half_a_second():
    """The thesis Kalman's velocity lags ~0.5 s; the state machine judges rest on a 2/w = 0.13 s filter."""
    for rate in (100.0, 1000.0):
        dt = 1.0 / rate
        obs = SpeedObserver(CFG.tunnel.speed_filter_bandwidth_rad_s, dt)
        t = np.arange(0.0, 3.0, dt)
        x = np.where(t < 1.0, 0.3 * t, 0.3)  # walking at 0.3 m/s, stopped dead at t = 1 s
        speeds = np.array([obs.update(np.array([xi, 0.0])) for xi in x])
        below = t[(t > 1.0) & (speeds < CFG.tunnel.rest_speed_mps)][0]
        assert below - 1.0 < 0.4


# -- detector ------------------------------------------------------------------------

def test_xcom_is_hofs_extrapolated_centre_of_mass():
    w0 = math.sqrt(9.81 / 1.0)
    assert xcom(0.02, 0.3, w0) == pytest.approx(0.02 + 0.3 / w0)
    assert XcomTrigger(TriggerConfig(), 0.01).omega0 == pytest.approx(w0)


def test_state_variable_filter_is_rate_independent():
    out = {}
    for rate in (100.0, 1000.0):
        dt = 1.0 / rate
        f = StateVariableFilter(30.0, dt, 1)
        t = np.arange(0.0, 1.0 + 1e-9, dt)
        ys = [f.update(np.array([0.4 * ti]))[0].copy() for ti in t]
        out[rate] = ys[-1]
    np.testing.assert_allclose(out[100.0], out[1000.0], atol=1e-6)  # first-order hold: exact on a ramp
    np.testing.assert_allclose(out[1000.0][1], 0.4, atol=1e-3)  # the velocity of a ramp


def _synthetic(rate: float, onset: float | None, direction: str = "right", asym: float = 0.0,
               skew: float = 0.0, stride: float = 1.2) -> tuple[bool, float | None]:
    """Straight walk at 0.5 m/s with a lateral sway; from ``onset`` the torso diverges like a falling
    inverted pendulum (stumble 0.1 m/s plus omega = 2.5 1/s).  Feeds the default trigger."""
    dt = 1.0 / rate
    trig = make_trigger(TriggerConfig(kind="xcom"), dt)
    rng = np.random.default_rng(3)
    sign = {"right": -1.0, "left": 1.0, "forward": 1.0}[direction]
    end = 12.0 if onset is None else onset + 1.0
    for k in range(int(end / dt)):
        t = k * dt
        walking = 1.0 - math.exp(-t / 0.6)  # a smooth start, the sway growing with the speed
        x, y = 0.5 * (t - 0.6 * walking), 0.03 * walking * sway_shape(t / stride, skew, asym)
        if onset is not None and t >= onset:
            s = t - onset
            e = 0.1 / 2.5 * math.sinh(2.5 * s) + 0.05 * (math.cosh(2.5 * s) - 1.0)
            if direction == "forward":
                x += e
            else:
                y += sign * e
        z = np.array([x, y]) + rng.normal(0.0, 0.003, 2)
        if trig.update(TriggerInputs(t, dt, z, np.zeros(2), np.zeros(2), 0.0, 0.0, torso_reading_m=z,
                                     walker_heading_rad=0.0)):
            return True, t
    return False, None


@pytest.mark.parametrize("asym,skew", [(0.0, 0.0), (0.5, 0.3), (-0.5, 0.2)])
def test_xcom_quiet_on_periodic_gait_of_any_shape(asym: float, skew: float):
    """Lemma 7.1's premise (any sway with one max and one min a stride, one-sided too): no trigger."""
    for rate in (100.0, 1000.0):
        assert _synthetic(rate, None, asym=asym, skew=skew) == (False, None), rate


@pytest.mark.parametrize("direction", ["right", "left", "forward"])
def test_xcom_same_decision_at_100_and_1000_hz(direction: str):
    onsets = 6.0 + np.linspace(0.0, 1.2, 3, endpoint=False)  # across one stride
    for onset in onsets:
        a, b = _synthetic(100.0, onset, direction), _synthetic(1000.0, onset, direction)
        assert a[0] and b[0], (onset, a, b)
        assert abs(a[1] - b[1]) <= 0.1, (onset, a, b)  # the noise differs per sample, not the filters
        assert a[1] - onset < 1.0  # within the fall (the XCoM passes the base-of-support edge)
