"""The hot path's Kalman filters (:class:`KalmanBank`, precomputed gain schedule) against
filterpy's ``KalmanFilter`` (:class:`StateEstimator`), transient included (issue #13).

filterpy is where the thesis's filter (eqs 6.1-6.9) is designed and checked; the
control loop runs its gain sequence, computed ahead by :func:`gain_schedule` until
the gain reaches its steady state, and then the steady-state gain.  Both must give
the same estimates to 1e-9 on the same measurements, from the first cycle, through
the switch to the steady-state gain, and after it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from walker_qp.config import EstimatorConfig, InteractionConfig, WalkerConfig, merge
from walker_qp.controller import Controller, make_solver
from walker_qp.estimation import (
    KalmanBank,
    StateEstimator,
    gain_schedule,
    make_axis_filter,
    thesis_noise,
    torso_noise,
    triple_integrator,
)

TAU = InteractionConfig().damping_ns_m / InteractionConfig().stiffness_n_m
H_TORSO = [np.array([1.0, TAU, 0.0]), np.array([1.0, TAU, 0.0]), np.array([1.0, 0.0, 0.0])]


def measurements(n: int, dt: float, seed: int) -> np.ndarray:
    """Three axes of readings: a walk, a sway, a heading, noise, quantisation and two jumps."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    z = np.stack(
        [0.4 * t + 0.02 * np.sin(2 * math.pi * t / 1.1), 0.025 * np.sin(2 * math.pi * t / 2.2), 0.3 * np.sin(0.5 * t)],
        axis=1,
    )
    z += rng.normal(0.0, 0.004, z.shape)
    z[n // 3 :, 1] += 0.05  # a step: the filters must agree through a large innovation too
    z[2 * n // 3 :, 0] -= 0.1
    return np.round(z / 1e-4) * 1e-4


CASES = {
    # name: (dt, noise, h_rows, cycles): each runs past its schedule's switch to the steady gain
    "walker_200hz": (0.005, None, None, 5000),
    "torso_1khz": (0.001, "torso", H_TORSO, 2500),
    "torso_200hz": (0.005, "torso", H_TORSO, 1000),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bank_matches_filterpy_through_transient_and_steady_state(case: str) -> None:
    dt, noise_kind, h_rows, n = CASES[case]
    cfg = EstimatorConfig()
    noise = torso_noise(cfg, dt) if noise_kind == "torso" else None
    ref = StateEstimator(cfg, dt, noise=noise, h_rows=h_rows)
    bank = KalmanBank(cfg, dt, noise=noise, h_rows=h_rows)
    assert bank.converged and bank.schedule_steps < 0.8 * n  # the switch happens inside the window
    z = measurements(n, dt, seed=hash(case) % 1000)
    worst = np.zeros(n)
    for k in range(n):
        a = ref.update(z[k]).copy()
        b = bank.update(z[k])
        worst[k] = np.max(np.abs(a - b))
    assert worst.max() <= 1e-9, f"max |filterpy - bank| {worst.max():.2e} at cycle {int(worst.argmax())}"
    # and it is the transient that was compared, not only a settled filter: the gain moved a lot
    g = bank.gains
    assert np.max(np.abs(g[0] - g[-1]) / np.abs(g[-1])) > 0.1


def test_schedule_is_filterpys_gain_sequence_and_ends_at_the_dare_gain() -> None:
    cfg = EstimatorConfig()
    dt = 0.005
    kf = make_axis_filter(cfg, dt)
    f, _ = triple_integrator(dt)
    q, r = thesis_noise(cfg)
    gains, converged = gain_schedule(f, np.array([1.0, 0.0, 0.0]), q, r, np.eye(3))
    assert converged
    for k in range(len(gains) + 50):  # filterpy's own K each step, also after the switch
        kf.predict()
        kf.update(0.0)
        np.testing.assert_allclose(kf.K[:, 0], gains[min(k, len(gains) - 1)], rtol=1e-12, atol=0.0)
    h = np.array([[1.0, 0.0, 0.0]])
    p_pred = solve_discrete_are(f.T, h.T, q, np.array([[r]]))  # steady-state a-priori covariance (eq 6.9)
    k_ss = (p_pred @ h.T / (h @ p_pred @ h.T + r))[:, 0]
    np.testing.assert_allclose(gains[-1], k_ss, rtol=1e-8)


def test_controller_with_bank_commands_what_filterpy_controller_commands() -> None:
    """Same measurements into both controllers (the tunnel included): the same commands, 1e-9."""
    from sim.backend import InMemoryBackend
    from sim.scenario import shipped
    from sim.trials import OFFLINE

    sc = shipped("fall_S1")
    sc = dataclasses.replace(sc, fall=dataclasses.replace(sc.fall, onset_s=6.0))
    cfg = merge(merge(WalkerConfig(), OFFLINE), {"control": {"rate_hz": 200.0}})
    fast = Controller(cfg, make_solver(cfg))
    ref = Controller(cfg, make_solver(cfg), kalman="filterpy")
    be = InMemoryBackend(cfg, sc)
    meas = be.reset()
    worst = 0.0
    tunnel = 0
    for _ in range(round(7.0 / cfg.dt_s)):  # through the fall at 6 s (the SGC arms over the first strides)
        a, b = fast.step(meas), ref.step(meas)
        worst = max(
            worst,
            float(np.max(np.abs(a.wheel_velocities_mps - b.wheel_velocities_mps))),
            float(np.max(np.abs(np.array(fast.record["est_position"]) - ref.record["est_position"]))),
        )
        tunnel += fast.fall.tunnel_on
        meas = be.step(a)
    assert tunnel > 0
    assert worst <= 1e-9


@pytest.mark.parametrize("dt", [0.001, 0.0025, 0.005, 0.01])
def test_torso_noise_is_filterpys_white_jerk_q_bit_for_bit(dt: float) -> None:
    # written out so start-up does not import filterpy (issue #13); it must stay filterpy's matrix
    from filterpy.common import Q_discrete_white_noise

    cfg = EstimatorConfig()
    q, r = torso_noise(cfg, dt)
    ref = Q_discrete_white_noise(dim=3, dt=dt, var=cfg.torso_jerk_std**2)
    assert q.dtype == ref.dtype and q.shape == (3, 3)
    assert np.array_equal(q, ref)
    assert r == cfg.torso_measurement_std_m**2


@pytest.mark.parametrize("dt", [0.001, 0.0025, 0.005, 0.01])
def test_encoder_noise_is_filterpys_continuous_white_jerk_q_bit_for_bit(dt: float) -> None:
    from filterpy.common import Q_continuous_white_noise

    from walker_qp.config import SensorConfig
    from walker_qp.estimation import encoder_noise

    cfg, sensor = EstimatorConfig(), SensorConfig()
    q, r = encoder_noise(cfg, sensor, dt)
    ref = Q_continuous_white_noise(dim=3, dt=dt, spectral_density=cfg.encoder_jerk_density)
    assert q.dtype == ref.dtype and np.array_equal(q, ref)
    assert r == (sensor.encoder_accuracy_m / 3.0) ** 2


@pytest.mark.parametrize("dt", [0.001, 0.005])
def test_shared_prediction_gives_each_bank_its_own_numbers_bit_for_bit(dt: float) -> None:
    """:class:`SharedPrediction` (the controller's banks predicted in one product, issue #13) against
    the same banks alone, on the same readings, through resets and predict-only cycles."""
    from walker_qp.config import SensorConfig
    from walker_qp.estimation import EncoderFilter, SharedPrediction

    cfg = EstimatorConfig()

    def banks() -> list[KalmanBank]:
        return [
            EncoderFilter(cfg, SensorConfig(), dt).bank,
            KalmanBank(cfg, dt),
            KalmanBank(cfg, dt, noise=torso_noise(cfg, dt), h_rows=H_TORSO),
        ]

    alone, shared = banks(), banks()
    group = SharedPrediction(shared)
    assert all(b.state.base is group.state for b in shared)  # the states are rows of one array now
    rng = np.random.default_rng(7)
    n = 3000
    zs = [rng.normal(0.0, 0.05, (n, b.axes)).cumsum(axis=0) for b in alone]
    for k in range(n):
        group.predict()
        for i, (a, b) in enumerate(zip(alone, shared, strict=True)):
            if k % 997 == 500 + i:  # a reset after the shared prediction: the bank predicts for itself
                a.reset(zs[i][k])
                b.reset(zs[i][k])
            if k % 1009 == 100 + i:  # a cycle without a reading
                a.predict()
                b.predict()
                continue
            ra, rb = a.update(zs[i][k]), b.update(zs[i][k])
            assert ra.tobytes() == rb.tobytes(), f"bank {i} differs at cycle {k}"
