"""Fall triggers: the Stable Gait Criterion (thesis section 7.4, eq 7.23) and the
safety zone baseline (section 7.2, eq 7.1, KineAssist).

Both read the same estimator outputs (:class:`TriggerInputs`) and answer
"unstable?" each cycle, so they are interchangeable by config
(``trigger.kind``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from walker_qp.config import TriggerConfig
from walker_qp.learned import LearnedTrigger
from walker_qp.stride_comb import StrideCombTrigger
from walker_qp.xcom import XcomTrigger

Array = NDArray[np.float64]


@dataclass
class TriggerInputs:
    """Estimator outputs a trigger needs (world frame unless stated).

    Attributes
    ----------
    t_s, dt_s
        Time and period [s].
    position_m, velocity_mps, acceleration_mps2
        World ``(x, y)`` Kalman estimates (eqs 6.1-6.9).
    heading_rad, yaw_rate_rad_s
        Heading of the frame the inputs are in, and its rate.
    walker_velocity_mps
        Twist of the walker, base frame, its yaw rate times the ASOC lever ``l'``
        so that all three are m/s (gait transitions, for the SGC's arming).
    torso_reading_m, walker_heading_rad, walker_position_m
        The raw torso reading ``p_walker + F/K + (b/K) v_walker`` (section 5.2,
        world) and the odometry heading, for triggers that filter for themselves
        (:class:`walker_qp.xcom.XcomTrigger`).
    """

    t_s: float
    dt_s: float
    position_m: Array
    velocity_mps: Array
    acceleration_mps2: Array
    heading_rad: float
    yaw_rate_rad_s: float
    walker_velocity_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torso_reading_m: Array | None = None
    walker_heading_rad: float | None = None
    walker_position_m: Array | None = None


def heading_frame_kinematics(inp: TriggerInputs) -> tuple[float, float, float, float]:
    """Forward/lateral velocity and acceleration in the walker's heading frame.

    ``v_b = R(psi)^T v``; the lateral acceleration of the heading-frame
    displacement ``f = integral of v_b,y`` is ``(R^T a)_y - Omega v_b,x``: the
    centripetal term of a turn is removed, so a steady turn is not a lateral
    acceleration.  The forward one is ``(R^T a)_x + Omega v_b,y``.

    Returns
    -------
    (v_fwd [m/s], v_lat [m/s], a_fwd [m/s^2], a_lat [m/s^2])
    """
    c, s = math.cos(inp.heading_rad), math.sin(inp.heading_rad)
    vx, vy = _pair(inp.velocity_mps)
    ax, ay = _pair(inp.acceleration_mps2)
    v_fwd, v_lat = c * vx + s * vy, -s * vx + c * vy
    a_fwd, a_lat = c * ax + s * ay, -s * ax + c * ay
    w = float(inp.yaw_rate_rad_s)
    return v_fwd, v_lat, a_fwd + w * v_lat, a_lat - w * v_fwd


def _pair(v: Array | tuple[float, float]) -> tuple[float, float]:
    """``(x, y)`` as Python floats (numpy scalars compute the same numbers, several times slower)."""
    x, y = v.tolist() if isinstance(v, np.ndarray) else v
    return float(x), float(y)


def sgc_value(f: float, f_hat: float, f_ddot: float) -> float:
    """Stable Gait Criterion ``g = (f - f_hat) f''`` [m^2/s^2] (eq 7.23, Lemma 7.1)."""
    return (f - f_hat) * f_ddot


class StepTimeEstimator:
    """Step time from the sway itself: half the period between successive
    upward crossings of ``f - f_hat`` (one max and one min per stride, section 7.4).

    A crossing counts only after the signal has left a hysteresis band, and the
    estimate is clamped to a physiological range, so noise cannot shorten the
    EMA time constant.
    """

    def __init__(self, initial_s: float, band_m: float = 0.003, lo_s: float = 0.3, hi_s: float = 1.5) -> None:
        self.value_s = initial_s
        self.band_m, self.lo_s, self.hi_s = band_m, lo_s, hi_s
        self._armed = False
        self._last_up: float | None = None

    def update(self, t_s: float, deviation_m: float) -> float:
        if deviation_m < -self.band_m:
            self._armed = True
        elif deviation_m > self.band_m and self._armed:
            self._armed = False
            if self._last_up is not None:
                stride = t_s - self._last_up
                step = min(max(0.5 * stride, self.lo_s), self.hi_s)
                self.value_s += 0.3 * (step - self.value_s)
            self._last_up = t_s
        return self.value_s


class StableGaitCriterion:
    """SGC on the lateral displacement in the heading frame (eq 7.23).

    ``f`` integrates the heading-frame lateral velocity, ``f''`` is the Kalman
    acceleration in that frame (:func:`heading_frame_kinematics`) and ``f_hat``
    an EMA of ``f`` with time constant equal to the step time, updated only while
    ``g <= delta``.  Optionally the same criterion runs on the forward axis, on
    ``f_x = integral (v_fwd - EMA(v_fwd))``: the per-step oscillation of the
    forward velocity about its moving mean.
    """

    name = "sgc"

    def __init__(self, cfg: TriggerConfig) -> None:
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        """Re-arm: forget the EMA and the displacement integrals."""
        self.f = self.f_hat = 0.0
        self.f_slope = 0.0
        self._mean = [0.0, 0.0, 0.0]  # the walker twist's moving mean, floats (v_walker_mean)
        self._dev = np.zeros(3)  # its deviation this cycle, for the norm
        self.since_transition_s = 0.0
        self.fx = self.fx_hat = 0.0
        self.v_mean = 0.0
        self.g = self.g_fwd = 0.0
        self.step_time = StepTimeEstimator(self.cfg.sgc_step_time_s)
        self.fired_axis = ""

    @property
    def tau_s(self) -> float:
        """EMA time constant [s]: the step time (configured or estimated)."""
        return self.step_time.value_s if self.cfg.sgc_estimate_step_time else self.cfg.sgc_step_time_s

    def update(self, inp: TriggerInputs) -> bool:
        """Advance one cycle; True when the gait is unstable (``g > delta``).

        Scalar Python floats throughout (the same IEEE operations as on numpy scalars, in the
        same order, so the same numbers; a fraction of the cost on 2-element inputs).
        """
        v_fwd, v_lat, a_fwd, a_lat = heading_frame_kinematics(inp)
        dt = inp.dt_s
        cfg = self.cfg
        self._track_gait_transitions(inp.walker_velocity_mps, dt)
        self.f += v_lat * dt
        self.g = sgc_value(self.f, self.f_hat, a_lat)
        lateral = self.g > self.delta_scale * cfg.sgc_delta_m2_s2
        k = dt / max(self.tau_s, dt)
        if not lateral:
            self._update_midline(k, dt)
            if cfg.sgc_estimate_step_time:
                self.step_time.update(inp.t_s, self.f - self.f_hat)
        forward = False
        if cfg.sgc_forward:
            # forward displacement about the moving-mean progression, same lemma: periodic in
            # steady gait (two oscillations a stride), judged under the same arming as the lateral.
            # Only a forward divergence counts: ahead of the mean and accelerating forward; the
            # mirror case (behind and decelerating) is what every stop looks like.
            self.fx += (v_fwd - self.v_mean) * dt
            self.g_fwd = sgc_value(self.fx, self.fx_hat, a_fwd) if a_fwd > 0.0 else 0.0
            forward = self.g_fwd > self.delta_scale * cfg.sgc_forward_delta_m2_s2
            if not forward:
                self.v_mean += k * (v_fwd - self.v_mean)
                self.fx_hat += k * (self.fx - self.fx_hat)
        self.fired_axis = "lateral" if lateral else ("forward" if forward else "")
        return lateral or forward

    @property
    def armed(self) -> bool:
        """Steady gait: ``sgc_arm_strides`` strides since the last gait transition.

        Lemma 7.1 needs a periodic ``f``.  Gait initiation and termination, the
        start and end of a side step or of a turn are not periodic (the first
        step's sway starts off-centre, the midline jumps) and the EMA has not
        caught up, so a transition raises the threshold (:attr:`delta_scale`) for
        that long instead of trusting ``delta``.  Steady walking and standing still
        are both steady.
        """
        return self.since_transition_s >= 2.0 * self.cfg.sgc_arm_strides * self.tau_s

    @property
    def delta_scale(self) -> float:
        """1 in steady gait; ``sgc_transition_delta_factor`` during a gait transition,
        when Lemma 7.1 does not hold but a fall must still be caught."""
        return 1.0 if self.armed else self.cfg.sgc_transition_delta_factor

    def _track_gait_transitions(self, velocity_mps: tuple[float, float, float], dt: float) -> None:
        """A transition: the walker's twist leaves its one-stride moving mean by more than
        ``sgc_transition_mps`` (the walker follows the user's intent, not the sway): starts,
        stops, side steps, turn entries and reversals."""
        v0, v1, v2 = velocity_mps
        k = dt / max(2.0 * self.tau_s, dt)
        m = self._mean
        m0, m1, m2 = m[0] + k * (v0 - m[0]), m[1] + k * (v1 - m[1]), m[2] + k * (v2 - m[2])
        m[0], m[1], m[2] = m0, m1, m2
        d = self._dev
        d[0], d[1], d[2] = v0 - m0, v1 - m1, v2 - m2
        # |v - mean| as np.linalg.norm computes it (sqrt of numpy's dot: the same bits; a plain
        # Python sum of squares rounds differently in ~10 % of cases)
        if math.sqrt(d.dot(d)) > self.cfg.sgc_transition_mps:
            self.since_transition_s = 0.0
        else:
            self.since_transition_s += dt

    @property
    def v_walker_mean(self) -> Array:
        """One-stride moving mean of the walker's twist (m/s, m/s, l' rad/s)."""
        return np.array(self._mean)

    def _update_midline(self, k: float, dt: float) -> None:
        """EMA of ``f`` (eq 7.23's ``f_hat``), optionally trend-corrected (Holt).

        The plain EMA lags a drifting midline by ``slope * tau`` (a turn, whose
        heading lag makes ``f`` ramp; a side step), which the SGC would read as
        a displacement; the trend term removes that lag for a steady drift and
        changes nothing for a stationary sway.
        """
        if not self.cfg.sgc_trend_correction:
            self.f_hat += k * (self.f - self.f_hat)
            return
        predicted = self.f_hat + self.f_slope * dt
        new = predicted + k * (self.f - predicted)
        kb = 0.5 * k  # the slope over a stride (two steps)
        self.f_slope += kb * ((new - self.f_hat) / dt - self.f_slope)
        self.f_hat = new

    @property
    def value(self) -> float:
        return self.g


class SafetyZone:
    """KineAssist-style safety zone (eq 7.1): unstable when ``|Y| > Y1``.

    ``Y`` is the lateral displacement from the line the walker started on (the
    frame latched at :meth:`reset`), which is why turns and side steps trip it
    (section 7.3).
    """

    name = "safety_zone"

    def __init__(self, cfg: TriggerConfig) -> None:
        self.cfg = cfg
        self.origin: Array | None = None
        self.frame_rad = 0.0
        self.y = 0.0
        self.fired_axis = ""

    def reset(self) -> None:
        self.origin = None

    def lateral(self, position_m: Array) -> float:
        """Lateral displacement ``Y`` [m] in the zone's frame."""
        if self.origin is None:
            return 0.0
        d = np.asarray(position_m) - self.origin
        return float(-math.sin(self.frame_rad) * d[0] + math.cos(self.frame_rad) * d[1])

    def update(self, inp: TriggerInputs) -> bool:
        if self.origin is None:
            self.origin = np.array(inp.position_m, dtype=float)
            self.frame_rad = inp.heading_rad
        self.y = self.lateral(inp.position_m)
        fired = abs(self.y) > self.cfg.zone_y1_m
        self.fired_axis = "lateral" if fired else ""
        return fired

    @property
    def value(self) -> float:
        return self.y


class NoTrigger:
    """Never fires (tunnel off)."""

    name = "none"
    value = 0.0
    fired_axis = ""

    def __init__(self, cfg: TriggerConfig | None = None) -> None:
        self.cfg = cfg

    def reset(self) -> None:
        pass

    def update(self, inp: TriggerInputs) -> bool:
        return False


Trigger = StrideCombTrigger | LearnedTrigger | XcomTrigger | StableGaitCriterion | SafetyZone | NoTrigger


def make_trigger(cfg: TriggerConfig, dt_s: float | None = None) -> Trigger:
    """The trigger named by ``cfg.kind`` (``dt_s``: the control period, for triggers
    whose filters are discretised from continuous time)."""
    if cfg.kind == "xcom":
        return XcomTrigger(cfg, dt_s)
    if cfg.kind == "stride_comb":
        return StrideCombTrigger(cfg, dt_s)
    if cfg.kind == "learned":
        return LearnedTrigger(cfg, dt_s)
    kinds: dict[str, type[StableGaitCriterion] | type[SafetyZone] | type[NoTrigger]] = {
        "sgc": StableGaitCriterion,
        "safety_zone": SafetyZone,
        "none": NoTrigger,
    }
    return kinds[cfg.kind](cfg)
