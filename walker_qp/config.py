"""Typed configuration: one home per parameter, with its unit and thesis source.

Every field is declared with :func:`param`, which records the unit, the thesis
equation or section the default comes from, and the admissible range.  A TOML
file (``--config walker.toml``) mirrors the nesting of :class:`WalkerConfig`::

    [admittance]
    mass_kg = 60.0

Unknown tables or keys and out-of-range values raise :class:`ConfigError`
naming the offending key, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from walker_qp.errors import ConfigError

T = TypeVar("T")


def param(
    default: Any,
    unit: str,
    source: str,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    choices: tuple[str, ...] | None = None,
) -> Any:
    """Declare a config field with its unit, thesis source and admissible range.

    Parameters
    ----------
    default
        Default value (the thesis value where the thesis gives one).
    unit
        SI unit, ``"-"`` for dimensionless.
    source
        Thesis equation/section or the reason for the default.
    lo, hi
        Inclusive bounds (``lo`` exclusive when ``lo_open``).
    choices
        Admissible strings for a string parameter.
    """
    return field(
        default=default,
        metadata={
            "unit": unit,
            "source": source,
            "lo": lo,
            "hi": hi,
            "lo_open": lo_open,
            "choices": choices,
        },
    )


@dataclass(frozen=True)
class GeometryConfig:
    """Platform and ASOC geometry (thesis ch. 4, fig 4.2-4.4)."""

    caster_offset_s_m: float = param(0.05, "m", "ASOC offset S, eq 4.1 (plausible value)", lo=0.0, hi=1.0, lo_open=True)
    wheel_separation_d_m: float = param(
        0.18, "m", "ASOC wheel track D, eq 4.1 (plausible value)", lo=0.0, hi=2.0, lo_open=True
    )
    asoc_distance_l_m: float = param(
        0.30, "m", "l', platform centre to ASOC pivot, eq 4.6", lo=0.0, hi=3.0, lo_open=True
    )
    asoc_angle_theta_rad: float = param(
        math.pi / 2, "rad", "theta of eq 4.6 (pi/2: ASOCs left and right)", lo=-math.pi, hi=math.pi
    )
    homed_caster_angle_rad: float = param(
        -math.pi / 2,
        "rad",
        "caster angles alpha_1 = alpha_2 after homing (-pi/2: rolling forward)",
        lo=-math.pi,
        hi=math.pi,
    )


@dataclass(frozen=True)
class PlantConfig:
    """Velocity response of the platform, eq 5.3 with the values of eq 5.6."""

    zeta: float = param(
        0.17, "-", "damping ratio, eq 5.5-5.6 (thesis rounds 0.176 to 0.17)", lo=0.0, hi=5.0, lo_open=True
    )
    wn_rad_s: float = param(10.64, "rad/s", "natural frequency, eq 5.4-5.6", lo=0.0, hi=1000.0, lo_open=True)


@dataclass(frozen=True)
class AdmittanceConfig:
    """Admittance law M0 dv/dt + b0 v = F per axis (ch. 5, eq 7.24-7.25)."""

    mass_kg: float = param(60.0, "kg", "J = M0, section 5.4", lo=0.0, hi=10000.0, lo_open=True)
    damping_ns_m: float = param(60.0, "N*s/m", "b = b0, section 5.4", lo=0.0, hi=100000.0, lo_open=True)
    yaw_inertia_kgm2: float = param(
        6.0, "kg*m^2", "yaw admittance inertia (not in thesis; plausible)", lo=0.0, hi=1000.0, lo_open=True
    )
    yaw_damping_nms_rad: float = param(
        6.0, "N*m*s/rad", "yaw admittance damping (not in thesis; plausible)", lo=0.0, hi=10000.0, lo_open=True
    )
    min_gain_margin_db: float = param(
        6.0, "dB", "warn below this gain margin (section 5.4 asks for good margins)", lo=0.0, hi=100.0
    )
    min_phase_margin_deg: float = param(20.0, "deg", "warn below this phase margin (section 5.4)", lo=0.0, hi=180.0)


@dataclass(frozen=True)
class InteractionConfig:
    """Human-walker interaction spring-damper (section 5.2)."""

    stiffness_n_m: float = param(
        150.0, "N/m", "K, fig 5.2 best-fit slope, section 5.2", lo=0.0, hi=100000.0, lo_open=True
    )
    damping_ns_m: float = param(
        15.0, "N*s/m", "about K/10 (section 5.2, muscle studies); analysis of 5.4 uses 0", lo=0.0, hi=100000.0
    )


@dataclass(frozen=True)
class EstimatorConfig:
    """Triple-integrator Kalman filter per axis (eqs 6.1-6.9)."""

    process_noise_q: float = param(0.1, "-", "Q_d = 0.1 I, eq 6.6", lo=0.0, hi=1e6, lo_open=True)
    measurement_noise_r: float = param(0.01, "m^2", "R_d = 0.01, eq 6.7", lo=0.0, hi=1e6, lo_open=True)
    torso_jerk_std: float = param(
        0.1,
        "m/s^3",
        "white-jerk intensity of the torso filter used by the SGC (not in thesis; tuned in sim)",
        lo=0.0,
        hi=1e3,
        lo_open=True,
    )
    torso_measurement_std_m: float = param(
        0.004, "m", "torso reading p + F/K: encoder and F/T noise (section 3.3)", lo=0.0, hi=1.0, lo_open=True
    )
    encoder_jerk_density: float = param(
        100.0,
        "m^2/s^5",
        "spectral density of the white jerk driving each wheel in the encoder Kalman filter before the odometry "
        "(continuous-time, so the same model at every rate; issue 11). The platform's stop from 0.5 m/s through "
        "eq 5.6 peaks at v0 wn^2 ~ 60 m/s^3: with the +-1 cm encoders of section 3.3 the filter's bandwidth is "
        "(q / (sigma^2 dt))^(1/6) ~ 31 rad/s at 100 Hz and 46 rad/s at 1 kHz, 3-4x the platform's 10.6 rad/s",
        lo=0.0,
        hi=1e8,
        lo_open=True,
    )
    caster_reference_window_s: float = param(
        0.2,
        "s",
        "> 0: the odometry's caster-angle reference is the mean wheel-pair difference over the readings of the "
        "first window_s after homing, not the first reading alone (0: the first reading; issue 11). "
        "That reading's +-1 cm noise (section 3.3) puts a fixed 1-3 deg error on each ASOC's heading: a sideways "
        "drift of up to ~5 % of the distance walked and a heading drift from their difference. 0.2 s (0.1/0.2/0.5 "
        "compared on tuning seeds 101-103; the default since the held walker's rest damping, with which the "
        "validation fall that rebounded with it no longer does) keeps the worst pose error of the tuning no-fall "
        "sessions at 0.21-0.25 m and 1.8-2.5 deg, against 0.68-1.38 m and 6.2-16.2 deg with the first reading "
        "(docs/fall-prevention.md, estimator error bounds)",
        lo=0.0,
        hi=10.0,
    )
    encoder_filter: bool = param(
        True,
        "-",
        "filter each wheel's encoder reading (eqs 6.2-6.9, white jerk, R from section 3.3) before the odometry; "
        "false = the raw readings (their noise, through the caster kinematics, drifts the pose ~ rate x sigma^2/D)",
        choices=None,
    )


@dataclass(frozen=True)
class SensorConfig:
    """Sensor accuracy and resolution (section 3.3)."""

    encoder_accuracy_m: float = param(0.01, "m", "+-1 cm encoder accuracy, section 3.3", lo=0.0, hi=1.0)
    encoder_resolution_m: float = param(1e-4, "m", "encoder count (plausible: 0.1 mm)", lo=0.0, hi=0.1, lo_open=True)
    ft_force_accuracy_n: float = param(1.0, "N", "F/T force accuracy 1 N, section 3.3", lo=0.0, hi=100.0)
    ft_torque_accuracy_nm: float = param(0.1, "N*m", "F/T torque accuracy 0.1 N*m, section 3.3", lo=0.0, hi=10.0)
    max_force_n: float = param(
        500.0, "N", "F/T plausibility range; larger readings are faults", lo=0.0, hi=10000.0, lo_open=True
    )


@dataclass(frozen=True)
class LimitsConfig:
    """Hard limits enforced every cycle (section 7.2.1.1, DESIGN.md)."""

    wheel_speed_max_mps: float = param(
        1.0,
        "m/s",
        "wheel-speed limit of the drives (plausible); >= 0.05 m/s: below it the walker "
        "cannot follow the slowest gait (0.1 m/s) at all",
        lo=0.05,
        hi=10.0,
    )
    slip_force_max_n: float = param(
        80.0,
        "N",
        "wheels slip above 80 N, section 7.2.1.1; >= 1 N (below it no support law is feasible)",
        lo=1.0,
        hi=10000.0,
    )
    polygon_sides: int = param(16, "-", "inscribed N-gon of the friction circle (DESIGN.md)", lo=3, hi=128)
    anchor_force_fraction: float = param(
        0.9,
        "-",
        "spring force at which the tunnel anchor is dragged, as a fraction of the polygon apothem (keeps the QP feasible)",
        lo=0.0,
        hi=1.0,
        lo_open=True,
    )
    hard_row_tolerance: float = param(
        1e-6,
        "-",
        "a solution violating a hard row by more than this (relative) is rejected",
        lo=0.0,
        hi=1e-1,
        lo_open=True,
    )


@dataclass(frozen=True)
class QPConfig:
    """Per-cycle safety-filter QP (DESIGN.md 'The per-cycle QP')."""

    weight_xy: float = param(1.0, "1/(m/s)^2", "W on forward/lateral tracking", lo=0.0, hi=1e6, lo_open=True)
    weight_yaw: float = param(0.1, "1/(rad/s)^2", "W on yaw tracking", lo=0.0, hi=1e6, lo_open=True)
    tunnel_weight: float = param(
        100.0,
        "-",
        "rho: weight of the tunnel law's velocity residual relative to W (docs/qp-and-solvers.md: the command leaks 1/(1+rho) of the user's disagreement with the tunnel law; 100 keeps that below the F/T's 1 N in the 80 N slip bound, section 3.3)",
        lo=0.0,
        hi=1e12,
        lo_open=True,
    )
    slack_weight_rho: float = param(
        0.0,
        "1/N^2",
        "DEPRECATED old rho on the tunnel slack in newtons; 0 = unset. When > 0 it replaces tunnel_weight exactly, per axis, by rho_N c_i^2 / W (c_i = M0/dt + b0 + b_i + K_i dt; docs/qp-and-solvers.md)",
        lo=0.0,
        hi=1e9,
    )
    smoothing: float = param(0.0, "1/(m/s)^2", "optional ||u - u_prev||^2 weight", lo=0.0, hi=1e6)
    solver: str = param(
        "daqp",
        "-",
        "real-time backend, chosen by measurement (docs/qp-and-solvers.md)",
        choices=("daqp", "osqp", "cvxpy", "qpsolvers"),
    )
    secondary: str = param(
        "auto",
        "-",
        "backend tried within the rest of the deadline when the primary's answer is rejected, before the closed-form fallback ('auto' = osqp, or daqp when the primary is osqp; 'none' = straight to the fallback)",
        choices=("auto", "none", "daqp", "osqp", "quadprog", "clarabel", "cvxpy"),
    )
    solve_deadline_us: float = param(
        500.0,
        "us",
        "a solve (build + solve) taking more of the control thread's CPU time than this (solvers.base.timed, "
        "time.thread_time) is rejected (fallback); primary and secondary share it",
        lo=1.0,
        hi=1e6,
    )
    osqp_eps_abs: float = param(
        1e-7, "-", "OSQP absolute tolerance (on the scaled QP: docs/qp-and-solvers.md)", lo=0.0, hi=1.0, lo_open=True
    )
    osqp_eps_rel: float = param(1e-7, "-", "OSQP relative tolerance", lo=0.0, hi=1.0, lo_open=True)
    osqp_polish: bool = param(True, "-", "OSQP solution polishing", choices=None)
    osqp_max_iter: int = param(
        10000,
        "-",
        "OSQP iteration cap (4000 left 2 of 60 random cycles unsolved; docs/qp-and-solvers.md)",
        lo=1,
        hi=1_000_000,
    )


@dataclass(frozen=True)
class TunnelConfig:
    """Force tunnel spring-damper (section 7.4, eqs 7.26-7.29) and its state machine."""

    stiffness_n_m: float = param(600.0, "N/m", "K > 80 N / 0.15 m = 533 N/m, eq 7.9", lo=0.0, hi=1e6, lo_open=True)
    damping_ns_m: float = param(
        4158.0,
        "N*s/m",
        "damping of the hold: no push within the slip bound moves the held walker faster than the rest speed, "
        "(1 + M_p) limits.slip_force_max_n / rest_speed_mps - b0 = 1.58 x 80 / 0.03 - 60, M_p the platform's "
        "step overshoot (eqs 5.5-5.6, 7.26; tunnel.rest_damping; issue 11: "
        "the critical damping 2 sqrt(M0 (K + K_i)) - b0 - b_i = 349 rebounded at 0.03-0.07 m/s; the thesis's "
        "safety zone used 900, section 7.2.1.1)",
        lo=0.0,
        hi=1e6,
    )
    shaped_stop: bool = param(
        True,
        "-",
        "begin the support with the platform's zero-vibration stop (eq 5.3; tunnel.zv_shaper) and latch the anchor where it ends",
        choices=None,
    )
    stop_under_torso: bool = param(
        True,
        "-",
        "with shaped_stop: keep the walker's speed after the trigger until its stop ends under the torso "
        "(p + F/K_i, section 5.2), where the body-weight-support harness (section 3.2) restores the fall "
        "(tunnel.coast_time; issue 11)",
        choices=None,
    )
    max_coast_s: float = param(
        0.4,
        "s",
        "longest the walker keeps its speed after a trigger (stop_under_torso): 0.32 m at 0.8 m/s, the "
        "lead b0 v / K_i of a user pushing a brisk walker",
        lo=0.0,
        hi=2.0,
    )
    speed_filter_bandwidth_rad_s: float = param(
        15.0,
        "rad/s",
        "bandwidth of the odometry speed the state machine judges 'at rest' on (lag 2/w = 0.13 s)",
        lo=1.0,
        hi=500.0,
    )
    rest_speed_mps: float = param(
        0.03, "m/s", "'at rest' threshold (response time, section 8.1)", lo=0.0, hi=1.0, lo_open=True
    )
    hold_time_s: float = param(1.0, "s", "at rest and normal force this long before releasing", lo=0.0, hi=60.0)
    release_force_n: float = param(25.0, "N", "user force back to 'normal' below this", lo=0.0, hi=500.0, lo_open=True)
    release_ramp_s: float = param(1.0, "s", "smooth ramp of the tunnel off", lo=0.0, hi=60.0)
    manual_reset: bool = param(False, "-", "stay in 'holding' until an operator resets", choices=None)


@dataclass(frozen=True)
class TriggerConfig:
    """Fall triggers: Stable Gait Criterion (7.4) and the safety zone baseline (7.2)."""

    kind: str = param(
        "learned",
        "-",
        "which trigger arms the tunnel: learned (default since session 6: a classifier on the stride comb's grid fitted on the tuning population by sim/train_detector.py, walker_qp/learned.py; on validation 9001 at 100 / 1000 Hz it caught 0.82 / 0.82 of the falls with 5.4 / 3.6 false triggers per h, the stride comb 0.78 / 0.78 with 60.4 / 52.0, docs/fall-prevention.md); stride_comb = the physical detector it is built on; sgc = the thesis section 7.4 exactly",
        choices=("stride_comb", "xcom", "sgc", "safety_zone", "none", "learned"),
    )
    sgc_delta_m2_s2: float = param(0.01, "m^2/s^2", "delta of eq 7.23", lo=0.0, hi=10.0, lo_open=True)
    sgc_step_time_s: float = param(0.55, "s", "EMA time constant = step time (section 7.4)", lo=0.05, hi=10.0)
    sgc_arm_strides: float = param(
        0.0,
        "strides",
        "project addition, off (thesis: none): raise delta this long after a gait transition",
        lo=0.0,
        hi=10.0,
    )
    sgc_transition_mps: float = param(
        0.04,
        "m/s",
        "a gait transition: walker velocity this far from its one-stride mean",
        lo=0.0,
        hi=5.0,
        lo_open=True,
    )
    sgc_transition_delta_factor: float = param(
        1.0,
        "-",
        "project addition, off (thesis: 1): delta is multiplied by this for sgc_arm_strides after a gait transition",
        lo=1.0,
        hi=1000.0,
    )
    sgc_trend_correction: bool = param(
        False,
        "-",
        "project addition, off (thesis: plain EMA, section 7.4): trend-corrected EMA for f_hat",
        choices=None,
    )
    sgc_estimate_step_time: bool = param(True, "-", "estimate the step time online from the sway", choices=None)
    sgc_forward: bool = param(
        False, "-", "project addition, off (thesis: lateral only): the same criterion on the forward axis", choices=None
    )
    sgc_forward_delta_m2_s2: float = param(
        0.01, "m^2/s^2", "delta of the forward-axis criterion", lo=0.0, hi=100.0, lo_open=True
    )
    xcom_pendulum_length_m: float = param(
        1.0, "m", "L of the inverted pendulum, omega0 = sqrt(g/L) (Hof 2005; CoM height of an adult)", lo=0.3, hi=2.0
    )
    xcom_filter_bandwidth_rad_s: float = param(
        30.0,
        "rad/s",
        "bandwidth of the critically damped filter on the torso reading (noise vs delay 2/w)",
        lo=1.0,
        hi=500.0,
    )
    xcom_stride_band_mps: float = param(
        0.02,
        "m/s",
        "hysteresis of the stride clock's zero crossings (above the filtered velocity noise)",
        lo=0.0,
        hi=1.0,
    )
    xcom_stride_min_s: float = param(0.6, "s", "shortest stride accepted (brisk gait)", lo=0.1, hi=5.0)
    xcom_stride_max_s: float = param(
        2.0, "s", "longest stride accepted (shuffling gait); also the comb's history", lo=0.2, hi=10.0
    )
    xcom_warmup_s: float = param(
        0.3, "s", "no decision before the torso filter has settled (5 time constants of 2/w)", lo=0.0, hi=30.0
    )
    xcom_persist_s: float = param(
        0.02, "s", "a threshold must be exceeded this long (rejects single-sample noise)", lo=0.0, hi=1.0
    )
    xcom_comb_window_s: float = param(
        0.3,
        "s",
        "the comb compares the progress over this window with the same window one stride earlier (about half a fall's time to impact)",
        lo=0.0,
        hi=2.0,
    )
    xcom_envelope_factor: float = param(
        1.5,
        "-",
        "the comb fires only above this many times its own recent peak (transitions make the last stride a poor prediction)",
        lo=0.0,
        hi=100.0,
    )
    xcom_envelope_gap_s: float = param(
        0.2,
        "s",
        "the recent peak is taken up to this long ago, so a fall's own growth does not raise it",
        lo=0.0,
        hi=2.0,
    )
    xcom_dev_lateral_m: float = param(
        0.15,
        "m",
        "XCoM from the midline, lateral: half the 0.3 m feet separation of section 7.2.1.1: the XCoM beyond the stance foot's edge (Hof 2005)",
        lo=0.0,
        hi=5.0,
        lo_open=True,
    )
    xcom_dev_forward_m: float = param(
        0.4,
        "m",
        "XCoM from the midline, forward: about one step length of brisk gait: the XCoM beyond the front/rear foot (Hof 2005)",
        lo=0.0,
        hi=5.0,
        lo_open=True,
    )
    xcom_dev_backward_m: float = param(
        0.4,
        "m",
        "XCoM from the midline, backward: about one step length of brisk gait: the XCoM beyond the front/rear foot (Hof 2005)",
        lo=0.0,
        hi=5.0,
        lo_open=True,
    )
    xcom_rel_lateral_m: float = param(
        0.15,
        "m",
        "XCoM against the walker (harness anchor), lateral: half the 0.3 m feet separation of section 7.2.1.1: the XCoM beyond the stance foot's edge (Hof 2005)",
        lo=0.0,
        hi=5.0,
        lo_open=True,
    )
    xcom_rel_forward_m: float = param(
        0.4,
        "m",
        "XCoM against the walker (harness anchor), forward: about one step length of brisk gait: the XCoM beyond the front/rear foot (Hof 2005)",
        lo=0.0,
        hi=5.0,
        lo_open=True,
    )
    xcom_rel_backward_m: float = param(
        0.4,
        "m",
        "XCoM against the walker (harness anchor), backward: about one step length of brisk gait: the XCoM beyond the front/rear foot (Hof 2005)",
        lo=0.0,
        hi=5.0,
        lo_open=True,
    )
    xcom_comb_lateral_m: float = param(
        0.15,
        "m",
        "XCoM against the last stride, lateral: half the 0.3 m feet separation of section 7.2.1.1: the XCoM beyond the stance foot's edge (Hof 2005)",
        lo=0.0,
        hi=5.0,
        lo_open=True,
    )
    xcom_comb_forward_m: float = param(
        0.4,
        "m",
        "XCoM against the last stride, forward: about one step length of brisk gait: the XCoM beyond the front/rear foot (Hof 2005)",
        lo=0.0,
        hi=5.0,
        lo_open=True,
    )
    xcom_comb_backward_m: float = param(
        0.4,
        "m",
        "XCoM against the last stride, backward: about one step length of brisk gait: the XCoM beyond the front/rear foot (Hof 2005)",
        lo=0.0,
        hi=5.0,
        lo_open=True,
    )
    comb_grid_s: float = param(
        0.01,
        "s",
        "stride_comb: the detector's own time grid (readings averaged over each interval): the same filters at 100-1000 Hz",
        lo=0.001,
        hi=0.05,
    )
    comb_filter_bandwidth_rad_s: float = param(
        20.0,
        "rad/s",
        "stride_comb: critically damped velocity filter on the torso reading (delay 2/w = 0.1 s; noise at 100 Hz ~ w^1.5)",
        lo=1.0,
        hi=200.0,
    )
    comb_window_s: float = param(
        0.15,
        "s",
        "stride_comb: H, the fall's time scale: a trip or a giving knee changes the torso velocity within ~0.1 s, voluntary gait over >= 0.5 s",
        lo=0.01,
        hi=1.0,
    )
    comb_stride_min_s: float = param(0.6, "s", "stride_comb: shortest stride period searched", lo=0.1, hi=5.0)
    comb_stride_max_s: float = param(
        2.2, "s", "stride_comb: longest stride period searched (population strides 0.95-2.0 s)", lo=0.2, hi=10.0
    )
    comb_period_window_s: float = param(
        1.0, "s", "stride_comb: the stride period is the lag that best predicts the last this long", lo=0.1, hi=10.0
    )
    comb_gain_window_s: float = param(
        0.5,
        "s",
        "stride_comb: the stride's prediction is scaled by the least-squares share (0-1) of the last stride's velocity changes that the gait followed over this window (about one step: half the shortest stride, 0.95 s): a pause or the end of walking is not predicted as the last stride",
        lo=0.02,
        hi=5.0,
    )
    comb_persist_s: float = param(
        0.05,
        "s",
        "stride_comb: a threshold must be exceeded this long (five grid samples: not a noise spike)",
        lo=0.0,
        hi=1.0,
    )
    comb_warmup_s: float = param(
        1.0, "s", "stride_comb: no decision in the first second (the filter and the history settle)", lo=0.0, hi=30.0
    )
    comb_innovation_sigmas: float = param(
        3.0,
        "-",
        "stride_comb: the residual must also exceed this many times its own recent RMS (an innovation test: gait that has just not repeated itself -- a start, a stop, a side step -- is judged against its own prediction error)",
        lo=0.0,
        hi=100.0,
    )
    comb_innovation_time_s: float = param(
        1.0, "s", "stride_comb: time constant of the residual's running mean square (about a stride)", lo=0.01, hi=30.0
    )
    comb_innovation_gap_s: float = param(
        0.3,
        "s",
        "stride_comb: the running mean square lags this much, so a fall's own rise (within ~0.2 s) does not raise its threshold",
        lo=0.01,
        hi=5.0,
    )
    comb_lateral_mps: float = param(
        0.15,
        "m/s",
        "stride_comb: lateral velocity change over H beyond the stride prediction (fitted on the tuning population, sim/tune_trigger.py)",
        lo=0.0,
        hi=10.0,
        lo_open=True,
    )
    comb_forward_mps: float = param(
        0.15,
        "m/s",
        "stride_comb: forward velocity change over H beyond the stride prediction (fitted on the tuning population, sim/tune_trigger.py)",
        lo=0.0,
        hi=10.0,
        lo_open=True,
    )
    comb_backward_mps: float = param(
        0.15,
        "m/s",
        "stride_comb: backward velocity change over H beyond the stride prediction (fitted on the tuning population, sim/tune_trigger.py)",
        lo=0.0,
        hi=10.0,
        lo_open=True,
    )
    zone_y1_m: float = param(
        0.05, "m", "|Y1| = 5 cm (thesis typo .05 cm), section 7.2.1.1", lo=0.0, hi=1.0, lo_open=True
    )
    zone_range_m: float = param(
        0.15,
        "m",
        "Y2 - Y1 = 0.15 m, section 7.2.1.1; K > 80 N / (Y2 - Y1) checked at start-up, eq 7.9",
        lo=0.0,
        hi=1.0,
        lo_open=True,
    )
    zone_stiffness_n_m: float = param(600.0, "N/m", "K > 533 N/m, eq 7.9", lo=0.0, hi=1e6, lo_open=True)
    zone_damping_ns_m: float = param(900.0, "N*s/m", "b = 900 N*s/m, section 7.2.1.1", lo=0.0, hi=1e6)


@dataclass(frozen=True)
class ControlConfig:
    """Loop timing."""

    rate_hz: float = param(200.0, "Hz", "control rate (README: bus load and plant bandwidth)", lo=100.0, hi=1000.0)
    stale_after_s: float = param(
        0.05, "s", "a measurement older than this is stale (>= 1 ms: one period at the fastest rate)", lo=0.001, hi=10.0
    )
    decel_mps2: float = param(
        1.0,
        "m/s^2",
        "deceleration of the safe stop (within the slip bound); >= 0.1 m/s^2 so a stop "
        "from walking speed (1 m/s) ends within 10 s (SAFETY.md H4), and see MAX_STOP_TIME_S",
        lo=0.1,
        hi=20.0,
    )


@dataclass(frozen=True)
class CanConfig:
    """CAN bus, CANopen nodes, watchdogs and real-time options (``hw/``; frames in ``hw/walker.dbc``).

    Node ids, frame ids, scaling and rates are not here: the DBC is their one home.
    """

    interface: str = param(
        "",
        "-",
        "python-can interface (socketcan, pcan, kvaser, slcan, virtual, ...); '' = none named: the simulated walker on a virtual bus",
    )
    channel: str = param(
        "", "-", "python-can channel (can0, PCAN_USBBUS1, ...); '' = the interface's / python-can config's default"
    )
    bitrate: int = param(
        1_000_000,
        "bit/s",
        "CAN bitrate (CiA 301 rates up to 1 Mbit/s; the drives and the F/T sensor must match)",
        lo=10_000,
        hi=1_000_000,
    )
    dbc_path: str = param(
        "", "-", "CAN database; '' = the shipped hw/walker.dbc (drives = nodes 1-4, F/T sensor 16, controller 32)"
    )
    rx_timeout_s: float = param(
        0.05,
        "s",
        "longest wait for a cycle's frames after the SYNC (with --realtime at most half a period)",
        lo=0.0,
        hi=1.0,
        lo_open=True,
    )
    tx_timeout_s: float = param(
        0.001,
        "s",
        "bus.send timeout: a full transmit queue (bus-off) fails fast instead of blocking the loop",
        lo=0.0,
        hi=1.0,
    )
    heartbeat_timeout_s: float = param(
        0.25,
        "s",
        "CiA 301 heartbeat consumer time: a drive silent this long is 'drive_silent' (producers every 100 ms, DBC GenMsgCycleTime)",
        lo=0.0,
        hi=10.0,
        lo_open=True,
    )
    boot_timeout_s: float = param(
        2.0,
        "s",
        "time allowed at start for every node to answer and every drive to reach 'operation enabled'",
        lo=0.0,
        hi=60.0,
        lo_open=True,
    )
    e2e_max_delta_counter: int = param(
        3,
        "-",
        "AUTOSAR E2E MaxDeltaCounter: counter jumps up to this are accepted (lost frames counted), larger ones dropped",
        lo=1,
        hi=14,
    )
    drive_e2e: bool = param(
        True,
        "-",
        "the drives' TPDOs carry E2E counter and CRC (false for stock CiA 402 drives whose TPDOs hold only the mapped objects)",
    )
    latch_faults: bool = param(
        True,
        "-",
        "bus, drive, heartbeat, e-stop and staleness faults stay active until restart (the walker stays at rest)",
    )
    stop_cycles: int = param(
        10,
        "-",
        "cycles of zero velocity (halt) sent on exit, after the deceleration ramp and before NMT stop",
        lo=1,
        hi=10000,
    )
    ft_tare_cycles: int = param(
        0,
        "-",
        "at start, average this many F/T readings (handle untouched, drives not enabled) as the offset; 0 = use ft_offset_*",
        lo=0,
        hi=100000,
    )
    ft_offset_fx_n: float = param(
        0.0,
        "N",
        "F/T force offset x, sensor frame (from a tare; README 'Calibrating the F/T offset')",
        lo=-1000.0,
        hi=1000.0,
    )
    ft_offset_fy_n: float = param(0.0, "N", "F/T force offset y, sensor frame", lo=-1000.0, hi=1000.0)
    ft_offset_fz_n: float = param(0.0, "N", "F/T force offset z, sensor frame", lo=-1000.0, hi=1000.0)
    ft_offset_tx_nm: float = param(0.0, "N*m", "F/T torque offset x, sensor frame", lo=-100.0, hi=100.0)
    ft_offset_ty_nm: float = param(0.0, "N*m", "F/T torque offset y, sensor frame", lo=-100.0, hi=100.0)
    ft_offset_tz_nm: float = param(0.0, "N*m", "F/T torque offset z, sensor frame", lo=-100.0, hi=100.0)
    ft_mount_yaw_rad: float = param(
        0.0,
        "rad",
        "rotation of the F/T sensor frame about z relative to the base frame (REP 103)",
        lo=-math.pi,
        hi=math.pi,
    )
    log: bool = param(True, "-", "record every CAN frame in and out")
    log_path: str = param(
        "", "-", "CAN traffic log; the suffix picks the format (.log candump, .asc, .blf); '' = next to the cycle log"
    )
    sched_fifo_priority: int = param(
        0, "-", "with --realtime: SCHED_FIFO priority 1-99 for the control thread (0 = normal scheduling)", lo=0, hi=99
    )
    cpu: int = param(-1, "-", "with --realtime: pin the control thread to this CPU (-1 = no pinning)", lo=-1, hi=4095)
    late_after_s: float = param(
        0.0005,
        "s",
        "with --realtime: a SYNC sent later than this after its deadline is a late cycle",
        lo=0.0,
        hi=1.0,
        lo_open=True,
    )
    sim_rate_hz: float = param(
        1000.0, "Hz", "physics rate of the simulated walker node when it runs free (--realtime)", lo=50.0, hi=10000.0
    )


@dataclass(frozen=True)
class WalkerConfig:
    """The whole configuration; nested tables mirror the TOML file."""

    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    admittance: AdmittanceConfig = field(default_factory=AdmittanceConfig)
    interaction: InteractionConfig = field(default_factory=InteractionConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    qp: QPConfig = field(default_factory=QPConfig)
    tunnel: TunnelConfig = field(default_factory=TunnelConfig)
    trigger: TriggerConfig = field(default_factory=TriggerConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    can: CanConfig = field(default_factory=CanConfig)

    @property
    def dt_s(self) -> float:
        """Control period in seconds."""
        return 1.0 / self.control.rate_hz


def _check_value(section: str, f: dataclasses.Field, value: Any) -> Any:
    key = f"{section}.{f.name}" if section else f.name
    md = f.metadata
    default: Any = f.default
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true/false, got {show(value)}")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {show(value)}")
        if md.get("choices") and value not in md["choices"]:
            raise ConfigError(f"{key}: {show(value)} is not one of {', '.join(md['choices'])}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {show(value)}")
    elif isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key}: expected a number [{md.get('unit')}], got {show(value)}")
    check_range(key, value, md.get("lo"), md.get("hi"), bool(md.get("lo_open")), md.get("unit", ""), ConfigError)
    return type(default)(value)


def show(value: Any, limit: int = 60) -> str:
    """``repr`` for an error message, short whatever the value (a 5000-digit integer, a huge table)."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 64:
        digits = len(str(abs(value))) if value.bit_length() < 14000 else int(value.bit_length() * 0.30103) + 1
        return f"a {digits}-digit integer"
    try:
        r = repr(value)
    except (ValueError, RecursionError):
        return f"a {type(value).__name__}"
    return r if len(r) <= limit else r[: limit - 3] + "..."


def check_range(
    key: str,
    value: float,
    lo: float | None,
    hi: float | None,
    lo_open: bool = False,
    unit: str = "",
    error: type[Exception] = ConfigError,
) -> float:
    """Finite, within ``[lo, hi]`` (``lo`` exclusive when ``lo_open``); ``error`` names ``key`` otherwise.

    Never raises anything but ``error``: integers too large for a float are out of range,
    not an ``OverflowError``.
    """
    try:
        fv = float(value)
    except OverflowError:
        raise error(f"{key}: {show(value)} is out of range [{lo}, {hi}]") from None
    if not math.isfinite(fv):
        raise error(f"{key}: must be finite, got {show(value)}")
    u = f" {unit}" if unit and unit != "-" else ""
    if lo is not None and (fv < lo or (lo_open and fv == lo)):
        raise error(f"{key} = {show(value)}{u}: must be {'>' if lo_open else '>='} {lo}")
    if hi is not None and fv > hi:
        raise error(f"{key} = {show(value)}{u}: must be <= {hi}")
    return fv


def validate(obj: T, section: str = "") -> T:
    """Check every field of a config dataclass (recursively) against its range.

    Raises
    ------
    ConfigError
        On the first value out of range, naming the key and its unit.
    """
    for f in dataclasses.fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            validate(value, f.name if not section else f"{section}.{f.name}")
        else:
            _check_value(section, f, value)
    if isinstance(obj, WalkerConfig):
        for check in CROSS_CHECKS:
            msg = check(obj)
            if msg:
                raise ConfigError(f"{section + '.' if section else ''}{msg}")
    return obj


#: Longest a safe stop may take from the wheel-speed limit [s] (SAFETY.md H4): the controller's
#: fault ramp and the CAN stop ramp both decelerate at ``control.decel_mps2``.
MAX_STOP_TIME_S = 10.0


def _stop_time_bounded(cfg: WalkerConfig) -> str | None:
    t = cfg.limits.wheel_speed_max_mps / cfg.control.decel_mps2
    if t > MAX_STOP_TIME_S:
        return (
            f"control.decel_mps2 = {cfg.control.decel_mps2} m/s^2: a stop from limits.wheel_speed_max_mps = "
            f"{cfg.limits.wheel_speed_max_mps} m/s would take {t:.1f} s > {MAX_STOP_TIME_S:.0f} s; "
            f"need decel_mps2 >= {cfg.limits.wheel_speed_max_mps / MAX_STOP_TIME_S:g}"
        )
    return None


#: Rules between parameters (each returns an error naming the keys, or None); table-driven so new
#: rules slot in.
CROSS_CHECKS: list[Callable[[WalkerConfig], str | None]] = [_stop_time_bounded]


def from_dict(cls: type[T], data: dict[str, Any], section: str = "") -> T:
    """Build a config dataclass from nested dicts, rejecting unknown keys."""
    if not isinstance(data, dict):
        raise ConfigError(f"{section or 'config'}: expected a table, got {show(data)}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"[{section}]" if section else "top level"
        raise ConfigError(f"unknown key(s) at {where}: {', '.join(unknown)}; known: {', '.join(sorted(fields))}")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        f = fields[name]
        sub = f"{section}.{name}" if section else name
        if f.default_factory is not dataclasses.MISSING:  # nested table
            kwargs[name] = from_dict(f.default_factory, value, sub)  # type: ignore[arg-type]
        else:
            kwargs[name] = _check_value(section, f, value)
    return validate(cls(**kwargs), section)


def merge(cfg: T, overrides: dict[str, Any], section: str = "") -> T:
    """Return ``cfg`` with nested ``overrides`` applied (same rules as a file)."""
    base = dataclasses.asdict(cfg)  # type: ignore[call-overload]

    def deep(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
        out = dict(a)
        for k, v in b.items():
            out[k] = deep(a[k], v) if isinstance(v, dict) and isinstance(a.get(k), dict) else v
        return out

    return from_dict(type(cfg), deep(base, overrides), section)


def load_config(path: str | Path | None = None) -> WalkerConfig:
    """Load a :class:`WalkerConfig` from a TOML file (defaults when ``path`` is None).

    Raises
    ------
    ConfigError
        If the file is missing, is not valid TOML, or holds unknown keys or
        out-of-range values.
    """
    if path is None:
        return validate(WalkerConfig())
    data = read_toml(path, ConfigError, "config file")
    try:
        return from_dict(WalkerConfig, data)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from e


#: Largest config/scenario/spec file read [bytes]; these are hand-written tables, never data.
MAX_TOML_BYTES = 1 << 20
#: Deepest nesting of tables and arrays accepted (the schemas need 3).
MAX_TOML_DEPTH = 16


def read_toml(path: str | Path, error: type[Exception], what: str) -> dict[str, Any]:
    """Parse a TOML file into a table; every way the file can be wrong is ``error`` naming the file.

    The one reader for config, scenario and sweep-spec files: a missing file, a
    directory, an unreadable or oversized file, binary or UTF-16 content, text that
    is not UTF-8, bad syntax, nesting deeper than :data:`MAX_TOML_DEPTH` (an inline
    array 5000 deep is a ``RecursionError`` inside ``tomllib``) and integers too long
    to convert all raise ``error``, never another exception.
    """
    p = Path(path)
    try:
        if p.is_dir():
            raise error(f"{what} {p}: is a directory, not a file")
        size = p.stat().st_size
        if size > MAX_TOML_BYTES:
            raise error(f"{what} {p}: {size} bytes is too large for a {what} (at most {MAX_TOML_BYTES})")
        raw = p.read_bytes()
    except FileNotFoundError as e:
        raise error(f"{what} not found: {p}") from e
    except OSError as e:
        raise error(f"{what} {p}: cannot read: {e.strerror or e}") from e
    if raw[:2] in (b"\xff\xfe", b"\xfe\xff") or (b"\x00" in raw and _utf16_text(raw)):
        raise error(f"{what} {p}: looks UTF-16 encoded; TOML files must be UTF-8 (re-save it as UTF-8)")
    if b"\x00" in raw:
        raise error(f"{what} {p}: binary content (NUL bytes), not a TOML text file")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise error(f"{what} {p}: not UTF-8 text (invalid byte 0x{raw[e.start]:02x} at offset {e.start})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise error(f"{p}: not valid TOML: {e}") from e
    except RecursionError:
        raise error(f"{p}: not valid TOML: nested deeper than Python can parse") from None
    except ValueError as e:  # e.g. an integer literal longer than int() accepts (4300 digits)
        raise error(f"{p}: not valid TOML: {e}") from e
    _check_depth(data, p, error)
    return data


def _utf16_text(raw: bytes) -> bool:
    """BOM-less UTF-16: it decodes (little or big endian) to mostly ASCII text."""
    for enc in ("utf-16-le", "utf-16-be"):
        try:
            text = raw.decode(enc)
        except UnicodeDecodeError:
            continue
        ascii_text = sum(1 for c in text if " " <= c <= "~" or c in "\n\r\t")
        if text and ascii_text >= 0.9 * len(text):  # a TOML file is mostly ASCII text
            return True
    return False


def _check_depth(data: Any, p: Path, error: type[Exception]) -> None:
    """Reject nesting deeper than :data:`MAX_TOML_DEPTH` (iteratively: no recursion to blow)."""
    stack: list[tuple[Any, int, str]] = [(data, 0, "")]
    while stack:
        obj, depth, where = stack.pop()
        if depth > MAX_TOML_DEPTH:
            raise error(f"{p}: {where or 'top level'}: nested deeper than {MAX_TOML_DEPTH} levels")
        if isinstance(obj, dict):
            stack.extend((v, depth + 1, f"{where}.{k}" if where else str(k)) for k, v in obj.items())
        elif isinstance(obj, list):
            stack.extend((v, depth + 1, f"{where}[{i}]") for i, v in enumerate(obj))


def describe(cfg: Any = None) -> list[tuple[str, Any, str, str]]:
    """Rows ``(key, value, unit, source)`` for every parameter (for docs and logs)."""
    cfg = WalkerConfig() if cfg is None else cfg
    rows: list[tuple[str, Any, str, str]] = []
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            rows += [(f"{f.name}.{k}", val, u, s) for k, val, u, s in describe(v)]
        else:
            rows.append((f.name, v, f.metadata["unit"], f.metadata["source"]))
    return rows
