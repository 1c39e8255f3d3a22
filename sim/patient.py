"""Simulated patient: walks a path with a periodic sway, pushes the walker through the
interaction spring-damper (section 5.2), hangs in the body-weight-support harness of
the walker's linear drive (section 3.2), and may fall.

Gait (section 7.4, fig 7.4-7.5): the torso follows the intended path plus a
lateral sway with exactly one maximum and one minimum per stride; its shape can
be skewed (hemiparetic-like asymmetry) without adding extrema.  The patient
pushes the handle through the interaction spring, but **gives way to a held
walker**: the hands push at most ``hand_force_max_n`` (the walker's handle is
not a wall the patient walks into), and when the walker holds them there for
``yield_reaction_s`` the patient pauses for ``yield_pause_s`` and steps back to a
relaxed arm: its tone (the scale of the interaction spring-damper) falls to
``yield_arm_tone`` and the torso steps back to the handle, both with
``yield_relax_s``; then the patient walks on, the tone recovering as fast.

Fall (one vertical plane through the stance foot, along the fall direction
``d``; the gait's velocity across it coasts out with ``fall_stop_time_s``):

* the **stance leg** is a strut from the foot (the torso's position at the
  onset) to the pelvis carrying ``F_leg = lambda(t) W0``, ``W0 = m g - T0`` its
  share of the weight at the onset, and it gives way:
  ``lambda(t) = 1 - kappa (1 - exp(-t / tau_c))`` (``leg_giveway_fraction``,
  ``collapse_time_s``); a destabilising push ``F_c exp(-t/tau_c)`` and a stumble
  speed start the fall in its direction;
* the **harness rope** hangs from the walker (attachment above the walker's
  centre, ``harness_length_m`` above the pelvis): at the onset the BWS drive's
  slow force loop (section 3.2) has set it to carry ``T0 = BWS m g``; on the
  fall's time scale it is a tether of that length, tension
  ``T = max(0, k_h (l - l0) + c_h dl/dt)`` (taut when stretched, slack when the
  pelvis rises), pulling the pelvis towards the attachment.  So the rope holds
  the patient (vertically, and sideways like a pendulum) when the walker stays
  under the torso; when the walker runs away with the falling torso the rope
  stays vertical and gives no horizontal restoring force;
* the **hands** pull on the handle through the interaction spring, at most
  ``hand_force_max_n``.

Outcome, from the torso's state with the harness in the loop:

* **fell**: the torso's horizontal excursion from the stance foot reaches
  ``fall_limit_m``, or the pelvis has descended ``descent_limit_m``;
* **caught**: the fall has been *arrested* for ``rest_hold_s`` -- the torso
  moves outward (away from the stance foot) slower than ``rest_speed_mps`` and
  is not pushed outward (net outward force below ``rest_accel_mps2`` times its
  mass), the pelvis neither descends nor rises faster than ``rest_speed_mps``
  and the gait's residual velocity has died out; moving back towards upright is
  allowed.  The patient then regains their footing and stands.

Every parameter, its value and its source are in ``docs/fall-prevention.md``
("The simulated patient").  The integration is scalar (no allocation per step).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
G_MPS2 = 9.81
FOUR_PI = 4 * math.pi

#: Fall direction -> (forward, left) components in the patient's heading frame.
FALL_VECTORS: dict[str, tuple[float, float]] = {
    "forward": (1.0, 0.0),
    "backward": (-1.0, 0.0),
    "left": (0.0, 1.0),
    "right": (0.0, -1.0),
}


@dataclass(frozen=True)
class Subject:
    """One simulated patient (SI units; sources in ``docs/fall-prevention.md``).

    ``sway_skew`` in [0, 0.35) skews the sway shape (0 = sinusoid) and
    ``sway_asymmetry`` shifts the sway's time split between the left and right
    step (0 = symmetric; hemiparetic gait is asymmetric).
    ``forward_oscillation`` is the per-step oscillation of the forward speed as a
    fraction of it (two per stride).  In a fall the gait's own velocity dies out
    with ``fall_stop_time_s`` while the torso topples.
    """

    name: str = "S1"
    mass_kg: float = 70.0
    pendulum_length_m: float = 1.0
    body_weight_support: float = 0.3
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
    leg_giveway_fraction: float = 0.5
    fall_limit_m: float = 0.35
    descent_limit_m: float = 0.3
    fall_stop_time_s: float = 0.3
    harness_length_m: float = 0.9
    harness_stiffness_n_m: float = 8000.0
    harness_damping_ns_m: float = 400.0
    postural_damping_ns_m: float = 140.0
    knee_lock_stiffness_n_m: float = 20000.0
    knee_lock_damping_ns_m: float = 500.0
    hand_force_max_n: float = 90.0
    yield_reaction_s: float = 0.5
    yield_pause_s: float = 2.0
    yield_relax_s: float = 0.5
    yield_arm_tone: float = 0.1
    rest_speed_mps: float = 0.03
    rest_hold_s: float = 0.5
    rest_accel_mps2: float = 0.05

    @property
    def collapse_force_n(self) -> float:
        """``F_c``: the destabilising push at the fall onset, a fraction of body weight [N]."""
        return self.collapse_fraction * self.mass_kg * G_MPS2

    @property
    def toppling_stiffness_n_m(self) -> float:
        """``k_d = m g (1 - BWS) / L`` [N/m]: the stance leg's toppling stiffness at the onset."""
        return self.mass_kg * G_MPS2 * (1.0 - self.body_weight_support) / self.pendulum_length_m

    @property
    def harness_tension_n(self) -> float:
        """``T0 = BWS m g`` [N]: the rope tension the BWS drive holds during gait (section 3.2)."""
        return self.body_weight_support * self.mass_kg * G_MPS2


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
    """Fall onset time [s] and direction ``left``, ``right``, ``forward`` or ``backward``."""

    onset_s: float
    direction: str = "right"


class PatientState:
    """Ground truth of the patient (world frame), plain floats (read by the backend's truth)."""

    __slots__ = (
        "blocked_s",
        "caught",
        "cvx",
        "cvy",
        "dx",
        "dy",
        "e",
        "ed",
        "fall_time_s",
        "fallen",
        "falling",
        "fx",
        "fy",
        "h",
        "h0",
        "hand_limited",
        "harness_fx",
        "harness_fy",
        "hd",
        "l0",
        "max_descent_m",
        "mz",
        "outcome_time_s",
        "ox",
        "oy",
        "path_heading_rad",
        "path_x",
        "path_y",
        "pause_s",
        "peak_hand_n",
        "peak_harness_h_n",
        "peak_load_n",
        "rest_s",
        "stride_phase",
        "tension_n",
        "tone",
        "tvx",
        "tvy",
        "tw_f",
        "tw_l",
        "tw_w",
        "tx",
        "ty",
        "walking",
    )

    def __init__(self, x: float = 0.0, y: float = 0.0, heading: float = 0.0) -> None:
        self.path_x, self.path_y, self.path_heading_rad = x, y, heading
        self.tw_f = self.tw_l = self.tw_w = 0.0
        self.tx, self.ty, self.tvx, self.tvy = x, y, 0.0, 0.0
        self.stride_phase = 0.0
        self.fx = self.fy = self.mz = 0.0
        self.falling = self.fallen = self.caught = False
        self.fall_time_s = 0.0
        self.dx = self.dy = 0.0
        self.ox, self.oy, self.cvx, self.cvy = x, y, 0.0, 0.0
        self.e = self.ed = self.h = self.hd = 0.0
        self.l0 = self.tension_n = 0.0
        self.rest_s = self.blocked_s = self.pause_s = 0.0
        self.hand_limited = False
        self.harness_fx = self.harness_fy = 0.0
        self.walking = False
        self.peak_hand_n = self.peak_harness_h_n = self.max_descent_m = 0.0
        self.outcome_time_s = -1.0
        self.h0 = 0.0
        self.tone = 1.0
        self.peak_load_n = 0.0

    @property
    def torso_m(self) -> Array:
        return np.array([self.tx, self.ty])

    @torso_m.setter
    def torso_m(self, p: Array) -> None:
        self.tx, self.ty = float(p[0]), float(p[1])

    @property
    def torso_velocity_mps(self) -> Array:
        return np.array([self.tvx, self.tvy])

    @torso_velocity_mps.setter
    def torso_velocity_mps(self, v: Array) -> None:
        self.tvx, self.tvy = float(v[0]), float(v[1])

    @property
    def path_position_m(self) -> Array:
        """Where the intended path is now (world) [m] (settable: sim.soak's tether moves it)."""
        return np.array([self.path_x, self.path_y])

    @path_position_m.setter
    def path_position_m(self, p: Array) -> None:
        self.path_x, self.path_y = float(p[0]), float(p[1])

    @property
    def path_twist(self) -> Array:
        """The smoothed ``(v_fwd, v_lat, yaw_rate)`` the patient walks (settable)."""
        return np.array([self.tw_f, self.tw_l, self.tw_w])

    @path_twist.setter
    def path_twist(self, tw: Array) -> None:
        self.tw_f, self.tw_l, self.tw_w = float(tw[0]), float(tw[1]), float(tw[2])

    @property
    def interaction_force_n(self) -> Array:
        """Handle force on the walker (world) [N]."""
        return np.array([self.fx, self.fy])

    @property
    def fall_excursion_m(self) -> float:
        """Torso excursion from the stance foot along the fall direction [m]."""
        return self.e

    @property
    def descent_m(self) -> float:
        """Pelvis descent below its height at the onset [m] (0 before a fall)."""
        return 0.0 if not self.falling else max(0.0, self.h0 - self.h)

    @property
    def outcome(self) -> str:
        """``""`` (no fall yet), ``falling``, ``caught`` or ``fell``."""
        if not self.falling:
            return ""
        return "fell" if self.fallen else ("caught" if self.caught else "falling")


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
    harness
        False: no rope (an unsupported fall, for the fall-kinematics check).
    """

    def __init__(
        self,
        subject: Subject,
        segments: list[Segment],
        fall: Fall | None = None,
        smoothing_s: float = 0.6,
        harness: bool = True,
    ) -> None:
        self.subject, self.segments, self.fall = subject, segments, fall
        self.smoothing_s = smoothing_s
        self.harness = harness
        ends, t = [], 0.0
        for s in segments:
            t += s.duration_s
            ends.append(t)
        self._ends = ends
        self._seg = 0
        self.state = PatientState()

    def reset(self, walker_position_m: Array, walker_heading_rad: float) -> None:
        self.state = PatientState(float(walker_position_m[0]), float(walker_position_m[1]), float(walker_heading_rad))
        self._seg = 0

    def intended_twist(self, t_s: float) -> tuple[float, float, float]:
        """Commanded ``(v_fwd, v_lat, yaw_rate)`` of the segment active at ``t_s``."""
        ends = self._ends
        i = self._seg if self._seg == 0 or ends[self._seg - 1] <= t_s else 0  # time only moves on
        while i < len(ends) and ends[i] <= t_s:
            i += 1
        self._seg = i
        if i >= len(self.segments):
            return 0.0, 0.0, 0.0
        s = self.segments[i]
        return s.speed_mps, s.lateral_speed_mps, s.yaw_rate_rad_s

    @property
    def duration_s(self) -> float:
        return self._ends[-1] if self._ends else 0.0

    def step(
        self,
        t_s: float,
        dt_s: float,
        walker_position_m: Array,
        walker_velocity_mps: Array,
        walker_heading_rad: float,
        walker_yaw_rate: float,
    ) -> None:
        """Advance the patient ``dt_s`` and update the interaction force on the walker."""
        self.step_xy(
            t_s,
            dt_s,
            float(walker_position_m[0]),
            float(walker_position_m[1]),
            float(walker_velocity_mps[0]),
            float(walker_velocity_mps[1]),
            walker_heading_rad,
            walker_yaw_rate,
        )

    def step_xy(
        self,
        t_s: float,
        dt_s: float,
        wx: float,
        wy: float,
        wvx: float,
        wvy: float,
        walker_heading_rad: float,
        walker_yaw_rate: float,
    ) -> None:
        """:meth:`step` on scalars (the oracle's fast path)."""
        self.run(t_s, dt_s, ((wx, wy, walker_heading_rad, wvx, wvy, walker_yaw_rate),))

    def run(self, t_s: float, dt_s: float, walker: Sequence[tuple[float, ...]]) -> float:
        """Advance the patient one ``dt_s`` per walker state, the first at ``t_s`` (then ``t_s + dt_s``, ...).

        ``walker`` holds ``(x, y, psi, v_x, v_y, Omega)`` per step (world frame: position,
        heading, velocity, yaw rate), as :meth:`sim.plant.WalkerPlant.advance` records them.
        The gait and the handle's spring-damper run on local floats (the fall on the
        state, :meth:`_fall_step`); the state is written back after the last step.
        Returns the time of the last step.
        """
        st, sub, fall = self.state, self.subject, self.fall
        onset = math.inf if fall is None else fall.onset_s
        # constants of the step (the same floats every step computed)
        k_relax = dt_s / sub.yield_relax_s
        k_smooth = dt_s / self.smoothing_s
        d_phase = dt_s / sub.stride_time_s
        tone_relaxed = sub.yield_arm_tone
        speed = max(sub.speed_mps, 1e-6)
        amp, skew, asym, stride = sub.sway_amplitude_m, sub.sway_skew, sub.sway_asymmetry, sub.stride_time_s
        neg_osc = -sub.forward_oscillation
        k_int, b_int = sub.interaction_stiffness_n_m, sub.interaction_damping_ns_m
        hand_max = sub.hand_force_max_n
        reach = hand_max / k_int
        yield_reaction, yield_pause = sub.yield_reaction_s, sub.yield_pause_s
        k_yaw, b_yaw = sub.yaw_stiffness_nm_rad, sub.yaw_damping_nms_rad
        cos, sin, hypot = math.cos, math.sin, math.hypot
        # the state, in locals
        falling = st.falling
        px, py, heading = st.path_x, st.path_y, st.path_heading_rad
        tw_f, tw_l, tw_w = st.tw_f, st.tw_l, st.tw_w
        tx, ty, tvx, tvy = st.tx, st.ty, st.tvx, st.tvy
        phase, pause, tone, blocked, walking = st.stride_phase, st.pause_s, st.tone, st.blocked_s, st.walking
        fx, fy, mz, hand_limited = st.fx, st.fy, st.mz, st.hand_limited
        peak_hand, peak_load = st.peak_hand_n, st.peak_load_n
        harness_fx, harness_fy = st.harness_fx, st.harness_fy
        seg_end = -math.inf
        f = lat = w = 0.0
        t = t_last = t_s
        for wx, wy, psi_w, wvx, wvy, w_w in walker:
            if not falling and t >= onset:
                st.path_heading_rad, st.tx, st.ty, st.tvx, st.tvy = heading, tx, ty, tvx, tvy
                self._start_fall(wx, wy)
                falling, walking, pause = True, st.walking, st.pause_s
            if not falling:  # gait
                if t >= seg_end:  # the segment active at t (time only moves on)
                    f, lat, w = self.intended_twist(t)
                    seg_end = self._ends[self._seg] if self._seg < len(self._ends) else math.inf
                gf, gl, gw = f, lat, w
                if pause > 0.0:  # gave way to a held walker: stand, relax the arms
                    pause -= dt_s
                    gf = gl = gw = 0.0
                    tone += k_relax * (tone_relaxed - tone)  # the arms go soft and the patient steps back to them
                    px += k_relax * (wx - px)
                    py += k_relax * (wy - py)
                elif tone < 1.0:
                    tone = tone + k_relax
                    if not tone < 1.0:
                        tone = 1.0
                walking = gf != 0.0 or gl != 0.0 or gw != 0.0
                tw_f += k_smooth * (gf - tw_f)
                tw_l += k_smooth * (gl - tw_l)
                tw_w += k_smooth * (gw - tw_w)
                c, s = cos(heading), sin(heading)
                px += dt_s * (c * tw_f - s * tw_l)
                py += dt_s * (s * tw_f + c * tw_l)
                heading += tw_w * dt_s
                # the sway grows with walking speed: standing still has no stride
                moving = hypot(tw_f, tw_l) / speed
                if not moving < 1.0:
                    moving = 1.0
                if moving > 0.05:
                    phase += d_phase
                c, s = cos(heading), sin(heading)
                sway = amp * moving * sway_shape(phase, skew, asym)
                # forward speed oscillates twice a stride: offset = integral of osc * v * sin(4 pi phase)
                surge = neg_osc * tw_f * stride / FOUR_PI * cos(FOUR_PI * phase)
                nx = px - s * sway + c * surge
                ny = py + c * sway + s * surge
                # give way: the hands push at most hand_force_max_n (the torso stays within reach of a held walker)
                ex, ey = nx - wx, ny - wy
                r = hypot(ex, ey)
                if r > reach:
                    cut = (r - reach) / r
                    nx -= cut * ex
                    ny -= cut * ey
                    px -= cut * ex
                    py -= cut * ey
                    blocked += dt_s
                    if blocked >= yield_reaction:
                        pause, blocked = yield_pause, 0.0
                else:
                    blocked = 0.0
                tvx, tvy = (nx - tx) / dt_s, (ny - ty) / dt_s
                tx, ty = nx, ny
            elif st.fallen or st.caught:
                tvx = tvy = 0.0
            else:
                st.tx, st.ty, st.tvx, st.tvy, st.fx, st.fy = tx, ty, tvx, tvy, fx, fy
                self._fall_step(dt_s, t, wx, wy, wvx, wvy)
                tx, ty, tvx, tvy = st.tx, st.ty, st.tvx, st.tvy
                harness_fx, harness_fy = st.harness_fx, st.harness_fy
            # the handle: spring-damper between torso and handle (section 5.2), world frame, at most hand_force_max_n
            k, b = tone * k_int, tone * b_int
            fx = k * (tx - wx) + b * (tvx - wvx)
            fy = k * (ty - wy) + b * (tvy - wvy)
            n = hypot(fx, fy)
            hand_limited = n > hand_max
            if hand_limited:
                fx, fy = fx * hand_max / n, fy * hand_max / n
                n = hand_max
            if n > peak_hand:  # max(peak, n), without the call
                peak_hand = n
            # the patient's whole horizontal load on the walker (hands + rope): what its wheels must hold
            load = hypot(fx + harness_fx, fy + harness_fy)
            if load > peak_load:
                peak_load = load
            mz = k_yaw * (heading - psi_w) + b_yaw * ((0.0 if falling else tw_w) - w_w)
            t_last = t
            t += dt_s
        st.path_x, st.path_y, st.path_heading_rad = px, py, heading
        st.tw_f, st.tw_l, st.tw_w = tw_f, tw_l, tw_w
        st.tx, st.ty, st.tvx, st.tvy = tx, ty, tvx, tvy
        st.stride_phase, st.pause_s, st.tone, st.blocked_s, st.walking = phase, pause, tone, blocked, walking
        st.fx, st.fy, st.mz, st.hand_limited = fx, fy, mz, hand_limited
        st.peak_hand_n, st.peak_load_n = peak_hand, peak_load
        return t_last

    # -- fall ---------------------------------------------------------------------
    def _start_fall(self, wx: float, wy: float) -> None:
        st, sub = self.state, self.subject
        assert self.fall is not None
        fwd, left = FALL_VECTORS[self.fall.direction]
        c, s = math.cos(st.path_heading_rad), math.sin(st.path_heading_rad)
        st.dx, st.dy = c * fwd - s * left, s * fwd + c * left
        st.falling = True
        st.walking = False
        st.pause_s = 0.0
        st.ox, st.oy = st.tx, st.ty
        st.e = 0.0
        vd = st.tvx * st.dx + st.tvy * st.dy
        # the gait's own velocity across the fall dies out; a stumble starts the fall along it
        st.cvx, st.cvy = st.tvx - vd * st.dx, st.tvy - vd * st.dy
        st.ed = vd + sub.stumble_speed_mps
        st.h = st.h0 = sub.pendulum_length_m
        st.hd = 0.0
        # the rope at the onset: length set by the drive to carry T0 = BWS m g (section 3.2)
        if self.harness:
            lx, ly, lz = wx - st.tx, wy - st.ty, sub.harness_length_m
            st.l0 = math.sqrt(lx * lx + ly * ly + lz * lz) - sub.harness_tension_n / sub.harness_stiffness_n_m
        st.fall_time_s = 0.0

    def _forces(
        self,
        e: float,
        ed: float,
        h: float,
        hd: float,
        px: float,
        py: float,
        pvx: float,
        pvy: float,
        wx: float,
        wy: float,
        wvx: float,
        wvy: float,
    ) -> tuple[float, float, float, float, float]:
        """Forces on the pelvis in the fall plane: (along d, vertical, rope tension, rope x, rope y)."""
        sub, st = self.subject, self.state
        m = sub.mass_kg
        # stance leg: strut foot -> pelvis carrying lambda(t) W0
        lam = 1.0 - sub.leg_giveway_fraction * (1.0 - math.exp(-st.fall_time_s / sub.collapse_time_s))
        w0 = m * G_MPS2 - (sub.harness_tension_n if self.harness else 0.0)
        rho = math.hypot(e, h)
        # the knee cannot extend the leg past its length: beyond it the leg's push drops (a push, never a pull)
        over = rho - sub.pendulum_length_m
        push = lam * w0
        if over > 0.0:
            rho_rate = (e * ed + h * hd) / rho
            push = max(0.0, push - sub.knee_lock_stiffness_n_m * over - sub.knee_lock_damping_ns_m * rho_rate)
        f_leg = push / rho if rho > 1e-6 else 0.0
        fd = f_leg * e + sub.collapse_force_n * math.exp(-st.fall_time_s / sub.collapse_time_s)
        fz = f_leg * h - m * G_MPS2
        fd -= sub.postural_damping_ns_m * ed
        tension = rx = ry = 0.0
        if self.harness:
            ax, ay, az = wx - px, wy - py, sub.pendulum_length_m + sub.harness_length_m - h
            length = math.sqrt(ax * ax + ay * ay + az * az)
            rate = (ax * (wvx - pvx) + ay * (wvy - pvy) - az * hd) / length  # dl/dt
            stretch = length - st.l0
            if stretch > 0.0:
                tension = max(0.0, sub.harness_stiffness_n_m * stretch + sub.harness_damping_ns_m * rate)
            rx, ry = tension * ax / length, tension * ay / length
            fd += rx * st.dx + ry * st.dy
            fz += tension * az / length
        return fd, fz, tension, rx, ry

    def _fall_step(self, dt_s: float, t_s: float, wx: float, wy: float, wvx: float, wvy: float) -> None:
        st, sub = self.state, self.subject
        m = sub.mass_kg
        st.fall_time_s += dt_s
        fd, fz, tension, rx, ry = self._forces(st.e, st.ed, st.h, st.hd, st.tx, st.ty, st.tvx, st.tvy, wx, wy, wvx, wvy)
        fd -= st.fx * st.dx + st.fy * st.dy  # the hands pull on the handle (the force on the walker, reversed)
        st.tension_n = tension
        st.harness_fx, st.harness_fy = -rx, -ry  # the rope's pull on the walker frame
        st.peak_harness_h_n = max(st.peak_harness_h_n, math.hypot(rx, ry))
        # semi-implicit Euler (stiff rope: velocity first)
        st.ed += dt_s * fd / m
        st.hd += dt_s * fz / m
        st.e += dt_s * st.ed
        st.h += dt_s * st.hd
        decay = math.exp(-dt_s / sub.fall_stop_time_s)
        st.cvx *= decay
        st.cvy *= decay
        st.ox += st.cvx * dt_s
        st.oy += st.cvy * dt_s
        st.tvx, st.tvy = st.ed * st.dx + st.cvx, st.ed * st.dy + st.cvy
        st.tx, st.ty = st.ox + st.e * st.dx, st.oy + st.e * st.dy
        descent = sub.pendulum_length_m - st.h
        st.max_descent_m = max(st.max_descent_m, descent)
        if abs(st.e) >= sub.fall_limit_m or descent >= sub.descent_limit_m:
            st.fallen = True
            st.outcome_time_s = t_s
            st.tvx = st.tvy = 0.0
            return
        # arrested: not moving outward, not pushed outward, not descending (moving back in is fine)
        side = 1.0 if st.e >= 0.0 else -1.0
        arrested = (
            side * st.ed < sub.rest_speed_mps
            and side * fd < sub.rest_accel_mps2 * m
            and abs(st.hd) < sub.rest_speed_mps
            and math.hypot(st.cvx, st.cvy) < sub.rest_speed_mps
        )
        st.rest_s = st.rest_s + dt_s if arrested else 0.0
        if st.rest_s >= sub.rest_hold_s:
            st.caught = True
            st.outcome_time_s = t_s
            st.tvx = st.tvy = 0.0

    # -- the handle -----------------------------------------------------------------
    def wrench_base(self, walker_heading_rad: float) -> Array:
        """True handle wrench ``(F_x, F_y, M_z)`` in the walker's base frame."""
        return np.array(self.wrench_base_floats(walker_heading_rad))

    def wrench_base_floats(self, walker_heading_rad: float) -> tuple[float, float, float]:
        """:meth:`wrench_base` as floats."""
        c, s = math.cos(walker_heading_rad), math.sin(walker_heading_rad)
        st = self.state
        return (c * st.fx + s * st.fy, -s * st.fx + c * st.fy, st.mz)
