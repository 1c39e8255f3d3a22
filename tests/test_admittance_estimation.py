"""Admittance (ch. 5) exact ZOH, and the triple-integrator Kalman filter (ch. 6)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal
from scipy.linalg import solve_discrete_are

from walker_qp.admittance import Admittance, zoh_coefficients
from walker_qp.config import AdmittanceConfig, EstimatorConfig, SensorConfig
from walker_qp.estimation import StateEstimator, make_axis_filter, triple_integrator


@pytest.mark.parametrize("dt", [0.001, 0.005, 0.01])
def test_zoh_admittance_matches_continuous_step_response(dt: float):
    """v(t) = F/b (1 - exp(-b t / M)) for M dv/dt + b v = F (exact at the samples)."""
    m, b, f = 60.0, 60.0, 30.0
    a, g = zoh_coefficients(m, b, dt)
    n = int(3.0 / dt)
    v = np.zeros(n + 1)
    for k in range(n):
        v[k + 1] = a * v[k] + g * f
    t = np.arange(n + 1) * dt
    exact = f / b * (1.0 - np.exp(-b * t / m))
    np.testing.assert_allclose(v, exact, atol=1e-12)
    # and scipy's own ZOH of the same system agrees
    sysd = signal.cont2discrete(([1.0 / m], [1.0, b / m]), dt, method="zoh")
    np.testing.assert_allclose([-sysd[1][1], sysd[0][0][-1]], [a, g], rtol=1e-9)


def test_admittance_state_is_the_command_sent():
    """The reference restarts from what was sent: no wind-up while the filter clamps it."""
    adm = Admittance(AdmittanceConfig(), 0.005)
    push = np.array([60.0, 0.0, 0.0])
    clamped = np.zeros(3)
    for _ in range(2000):  # the filter holds the walker at rest for 10 s of pushing
        u_ref = adm.reference(clamped, push)
    # one cycle after release the reference is one step from rest, not the 1 m/s a wound-up state would give
    assert u_ref[0] == pytest.approx(adm.g[0] * 60.0)
    assert u_ref[0] < 0.01
    # steady state of free motion is F/b (section 5.4: b = 60 N s/m)
    v = np.zeros(3)
    for _ in range(5000):
        v = adm.reference(v, push)
    assert v[0] == pytest.approx(60.0 / 60.0, rel=1e-6)


def test_triple_integrator_matrices_are_eq_6_3():
    f, g = triple_integrator(0.01)
    np.testing.assert_allclose(f, [[1, 0.01, 0.00005], [0, 1, 0.01], [0, 0, 1]])
    np.testing.assert_allclose(g[:, 0], [0, 0.00005, 0.01])


def test_kalman_gain_converges_to_dare_steady_state():
    cfg = EstimatorConfig()
    dt = 0.005
    kf = make_axis_filter(cfg, dt)
    for _ in range(5000):
        kf.predict()
        kf.update(np.array([[0.0]]))
    f, h = kf.F, kf.H
    q, r = cfg.process_noise_q * np.eye(3), np.array([[cfg.measurement_noise_r]])
    p_pred = solve_discrete_are(f.T, h.T, q, r)  # a-priori covariance of the steady-state filter
    k_ss = p_pred @ h.T @ np.linalg.inv(h @ p_pred @ h.T + r)
    np.testing.assert_allclose(kf.K, k_ss, rtol=1e-6)


def test_kalman_velocity_far_less_noisy_than_finite_differences():
    """Thesis fig 6.1-6.4: 0.1 Hz sinusoidal velocity, noisy encoder positions."""
    dt = 0.005
    rng = np.random.default_rng(3)
    sens = SensorConfig()
    t = np.arange(0, 30, dt)
    v_true = 0.2 * np.sin(2 * math.pi * 0.1 * t)
    p_true = np.cumsum(v_true) * dt
    z = p_true + rng.normal(0, sens.encoder_accuracy_m / 3, t.size)
    z = np.round(z / sens.encoder_resolution_m) * sens.encoder_resolution_m
    est = StateEstimator(EstimatorConfig(), dt)
    v_kf = np.array([est.update(np.array([zi, 0.0, 0.0]))[0, 1] for zi in z])
    v_fd = np.diff(z, prepend=z[0]) / dt
    settle = t > 5
    err_kf = np.sqrt(np.mean((v_kf - v_true)[settle] ** 2))
    err_fd = np.sqrt(np.mean((v_fd - v_true)[settle] ** 2))
    assert err_fd / err_kf > 10.0, (err_kf, err_fd)
    assert err_kf < 0.06  # m/s (thesis Q_d, R_d: measured 0.045)
