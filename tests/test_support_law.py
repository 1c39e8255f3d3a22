"""Issue 11, support law and estimator: rate independence, the stop under the torso, the held
walker at rest without rebound, and the pose estimate's error bounds.

Trials are drawn from the *validation* seed 9001 by their tags only (nothing was tuned on them).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim.backend import InMemoryBackend, SimWorld
from sim.evaluation.oracle import ideal_walker_trial
from sim.evaluation.runner import run_population_trial
from sim.subjects import generate_population
from sim.trials import trial_config
from walker_qp.config import TunnelConfig, WalkerConfig
from walker_qp.controller import Controller, make_solver
from walker_qp.estimation import EncoderFilter, KalmanBank, Odometry
from walker_qp.fall_prevention import FallPrevention, TunnelState
from walker_qp.kinematics import Kinematics
from walker_qp.loop import run_loop
from walker_qp.tunnel import (
    closed_form_velocity,
    coast_time,
    critical_damping,
    rest_damping,
    shaped_stop_distance,
    stop_displacement,
    stop_profile,
)

CFG = WalkerConfig()
FALLS, SESSIONS = generate_population(30, 9001, nofall_min=3)


def fall(name: str):
    return next(s for s in FALLS if s.name.endswith(name))


# -- estimator --------------------------------------------------------------------------


def _rest_drift(rate_hz: float, filtered: bool, seconds: float = 5.0) -> np.ndarray:
    """Pose (x, y, psi) after ``seconds`` of a walker at rest read by the +-1 cm encoders (3 sigma)."""
    kin = Kinematics(CFG.geometry)
    odo = Odometry(kin, np.full(2, CFG.geometry.homed_caster_angle_rad))
    enc = EncoderFilter(dataclasses.replace(CFG.estimator, encoder_filter=filtered), CFG.sensor, 1.0 / rate_hz)
    rng = np.random.default_rng(1)
    sigma = CFG.sensor.encoder_accuracy_m / 3.0
    for _ in range(round(seconds * rate_hz)):
        odo.update4(*enc.update4(*rng.normal(0.0, sigma, 4).tolist()))
    return odo.pose.copy()


def test_raw_encoder_noise_drifts_the_odometry_with_the_rate_and_the_encoder_filter_removes_it():
    """The mechanism behind the perfect-detection oracle's fall with the rate: a reading's noise
    enters both the caster angle and the next increment, so their product has a mean ~ sigma^2/D
    per cycle.  At rest for 5 s: raw readings drift 0.36 m at 1 kHz (3.7 cm at 100 Hz); the
    encoder Kalman filter keeps it within 1 cm at both rates."""
    raw100, raw1k = (float(np.hypot(*_rest_drift(r, False)[:2])) for r in (100.0, 1000.0))
    assert raw1k > 0.2 and raw100 > 0.02 and raw1k > 5 * raw100
    for rate in (100.0, 1000.0):
        p = _rest_drift(rate, True)
        assert float(np.hypot(p[0], p[1])) < 0.01, (rate, p)
        assert abs(math.degrees(p[2])) < 1.0, (rate, p)


def _pose_errors(scenario, rate_hz: float, seconds: float) -> tuple[float, float]:
    cfg = trial_config(scenario, {"trigger": {"kind": "none"}, "control": {"rate_hz": rate_hz}})
    ctl = Controller(cfg, make_solver(cfg))
    recs, _ = run_loop(cfg, InMemoryBackend(cfg, scenario), ctl, round(seconds / cfg.dt_s), log=None)
    pos = max(
        math.hypot(
            r["est_position"][0] - r["truth"]["walker_pose"][0], r["est_position"][1] - r["truth"]["walker_pose"][1]
        )
        for r in recs
    )
    head = max(abs(math.remainder(r["est_position"][2] - r["truth"]["walker_pose"][2], math.tau)) for r in recs)
    return pos, math.degrees(head)


@pytest.mark.parametrize(("rate_hz", "seconds"), [(100.0, 40.0), (1000.0, 8.0)])
def test_pose_error_bounds_on_a_turning_session(rate_hz, seconds):
    """The bounds stated in docs/fall-prevention.md ("Estimator"): on a validation session of turns
    both ways (seed 9001) the estimate stays within 0.15 m and 5 degrees of the truth, at 100 Hz
    over its first 40 s and at 1 kHz over its first 8 s (the raw odometry was 0.16-0.73 m and
    2.8-9.6 degrees off on such sessions at 200 Hz)."""
    pos, head = _pose_errors(next(s for s in SESSIONS if s.tags["session"] == "turns"), rate_hz, seconds)
    assert pos < 0.15 and head < 5.0, (pos, head)


def _session(kind: str):
    return next(s for s in SESSIONS if s.tags["session"] == kind)


def _closed_loop(scenario, rate_hz: float) -> tuple[list[list[float]], float, float]:
    """The whole session closed loop: its wheel commands, and the pose estimate's worst position [m]
    and heading [deg] error against the simulator's truth (heading wrapped to (-180, 180])."""
    cfg = trial_config(scenario, {"trigger": {"kind": "none"}, "control": {"rate_hz": rate_hz}})
    ctl = Controller(cfg, make_solver(cfg))
    cmds: list[list[float]] = []
    worst = [0.0, 0.0]

    def watch(r: dict) -> None:
        (ex, ey, epsi), (tx, ty, tpsi) = r["est_position"], r["truth"]["walker_pose"]
        worst[0] = max(worst[0], math.hypot(ex - tx, ey - ty))
        worst[1] = max(worst[1], abs(math.remainder(epsi - tpsi, math.tau)))
        cmds.append(r["wheel_cmd_mps"])

    n = round(scenario.duration_s / cfg.dt_s)
    run_loop(cfg, InMemoryBackend(cfg, scenario), ctl, n, log=None, keep_records=False, on_record=watch)
    return cmds, worst[0], math.degrees(worst[1])


def _estimator_errors(
    scenario, cmds: list[list[float]], cmd_rate_hz: float, rate_hz: float, seconds: float
) -> tuple[float, float]:
    """The controller's estimator alone (encoder filter -> odometry -> pose Kalman filter, as in
    ``Controller``) read at ``rate_hz`` on the simulated walker driven by a closed loop's wheel
    commands: the same session's path, the estimator at a rate its closed loop is too costly for
    here.  Worst position [m] and wrapped heading [deg] error over the first ``seconds``."""
    cfg = trial_config(scenario, {"control": {"rate_hz": rate_hz}})
    world = SimWorld(cfg, scenario)
    ctl = Controller(cfg, make_solver(cfg))  # its odometry (the caster reference window at this rate)
    odo, enc = ctl.odometry, ctl.encoders
    est = KalmanBank(cfg.estimator, cfg.dt_s)
    sub = round(rate_hz / cmd_rate_hz)
    pos = head = 0.0
    meas = world.measure()
    for cmd in cmds[: round(seconds * cmd_rate_hz)]:
        for _ in range(sub):
            ex, ey, epsi = est.update(odo.update4(*enc.update4(*meas.wheel_positions_m.tolist())))[:, 0].tolist()
            tx, ty, tpsi = world.plant.pose_floats
            pos, head = max(pos, math.hypot(ex - tx, ey - ty)), max(head, abs(math.remainder(epsi - tpsi, math.tau)))
            world.advance(np.asarray(cmd), cfg.dt_s)
            meas = world.measure()
    return pos, math.degrees(head)


@pytest.mark.parametrize("kind", ["u_turns", "turn_in_place"])
def test_pose_error_bounds_on_u_turns_and_turning_in_place_at_100_hz_and_1_khz(kind):
    """The bounds stated in docs/fall-prevention.md ("Estimator error bounds"): on a validation session
    (seed 9001) of U-turns and one of turning in place, the pose estimate stays within 0.15 m and
    6 degrees of the truth, closed loop at 100 Hz over the whole session (62-68 s) and with the
    estimator read at 1 kHz over the first 30 s of that path (two U-turns).  The least-squares yaw
    rate lost this U-turn session (125 degrees, 0.34 m at 100 Hz): its caster-angle weighting turned
    the along-baseline inconsistency into yaw, which fed back through the caster angles
    (kinematics.baseline_rotation); the start-of-interval caster angles then added a heading bias
    (8.4 degrees; estimation.Odometry uses the mid-interval ones)."""
    sc = _session(kind)
    cmds, pos, head = _closed_loop(sc, 100.0)
    assert pos < 0.15 and head < 6.0, (kind, 100, pos, head)
    pos, head = _estimator_errors(sc, cmds, 100.0, 1000.0, 30.0)
    assert pos < 0.15 and head < 6.0, (kind, 1000, pos, head)


@pytest.mark.parametrize("name", ["pnofall_9001_011_speed_changes", "pnofall_9001_051_speed_changes"])
def test_pose_error_bound_on_long_walks_is_a_share_of_the_path(name):
    """The population bound stated in docs/fall-prevention.md: over a whole validation session at
    100 Hz the position error stays within 1 % of the path walked and the heading within 2 degrees.
    These two speed-changes sessions (27-40 m) were the worst with the caster angles homed on the
    first encoder reading alone: 1.53 m and 0.77 m / 39 degrees; with the default 0.2 s reference
    window (estimator.caster_reference_window_s) they keep the bound."""
    _, sessions = generate_population(0, 9001, nofall_min=60)
    sc = next(s for s in sessions if s.name == name)
    r = run_population_trial(sc, "none", 100.0)  # the evaluation's own keys (RunStats), the tunnel off
    pos, head, path = r["pose_error_max_m"], r["heading_error_max_deg"], r["walker_path_m"]
    assert path > 25.0 and head < 2.0 and pos < 0.01 * path, (name, pos, head, path)


# -- support law ------------------------------------------------------------------------


def test_the_planned_stop_ends_under_the_torso_and_its_reference_lands_on_the_anchor():
    pl = CFG.plant
    v0 = np.array([0.8, 0.0])
    lead = np.array([60.0 * 0.8 / 150.0, 0.02])  # b0 v / K_i ahead: the walker a brisk user pushes
    coast = coast_time(v0, lead, pl.zeta, pl.wn_rad_s, CFG.tunnel.max_coast_s)
    d = shaped_stop_distance(pl.zeta, pl.wn_rad_s)
    assert coast == pytest.approx(lead[0] / 0.8 - d, rel=1e-12)
    end = coast + math.pi / (pl.wn_rad_s * math.sqrt(1 - pl.zeta**2))
    assert stop_profile(end + 1e-6, v0, pl.zeta, pl.wn_rad_s, coast) is None
    np.testing.assert_allclose(stop_displacement(end + 1e-6, v0, pl.zeta, pl.wn_rad_s, coast), v0 * (coast + d))
    # a walker moving away from the torso (a pulling user) or at rest does not coast; the coast is capped
    assert coast_time(-v0, lead, pl.zeta, pl.wn_rad_s, 0.4) == 0.0
    assert coast_time(np.zeros(2), lead, pl.zeta, pl.wn_rad_s, 0.4) == 0.0
    assert coast_time(np.array([0.05, 0.0]), lead, pl.zeta, pl.wn_rad_s, 0.4) == 0.4


def _held_walker_peak_speed(b: float, force, seconds: float = 4.0, dt: float = 0.01) -> float:
    """Peak true speed [m/s] of a held walker: the discretised tunnel law (eq 7.26,
    :func:`closed_form_velocity`, integrated from its own output) drives the platform's velocity
    loop (eq 5.3 with eq 5.6's values, exact ZOH at dt/10), the anchor latched so that the spring
    balances the push at the start (``K (x - x*) = F(0)``, as at the end of the shaped stop)."""
    from sim.plant import second_order_zoh

    adm, tun, pl = CFG.admittance, CFG.tunnel, CFG.plant
    ad, bd = second_order_zoh(pl.zeta, pl.wn_rad_s, dt / 10)
    state, x, v_law = np.zeros(2), 0.0, 0.0
    anchor = x - force(0.0) / tun.stiffness_n_m
    peak = 0.0
    for k in range(round(seconds / dt)):
        v_law = float(
            closed_form_velocity(
                force(k * dt), v_law, x, anchor, adm.mass_kg, adm.damping_ns_m, b, tun.stiffness_n_m, dt
            )
        )
        for _ in range(10):
            state = ad @ state + bd * v_law
            x += float(state[0]) * dt / 10
            peak = max(peak, abs(float(state[0])))
    return peak


def test_hold_damping_keeps_every_push_the_wheels_can_hold_below_the_rest_speed():
    """b = (1 + M_p) F_max / v_rest - b0 (eqs 5.5-5.6, 7.26; section 7.2.1.1): 4158 N s/m.  The held
    walker, platform included, under the measured relaxation of a patient's push (20 N -> -4 N in
    0.7 s, the rebound of tuning trial 101/0001) and under an 80 N push stepped on: below the rest
    speed.  The critical damping of before (349 N s/m) moved it at 0.039 and 0.22 m/s."""
    adm, tun, pl, inter = CFG.admittance, CFG.tunnel, CFG.plant, CFG.interaction
    m_p = math.exp(-pl.zeta * math.pi / math.sqrt(1 - pl.zeta**2))
    assert m_p == pytest.approx(0.5816, abs=1e-4)  # eq 5.5's 57 % (zeta 0.17)
    b = rest_damping(CFG.limits.slip_force_max_n, tun.rest_speed_mps, adm.damping_ns_m, pl.zeta)
    assert b == pytest.approx((1 + m_p) * 80.0 / 0.03 - 60.0, rel=1e-12)
    assert tun.damping_ns_m == pytest.approx(b, abs=0.5)

    def relax(t: float) -> float:
        return 20.0 - 24.0 * min(t / 0.7, 1.0)

    def push(t: float) -> float:
        return 0.0 if t < 0.5 else 80.0

    for force in (relax, push):
        assert _held_walker_peak_speed(tun.damping_ns_m, force) < tun.rest_speed_mps, force
    b_crit = critical_damping(adm.mass_kg, adm.damping_ns_m, tun.stiffness_n_m, inter.stiffness_n_m, inter.damping_ns_m)
    assert _held_walker_peak_speed(b_crit, relax) > 0.035
    assert _held_walker_peak_speed(b_crit, push) > 0.2
    # the fourth-order loop (admittance + tunnel + interaction + platform, eq 5.9's structure): stable,
    # the tunnel's modes real (no oscillation), the platform's pair keeps its own damping (0.16)
    poly = np.polymul(
        [adm.mass_kg, adm.damping_ns_m + b + inter.damping_ns_m, 0.0], [1.0, 2 * pl.zeta * pl.wn_rad_s, pl.wn_rad_s**2]
    )
    poly[-1] += (tun.stiffness_n_m + inter.stiffness_n_m) * pl.wn_rad_s**2
    roots = np.roots(poly)
    assert np.all(roots.real < 0)
    real = sorted(r.real for r in roots if abs(r.imag) < 1e-9)
    assert len(real) == 2 and real[-1] == pytest.approx(-0.179, abs=2e-3)  # the slow return, 0.18 1/s
    osc = [r for r in roots if abs(r.imag) > 1e-9]
    assert all(-r.real / abs(r) > 0.15 for r in osc)


def test_a_walker_below_the_rest_speed_is_not_kept_moving_after_a_trigger():
    """Validation-like start (tuning trial 102/0039: commanded 0.024 m/s, the torso 5 cm ahead):
    coasting kept the platform rising to 0.035 m/s after the trigger, a rebound above the rest
    speed.  Below the rest speed there is no coast; above it the coast of before is unchanged."""
    f = np.array([7.8, 2.1])  # N: the torso F / K_i = 5 cm ahead
    for speed, coasts in ((0.024, False), (0.2, True)):
        fp = FallPrevention(TunnelConfig(), CFG.plant, CFG.interaction)
        v0 = np.array([speed, 0.0])
        fp.update(0.01, True, np.zeros(2), speed, float(np.hypot(*f)), v0, f)
        expected = coast_time(v0, f / CFG.interaction.stiffness_n_m, CFG.plant.zeta, CFG.plant.wn_rad_s, 0.4)
        assert expected > 0.0
        assert fp.coast_s == (expected if coasts else 0.0), speed
        assert fp.coasting is coasts


def test_a_held_patient_still_moving_against_the_walker_is_not_released():
    """At rest, a push below release_force_n (23 N < 25 N) but turning at 10 N/s -- the torso still
    moving at 0.067 m/s against the held walker by the interaction model (K_i = 150 N/m), a slow
    lateral fall (tuning trial 101/0020: released at 1.9 s and fell) -- is no calm user: held for
    5 s.  The same push once steady releases after hold_time_s (plus the force filter's settling)."""
    dt = 0.01
    fp = FallPrevention(TunnelConfig(shaped_stop=False))
    fp.update(dt, True, np.zeros(2), 0.3, 23.0, np.zeros(2), np.array([23.0, 0.0]))
    fp.update(dt, False, np.zeros(2), 0.0, 23.0, np.zeros(2), np.array([23.0, 0.0]))
    assert fp.state is TunnelState.HOLDING
    for k in range(500):
        # |F| = 23 N turning at 0.45 rad/s: |dF/dt| = 10.4 N/s > K_i v_rest = 4.5 N/s
        f = np.array([23.0 * math.cos(k * dt * 0.45), 23.0 * math.sin(k * dt * 0.45)])
        assert fp.update(dt, False, np.zeros(2), 0.0, 23.0, np.zeros(2), f) is TunnelState.HOLDING
    assert fp.force_rate_n_s == pytest.approx(23.0 * 0.45, rel=0.02)
    n = 0
    while fp.state is TunnelState.HOLDING:
        fp.update(dt, False, np.zeros(2), 0.0, 23.0, np.zeros(2), f)
        n += 1
    assert fp.state is TunnelState.RELEASING and 1.0 <= n * dt <= 1.6
    # a user relaxing the arms (the push decaying from 60 N with 0.5 s, the patient model's yield) is
    # calm: released hold_time_s after the push is below release_force_n, the decay notwithstanding
    fp = FallPrevention(TunnelConfig(shaped_stop=False), CFG.plant, CFG.interaction)
    push = np.array([50.0, -33.0])  # 60 N
    fp.update(dt, True, np.zeros(2), 0.3, 60.0, np.zeros(2), push)
    t_below, k = None, 0
    while fp.state is not TunnelState.RELEASING and k < 1000:
        f = push * math.exp(-k * dt / 0.5)
        fp.update(dt, False, np.zeros(2), 0.0, float(np.hypot(*f)), np.zeros(2), f)
        if t_below is None and np.hypot(*f) < fp.cfg.release_force_n:
            t_below = k * dt
        k += 1
    assert fp.state is TunnelState.RELEASING and t_below is not None
    assert k * dt - t_below == pytest.approx(fp.cfg.hold_time_s, abs=0.05)


def _limits_and_rest(r: dict) -> None:
    assert r["peak_support_force_n"] <= r["slip_force_limit_n"] + 1e-9, r
    assert r["max_wheel_speed_mps"] <= r["wheel_speed_limit_mps"] + 1e-12, r
    # at rest within the thesis's 0.8 s (+ 0.2) and staying there, no rebound above the rest speed
    assert r["response_time_s"] is not None and r["response_time_s"] <= 1.0, r
    assert r["rebound_mps"] is not None and r["rebound_mps"] <= CFG.tunnel.rest_speed_mps, r


def test_perfect_detection_is_rate_independent():
    """The same lateral fall (validation seed 9001) triggered at its onset at 100 Hz and 1 kHz:
    caught at both rates, the same response time within 0.1 s and critical distance within 2 cm
    (before issue 11's encoder filter the pose drifted ~ rate x sigma^2/D and the perfect-detection
    oracle fell from 0.82 at 100 Hz to 0.65 at 1 kHz)."""
    sc = fall("0009_steady_left")
    assert ideal_walker_trial(sc).catchable
    r100, r1k = (run_population_trial(sc, "onset", rate) for rate in (100.0, 1000.0))
    for r in (r100, r1k):
        assert r["patient_caught"], r
        _limits_and_rest(r)
    assert abs(r100["response_time_s"] - r1k["response_time_s"]) <= 0.1
    assert abs(r100["critical_distance_m"] - r1k["critical_distance_m"]) <= 0.02


def test_backward_fall_of_a_brisk_walker_is_caught_when_the_stop_ends_under_the_torso():
    """A brisk (0.85 m/s) backward fall from the validation seed, perfect trigger: the walker trails
    the torso by b0 v / K_i = 0.34 m; stopped where the trigger found it, the harness hanging from
    it pulls the falling torso further back and the patient falls; going on until the stop ends
    under the torso (``tunnel.stop_under_torso``) catches them, at rest without rebound (the
    held walker's damping, ``tunnel.rest_damping``)."""
    sc = fall("0025_steady_backward")
    assert ideal_walker_trial(sc).catchable
    r = run_population_trial(sc, "onset", 200.0)
    assert r["patient_caught"], r
    assert r["peak_support_force_n"] <= r["slip_force_limit_n"] + 1e-9, r
    assert r["max_wheel_speed_mps"] <= r["wheel_speed_limit_mps"] + 1e-12, r
    assert r["response_time_s"] is not None and r["response_time_s"] <= 1.0, r
    # no rebound above the rest speed (tunnel.rest_damping; with the critical damping of before the
    # patient's pull, changing by ~20 N within a second through K = 600 N/m, moved it at 0.043 m/s)
    assert r["rebound_mps"] is not None and r["rebound_mps"] <= CFG.tunnel.rest_speed_mps, r
    old = trial_config(sc, {"tunnel": {"stop_under_torso": False}})
    r_old = run_population_trial(sc, "onset", 200.0, base=old)
    assert r_old["patient_fell"], r_old


@pytest.mark.parametrize("name", ["0030_start_backward", "0011_stop_forward"])
def test_falls_the_compliant_hold_lost_are_caught_held_still_at_rest(name):
    """Two validation falls the support law of before lost with perfect detection (100 Hz): a
    backward fall at a start (fell 1.9 s after the onset, response 2.07 s, rebound 0.042 m/s) and a
    brisk (0.94 m/s) forward fall at a stop (still falling at the end, rebound 0.042 m/s).  With the
    hold's damping (tunnel.rest_damping) and the steady-force release rule both are caught, at rest
    within 0.8 s and staying there, within 80 N and the wheel limit, no rebound above the rest speed."""
    sc = fall(name)
    assert ideal_walker_trial(sc).catchable
    r = run_population_trial(sc, "onset", 100.0)
    assert r["patient_caught"], r
    _limits_and_rest(r)
    assert r["response_time_s"] <= 0.8, r


def _straight_walk_drift(window_s: float, seed: int, rate_hz: float = 100.0) -> float:
    """Sideways error [m] of the encoder filter + odometry after 0.5 s at rest and 20 s at 0.6 m/s
    straight ahead (the plant driven by the wheel speeds of that twist; the +-1 cm encoders)."""
    from sim.plant import Sensors, WalkerPlant

    dt = 1.0 / rate_hz
    kin = Kinematics(CFG.geometry)
    plant = WalkerPlant(kin, CFG.plant, 1e-3)
    plant.reset(np.full(2, CFG.geometry.homed_caster_angle_rad))
    sensors = Sensors(CFG.sensor, np.random.default_rng(seed))
    cfg = dataclasses.replace(CFG.estimator, caster_reference_window_s=window_s)
    odo = Odometry(
        kin,
        np.full(2, CFG.geometry.homed_caster_angle_rad),
        reference_readings=max(1, round(window_s / dt)),
        reference_tolerance_m=2.0 * math.sqrt(2.0) * CFG.sensor.encoder_accuracy_m,
    )
    enc = EncoderFilter(cfg, CFG.sensor, dt)
    sub = round(dt / 1e-3)
    for k in range(round(20.5 * rate_hz)):
        odo.update4(*enc.update4(*sensors.encoders(plant.wheel_positions_m).tolist()))
        cmd = kin.inverse(np.array([0.6 if k * dt >= 0.5 else 0.0, 0.0, 0.0]), plant.alphas_rad)
        for _ in range(sub):
            plant.step(cmd)
    return abs(float(odo.pose[1] - plant.pose[1]))


def test_the_caster_reference_window_removes_the_first_readings_sideways_drift():
    """``estimator.caster_reference_window_s``: homed against the first reading alone, that reading's
    noise stays in both caster angles and the odometry drifts sideways ~ distance x their error
    (1.5 m over 32 m on a validation speed-changes session; here up to 0.60 m over 12 m); the mean
    over the first 0.2 s (20 readings at 100 Hz: error / sqrt(20)) keeps 12 m of straight walking
    within 0.12 m on every seed and lowers the worst drift at least 3x."""
    seeds = range(1, 6)
    first = [_straight_walk_drift(0.0, s) for s in seeds]
    window = [_straight_walk_drift(0.2, s) for s in seeds]
    assert max(window) < 0.12, window
    assert max(first) > 3.0 * max(window), (first, window)
