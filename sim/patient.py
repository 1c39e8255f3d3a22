"""Simulated patient: walks a path with a periodic lateral sway, pushes the walker
through the interaction spring-damper (section 5.2), and may fall.

Gait (section 7.4, fig 7.4-7.5): the torso follows the intended path plus a
lateral sway with exactly one maximum and one minimum per stride; its shape can
be skewed (hemiparetic-like asymmetry) without adding extrema.

Fall: from the onset time the torso leaves its gait and diverges like an
inverted pendulum in the fall direction,
``m e'' = k_d e + F_c exp(-t / tau_c) - F_int . d``, with the toppling stiffness
``k_d = m g (1 - BWS) / L`` (BWS: the body-weight-support fraction the linear
drive carries, section 3.2) and a collapse force ``F_c`` (the stance leg giving
way, a fraction of body weight) that starts it.  It is resisted only by the
interaction force with the walker: if the walker runs away the patient falls
(``|e| >= fall_limit_m``), if it holds the patient is caught.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
G_MPS2 = 9.81


@dataclass(frozen=True)
class Subject:
    """One simulated patient.

    Attributes are in SI units; ``sway_skew`` in [0, 0.3) skews the sway shape
    (0 = sinusoid) and ``sway_asymmetry`` shifts the sway's time split between
    the left and right step (0 = symmetric; hemiparetic gait is asymmetric).
    ``forward_oscillation`` is the per-step oscillation of the forward speed as a
    fraction of it (two per stride).  In a fall the gait's own velocity dies out
    with ``fall_stop_time_s`` while the torso topples.
    """

    name: str = "S1"
    mass_kg: float = 70.0
    pendulum_length_m: float = 1.0
    body_weight_support: float = 0.92
    speed_mps: float = 0.4
    stride_time_s: float = 1.1
    sway_amplitude_m: float = 0.025
    sway_skew: float = 0.0
    sway_asymmetry: float = 0.0
    interaction_stiffness_n_m: float = 150.0
    interaction_damping_ns_m: float = 15.0
    yaw_stiffness_nm_rad: float = 40.0
    yaw_damping_nms_rad: float = 6.0
    forward_oscillation: float = 0.08
    stumble_speed_mps: float = 0.1
    collapse_fraction: float = 0.1
    collapse_time_s: float = 0.25
    fall_limit_m: float = 0.35
    fall_stop_time_s: float = 0.3

    @property
    def collapse_force_n(self) -> float:
        """``F_c``: the collapse force at the fall onset, a fraction of body weight [N]."""
        return self.collapse_fraction * self.mass_kg * G_MPS2

    @property
    def toppling_stiffness_n_m(self) -> float:
        """``k_d = m g (1 - BWS) / L`` [N/m]: the fall's destabilising stiffness."""
        return self.mass_kg * G_MPS2 * (1.0 - self.body_weight_support) / self.pendulum_length_m


def sway_shape(phase: float, skew: float, asymmetry: float) -> float:
    """Unit sway over one stride, ``phase`` in [0, 1): one max and one min per period.

    ``sin(2 pi phi) + skew/2 sin(4 pi phi)`` of a smooth monotone phase warp
    ``phi = phase - a/(2 pi) sin(2 pi phase)`` (``phi' = 1 - a cos(2 pi phase) > 0``
    for ``|a| < 1``), so the shape is smooth, periodic and keeps exactly one
    maximum and one minimum for ``skew < 0.35``; ``a`` makes one half-stride
    longer than the other (hemiparetic asymmetry).
    """
    a = max(-0.6, min(0.6, asymmetry))
    phi = phase - a / (2.0 * math.pi) * math.sin(2.0 * math.pi * phase)
    x = 2.0 * math.pi * phi
    return math.sin(x) + 0.5 * skew * math.sin(2.0 * x)


@dataclass(frozen=True)
class Segment:
    """A piece of path: duration [s], forward speed [m/s], yaw rate [rad/s],
    sideways speed [m/s] (sideways steps), in the patient's heading frame."""

    kind: str
    duration_s: float
    speed_mps: float = 0.0
    yaw_rate_rad_s: float = 0.0
    lateral_speed_mps: float = 0.0


@dataclass(frozen=True)
class Fall:
    """Fall onset time [s] and direction ``left``, ``right`` or ``forward``."""

    onset_s: float
    direction: str = "right"


@dataclass
class PatientState:
    """Ground truth of the patient (world frame)."""

    path_position_m: Array = field(default_factory=lambda: np.zeros(2))
    path_heading_rad: float = 0.0
    path_twist: Array = field(default_factory=lambda: np.zeros(3))  # smoothed (v_fwd, v_lat, yaw rate)
    torso_m: Array = field(default_factory=lambda: np.zeros(2))
    torso_velocity_mps: Array = field(default_factory=lambda: np.zeros(2))
    falling: bool = False
    fallen: bool = False
    fall_excursion_m: float = 0.0
    fall_rate_mps: float = 0.0
    fall_dir: Array = field(default_factory=lambda: np.zeros(2))
    fall_origin_m: Array = field(default_factory=lambda: np.zeros(2))
    coast_velocity_mps: Array = field(default_factory=lambda: np.zeros(2))
    fall_time_s: float = 0.0
    stride_phase: float = 0.0
    interaction_force_n: Array = field(default_factory=lambda: np.zeros(2))
    interaction_moment_nm: float = 0.0


class Patient:
    """Integrates the patient and returns the wrench on the walker's handle.

    Parameters
    ----------
    subject
        Who walks.
    segments
        The path; after the last segment the patient stands still.
    fall
        Fall onset and direction, or None.
    smoothing_s
        Time constant of the patient's speed changes (starts and stops are smooth).
    """

    def __init__(self, subject: Subject, segments: list[Segment], fall: Fall | None = None,
                 smoothing_s: float = 0.6) -> None:
        self.subject, self.segments, self.fall = subject, segments, fall
        self.smoothing_s = smoothing_s
        self._ends = np.cumsum([s.duration_s for s in segments]) if segments else np.zeros(0)
        self.state = PatientState()

    def reset(self, walker_position_m: Array, walker_heading_rad: float) -> None:
        self.state = PatientState(path_position_m=np.array(walker_position_m[:2], dtype=float),
                                  path_heading_rad=walker_heading_rad,
                                  torso_m=np.array(walker_position_m[:2], dtype=float))

    def intended_twist(self, t_s: float) -> Array:
        """Commanded ``(v_fwd, v_lat, yaw_rate)`` of the segment active at ``t_s``."""
        i = int(np.searchsorted(self._ends, t_s, side="right"))
        if i >= len(self.segments):
            return np.zeros(3)
        s = self.segments[i]
        return np.array([s.speed_mps, s.lateral_speed_mps, s.yaw_rate_rad_s])

    @property
    def duration_s(self) -> float:
        return float(self._ends[-1]) if len(self._ends) else 0.0

    def step(self, t_s: float, dt_s: float, walker_position_m: Array, walker_velocity_mps: Array,
             walker_heading_rad: float, walker_yaw_rate: float) -> None:
        """Advance the patient ``dt_s`` and update the interaction force on the walker."""
        st, sub = self.state, self.subject
        if self.fall is not None and not st.falling and t_s >= self.fall.onset_s:
            self._start_fall(walker_heading_rad)
        k = dt_s / self.smoothing_s
        if not st.falling:
            st.path_twist += k * (self.intended_twist(t_s) - st.path_twist)
            v_fwd, v_lat, w = st.path_twist
            c, s = math.cos(st.path_heading_rad), math.sin(st.path_heading_rad)
            st.path_position_m += dt_s * np.array([c * v_fwd - s * v_lat, s * v_fwd + c * v_lat])
            st.path_heading_rad += w * dt_s
            # the sway grows with walking speed: standing still has no stride
            walking = min(1.0, math.hypot(v_fwd, v_lat) / max(sub.speed_mps, 1e-6))
            st.stride_phase += dt_s / sub.stride_time_s * (1.0 if walking > 0.05 else 0.0)
            heading = np.array([math.cos(st.path_heading_rad), math.sin(st.path_heading_rad)])
            lateral = np.array([-heading[1], heading[0]])
            sway = sub.sway_amplitude_m * walking * sway_shape(st.stride_phase, sub.sway_skew, sub.sway_asymmetry)
            # forward speed oscillates twice a stride: offset = integral of osc * v * sin(4 pi phase)
            surge = -sub.forward_oscillation * v_fwd * sub.stride_time_s / (4 * math.pi) * math.cos(
                4 * math.pi * st.stride_phase)
            new_torso = st.path_position_m + sway * lateral + surge * heading
            st.torso_velocity_mps = (new_torso - st.torso_m) / dt_s
            st.torso_m = new_torso
        else:
            self._fall_step(dt_s)
        self._interaction(walker_position_m, walker_velocity_mps, walker_heading_rad, walker_yaw_rate)

    def _start_fall(self, heading_rad: float) -> None:
        st = self.state
        assert self.fall is not None
        c, s = math.cos(heading_rad), math.sin(heading_rad)
        d = {"forward": (c, s), "left": (-s, c), "right": (s, -c)}[self.fall.direction]
        st.falling = True
        st.fall_dir = np.array(d)
        st.fall_origin_m = st.torso_m.copy()
        st.fall_excursion_m = 0.0
        # the gait's own velocity (minus its part along the fall) dies out smoothly
        v = st.torso_velocity_mps
        st.coast_velocity_mps = v - (v @ st.fall_dir) * st.fall_dir
        # a stumble starts the fall, on top of the torso's own velocity in that direction
        st.fall_rate_mps = float(v @ st.fall_dir) + self.subject.stumble_speed_mps

    def _fall_step(self, dt_s: float) -> None:
        st, sub = self.state, self.subject
        if st.fallen:
            st.torso_velocity_mps = np.zeros(2)
            return
        f_on_patient = -float(st.interaction_force_n @ st.fall_dir)  # walker pulls back
        st.fall_time_s += dt_s
        collapse = sub.collapse_force_n * math.exp(-st.fall_time_s / sub.collapse_time_s)
        acc = (sub.toppling_stiffness_n_m * st.fall_excursion_m + collapse + f_on_patient) / sub.mass_kg
        st.fall_rate_mps += acc * dt_s
        st.fall_excursion_m += st.fall_rate_mps * dt_s
        if abs(st.fall_excursion_m) >= sub.fall_limit_m:
            st.fallen = True
            st.fall_excursion_m = math.copysign(sub.fall_limit_m, st.fall_excursion_m)
        st.coast_velocity_mps *= math.exp(-dt_s / sub.fall_stop_time_s)
        st.fall_origin_m = st.fall_origin_m + st.coast_velocity_mps * dt_s
        st.torso_velocity_mps = st.fall_rate_mps * st.fall_dir + st.coast_velocity_mps
        st.torso_m = st.fall_origin_m + st.fall_excursion_m * st.fall_dir

    def _interaction(self, p_w: Array, v_w: Array, psi_w: float, w_w: float) -> None:
        """Spring-damper between torso and handle (section 5.2), world frame."""
        st, sub = self.state, self.subject
        st.interaction_force_n = (sub.interaction_stiffness_n_m * (st.torso_m - p_w[:2])
                                  + sub.interaction_damping_ns_m * (st.torso_velocity_mps - v_w[:2]))
        yaw_target = st.path_heading_rad
        st.interaction_moment_nm = (sub.yaw_stiffness_nm_rad * (yaw_target - psi_w)
                                    + sub.yaw_damping_nms_rad * ((0.0 if st.falling else st.path_twist[2]) - w_w))

    def wrench_base(self, walker_heading_rad: float) -> Array:
        """True handle wrench ``(F_x, F_y, M_z)`` in the walker's base frame."""
        c, s = math.cos(walker_heading_rad), math.sin(walker_heading_rad)
        f = self.state.interaction_force_n
        return np.array([c * f[0] + s * f[1], -s * f[0] + c * f[1], self.state.interaction_moment_nm])
