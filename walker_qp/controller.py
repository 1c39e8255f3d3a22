"""The controller: one object, one ``step(measurement) -> command`` per cycle.

Pipeline (DESIGN.md): validate -> odometry + Kalman (ch. 6) -> trigger (7.2/7.4)
-> fall-prevention state -> admittance reference (ch. 5) -> QP safety filter
-> inverse kinematics (ch. 4).  It never touches a bus or a simulator: those sit
behind :class:`walker_qp.types.WalkerBackend`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

import solvers
from walker_qp.admittance import Admittance
from walker_qp.config import WalkerConfig
from walker_qp.estimation import (
    EncoderFilter,
    KalmanBank,
    Odometry,
    SharedPrediction,
    StateEstimator,
    torso_noise,
)
from walker_qp.fall_prevention import FallPrevention, SpeedObserver, TunnelState
from walker_qp.kinematics import PACK3, Kinematics
from walker_qp.log import RateLimitedLog
from walker_qp.safety_filter import FilterResult, SafetyFilter, TunnelInputs, make_backend
from walker_qp.stop import StopStep
from walker_qp.triggers import SafetyZone, TriggerInputs, make_trigger
from walker_qp.tunnel import drag_anchor, support_force
from walker_qp.types import Command, Measurement

Array = NDArray[np.float64]

#: The stage clock (``time.perf_counter``, bound once: a module attribute lookup less per mark).
_clock = time.perf_counter
_F64 = np.dtype(np.float64)

#: Fault name -> bit in :attr:`Command.fault_bits` (also in the DBC status frame).
FAULT_BITS: dict[str, int] = {
    "force_invalid": 1 << 0,
    "encoder_invalid": 1 << 1,
    "stale": 1 << 2,
    "qp_fallback": 1 << 3,
    "bus_error": 1 << 4,
    "drive_silent": 1 << 5,
    "frame_invalid": 1 << 6,
    "deadline": 1 << 7,
    "drive_fault": 1 << 8,
    "estop": 1 << 9,
    "masquerade": 1 << 10,
    "estop_silent": 1 << 11,
    "stop_decel_exceeded": 1 << 12,
    "frame_late": 1 << 13,
}

#: Faults that force a controlled stop (the rest degrade one cycle only).
#: ``stop_requested``: a signal or the operator asked the run to end (walker_qp.loop.run_loop).
#: ``masquerade`` (a second sender on the bus) and ``estop_silent`` (the e-stop cannot be heard) come
#: from the CAN watchdogs (hw/watchdog.py); ``stop_decel_exceeded`` marks a stop cycle, it starts none.
STOP_FAULTS = frozenset(
    {
        "stale",
        "bus_error",
        "drive_silent",
        "encoder_invalid",
        "drive_fault",
        "estop",
        "stop_requested",
        "masquerade",
        "estop_silent",
    }
)


def clamp_wheels(wheels: Sequence[float], w_max: float) -> list[float]:
    """Wheel commands inside ``[-w_max, w_max]`` exactly.

    :func:`walker_qp.safety_filter.enforce_hard_limits` makes ``T @ u`` exact; the scalar
    inverse kinematics of the hot path can round a twist on the boundary one ulp past it
    (found by ``python -m sim.soak``: -1.0000000000000002 m/s of a 1 m/s limit).  The clamp
    moves a command by at most that rounding.
    """
    return [w_max if w > w_max else (-w_max if w < -w_max else w) for w in wheels]


def make_solver(cfg: WalkerConfig, name: str | None = None) -> solvers.Backend:
    """The QP backend named by config (or ``name``): :func:`walker_qp.safety_filter.make_backend`."""
    return make_backend(cfg, name)


def torso_reading(
    x_m: float,
    y_m: float,
    psi_rad: float,
    force_world_n: tuple[float, float],
    velocity_world: tuple[float, float],
    stiffness_n_m: float,
    damping_ns_m: float,
) -> tuple[float, float, float]:
    """Torso reading from the walker pose ``(x, y, psi)`` and the handle force (section 5.2).

    The interaction ``F = K (p_t - p_w) + b (v_t - v_w)`` gives
    ``p_w + F/K + (b/K) v_w = p_t + (b/K) v_t``, linear in the torso's state: the
    torso filter's ``H = [1, b/K, 0]``.  The walker's heading rides along (third
    axis), so the SGC's heading frame comes from the same responsive filter.
    """
    tau = damping_ns_m / stiffness_n_m
    return (
        x_m + force_world_n[0] / stiffness_n_m + tau * velocity_world[0],
        y_m + force_world_n[1] / stiffness_n_m + tau * velocity_world[1],
        psi_rad,
    )


def rot2(angle_rad: float) -> Array:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s], [s, c]])


#: The torso reading handed to the trigger while the force is invalid (no evidence of a fall).
NAN_XY: Array = np.full(2, math.nan)
NAN_XY.setflags(write=False)

#: Each fall-prevention state's name (``TunnelState.value``: an enum's ``value`` is a descriptor
#: lookup, a dict's a fraction of it; issue #13).
STATE_NAMES: dict[TunnelState, str] = {s: s.value for s in TunnelState}

#: Stages of one cycle, in order, as :meth:`Controller.stage_times_us` reports them.
STAGES = (
    "validate",
    "odometry",
    "estimators",
    "trigger",
    "admittance",
    "qp_build",
    "solve",
    "guard",
    "inverse_kinematics",
    "record",
)


@dataclass
class ControllerStats:
    """Counters a researcher and an operator need."""

    cycles: int = 0
    fallbacks: int = 0
    fallback_reasons: dict[str, int] = field(default_factory=dict)
    faults: dict[str, int] = field(default_factory=dict)
    triggers: int = 0
    stop_cycles: int = 0


class Controller:
    """Admittance + fall prevention + QP safety filter for one walker.

    Parameters
    ----------
    cfg
        Configuration.
    solver
        QP backend (default: ``cfg.qp.solver``).
    alphas0_rad
        Caster angles at start [rad] (homed).
    kalman
        ``"schedule"`` (default): the Kalman filters as :class:`KalmanBank`;
        ``"filterpy"``: filterpy's ``KalmanFilter`` per axis (the reference).
    """

    def __init__(
        self,
        cfg: WalkerConfig,
        solver: solvers.Backend | None = None,
        alphas0_rad: Array | None = None,
        kalman: str = "schedule",
    ) -> None:
        self.cfg = cfg
        self.dt_s = cfg.dt_s
        self.kin = Kinematics(cfg.geometry)
        self.admittance = Admittance(cfg.admittance, self.dt_s)
        self.solver = solver if solver is not None else make_solver(cfg)
        self.filter = SafetyFilter(cfg, self.solver)
        # the safe stop's step: deceleration bound and wheel box in one problem (walker_qp.stop)
        self.stop_step = StopStep(
            cfg.limits.wheel_speed_max_mps, cfg.control.decel_mps2 * self.dt_s, cfg.geometry.asoc_distance_l_m
        )
        # the walker's Kalman filters (eqs 6.4-6.9) and the torso's, through the interaction model of
        # section 5.2: the reading p_walker + F/K + (b/K) v_walker sees p + (b/K) v of the torso.
        # ``kalman="schedule"`` runs them as one precomputed-gain bank each (same numbers as filterpy,
        # see walker_qp.estimation); ``kalman="filterpy"`` runs filterpy itself (reference, benchmarks).
        est_cls: Any = {"schedule": KalmanBank, "filterpy": StateEstimator}[kalman]
        self.kalman = kalman
        tau_i = cfg.interaction.damping_ns_m / cfg.interaction.stiffness_n_m
        h_torso = np.array([1.0, tau_i, 0.0])
        self.estimator = est_cls(cfg.estimator, self.dt_s)
        self.torso = est_cls(
            cfg.estimator,
            self.dt_s,
            noise=torso_noise(cfg.estimator, self.dt_s),
            h_rows=[h_torso, h_torso, np.array([1.0, 0.0, 0.0])],
        )
        self.odometry = Odometry(
            self.kin,
            np.zeros(2),
            reference_readings=max(1, round(cfg.estimator.caster_reference_window_s / self.dt_s)),
            # a wheel-pair difference 6 sigma (of a difference of two readings) off the mean: the caster turns
            reference_tolerance_m=2.0 * math.sqrt(2.0) * cfg.sensor.encoder_accuracy_m,
        )
        # the wheel readings are filtered before the odometry (estimation.EncoderFilter: raw noise through
        # the caster kinematics drifts the pose in proportion to the rate)
        self.encoders = EncoderFilter(cfg.estimator, cfg.sensor, self.dt_s)
        # the banks' predictions in one product at the top of each cycle (estimation.SharedPrediction)
        banks = [b for b in (self.estimator, self.torso) if isinstance(b, KalmanBank)]
        if banks and self.encoders.enabled:
            banks.insert(0, self.encoders.bank)
        self._predict = SharedPrediction(banks).predict if banks else None
        self._z = np.zeros(3)  # the torso filter's reading, reused every cycle
        # the estimates' views handed on each cycle: a bank's state array is never replaced (filterpy's
        # reference estimator makes a new one at each reset: its views are made each cycle)
        es, ts = self.estimator.state, self.torso.state
        self._views = (
            (es[:2, 0], es[:2, 1], es[:2, 2], ts[:2, 0], ts[:2, 1], ts[:2, 2]) if kalman == "schedule" else None
        )
        # views handed to the trigger each cycle (a trigger reads its inputs within the cycle, keeps no view)
        self._z_xy = self._z[:2]
        self._pose_xy = self.odometry.pose[:2]
        self._max_force_n = cfg.sensor.max_force_n
        self._stale_after_s = cfg.control.stale_after_s
        self._jump_step_m = 5.0 * cfg.limits.wheel_speed_max_mps * self.dt_s  # per cycle since the last valid reading
        self._w_max = cfg.limits.wheel_speed_max_mps
        self._jump_slack_m = 5.0 * cfg.sensor.encoder_accuracy_m
        self._k_int, self._b_int = cfg.interaction.stiffness_n_m, cfg.interaction.damping_ns_m
        self._lever_m = cfg.geometry.asoc_distance_l_m
        #: perf_counter marks at the end of each stage of the last cycle (see :meth:`stage_times_us`)
        self.marks = [0.0] * 9
        self.trigger = make_trigger(cfg.trigger, self.dt_s)
        self._zone = isinstance(self.trigger, SafetyZone)
        self.fall = FallPrevention(cfg.tunnel, cfg.plant, cfg.interaction)
        self.speed = SpeedObserver(cfg.tunnel.speed_filter_bandwidth_rad_s, self.dt_s)
        self.log = RateLimitedLog()
        self.reset(alphas0_rad)

    def reset(self, alphas0_rad: Array | None = None, pose0: Array | None = None) -> None:
        """Forget all state (estimates, trigger, tunnel, command history, counters)."""
        homed = self.cfg.geometry.homed_caster_angle_rad
        a0 = np.full(2, homed) if alphas0_rad is None else np.asarray(alphas0_rad, dtype=float)
        self.odometry.reset(a0, pose0)
        self.encoders.reset()
        self._last_raw: list[float] | None = None  # the last valid raw reading (the jump check)
        self.estimator.reset(pose0)
        self.torso.reset(pose0)
        self.trigger.reset()
        self.fall.reset()
        self.speed.reset()
        self.solver.reset()
        # the reset dropped the backend's workspace: set it up again here, outside the loop, so the
        # first real cycle is a warm update and not a set-up that can overrun the solve deadline
        self.filter.warm_up()
        self.u_prev = np.zeros(3)
        self._encoder_gap = 0  # cycles since the last valid encoder reading
        self._stale_estimates = False  # a fault stop skipped the estimators' updates
        self.stats = ControllerStats()
        self.record: dict[str, Any] = {}

    def warm_up(self) -> bool:
        """Right before a loop's first cycle: the primary solver's update path once more (issue #13).

        A backend's start-up (the CAN nodes' boot: SDO writes, NMT, threads) runs between the
        controller's construction, whose warm-up set the solver up, and the first cycle, and leaves
        the caches cold: the first real solve then cost ~85-220 us of CPU on the default run
        (load 4) against ~20-60 us later.  Only a controller that has not stepped since its
        :meth:`reset` is warmed (its solver holds the warm-up's dummy solution, which one more
        dummy solve leaves as it is: the same numbers, ``tests/test_hot_path.py``); returns whether it was.
        """
        if self.stats.cycles or self.record:
            return False
        self.filter.warm_primary()
        return True

    # -- validation -------------------------------------------------------------
    def _validate(self, meas: Measurement) -> tuple[list[float], list[float] | None, list[str]]:
        """The wrench (zeros if invalid) and the wheel positions (None if invalid) as floats, and the faults."""
        faults = list(meas.faults)
        wrench = meas.wrench_base
        if type(wrench) is not np.ndarray or wrench.dtype is not _F64:  # a float64 array is used as it is
            wrench = np.asarray(wrench, dtype=float)
        lim = self._max_force_n
        ok = wrench.shape == (3,)
        if ok:
            w = wrench.tolist()
            fx, fy, mz = w
            ok = math.isfinite(fx) and math.isfinite(fy) and math.isfinite(mz) and abs(fx) <= lim and abs(fy) <= lim
        if not ok:
            faults.append("force_invalid")
            w = [0.0, 0.0, 0.0]  # no push: the admittance decays on its own damping
        wheels = meas.wheel_positions_m
        if type(wheels) is not np.ndarray or wheels.dtype is not _F64:
            wheels = np.asarray(wheels, dtype=float)
        ok = wheels.shape == (4,)
        pos: list[float] | None = None
        if ok:
            pos = wheels.tolist()
            ok = math.isfinite(pos[0]) and math.isfinite(pos[1]) and math.isfinite(pos[2]) and math.isfinite(pos[3])
        last = self._last_raw
        if ok and last is not None:
            assert pos is not None
            # the wheels may have moved for every cycle since the last valid reading (an outage
            # must not leave the comparison stale for ever: that was a silent permanent stop)
            gap = self._encoder_gap + 1
            jump = self._jump_step_m * gap + self._jump_slack_m
            ok = (
                abs(pos[0] - last[0]) <= jump
                and abs(pos[1] - last[1]) <= jump
                and abs(pos[2] - last[2]) <= jump
                and abs(pos[3] - last[3]) <= jump
            )
        self._encoder_gap = 0 if ok else self._encoder_gap + 1
        if ok:
            self._last_raw = pos
        if not ok:
            faults.append("encoder_invalid")
        age = meas.age_s
        if not math.isfinite(age) or age > self._stale_after_s:
            faults.append("stale")
        return w, (pos if ok else None), faults

    # -- support law --------------------------------------------------------------
    def _tunnel_inputs(
        self, pos: Array, vel_cmd_world: Array, force_world: Array, heading: float
    ) -> TunnelInputs | None:
        """The support law's rows for this cycle, or None when no support is due."""
        tun = self.cfg.tunnel
        if self._zone:
            return self._zone_inputs(pos, vel_cmd_world, force_world, heading)
        if not self.fall.tunnel_on:
            return None
        k = np.full(2, tun.stiffness_n_m)
        reach = self.filter.builder.max_spring_force_n
        if self.fall.stopping:
            # the shaped stop: a spring about the planned stop, no damper (the ZV-shaped command is the
            # damping; a damper on v+ would read the plan itself as a push and cap it at 80 N)
            anchor, b = drag_anchor(pos, self.fall.stop_anchor(), k, reach), np.zeros(2)
        else:
            self.fall.anchor_m = drag_anchor(pos, self.fall.anchor_m, k, reach)
            anchor, b = self.fall.anchor_m, np.full(2, tun.damping_ns_m)
        return TunnelInputs(
            self.fall.ramp, heading, pos, self.fall.law_velocity(vel_cmd_world), anchor, force_world, k, b
        )

    def _zone_inputs(self, pos: Array, vel: Array, force: Array, heading: float) -> TunnelInputs | None:
        """Safety-zone dampers, eqs 7.2-7.8, in the zone's frame; None inside the free zone."""
        z, trig = self.cfg.trigger, self.trigger
        assert isinstance(trig, SafetyZone)
        y = trig.lateral(pos)
        if abs(y) <= z.zone_y1_m or trig.origin is None:
            return None
        side = math.copysign(1.0, y)
        r = rot2(trig.frame_rad).T
        pz, vz, fz = r @ (pos - trig.origin), r @ vel, r @ force
        outward = vz[1] * side > 0.0  # b+- of eqs 7.7-7.8: damp only moving out
        k = np.array([0.0, z.zone_stiffness_n_m])
        b = np.array([0.0, z.zone_damping_ns_m if outward else 0.0])
        anchor = np.array([pz[0], side * z.zone_y1_m])
        anchor = drag_anchor(pz, anchor, k, self.filter.builder.max_spring_force_n)
        return TunnelInputs(1.0, heading - trig.frame_rad, pz, vz, anchor, fz, k, b)

    # -- the cycle -------------------------------------------------------------------
    def step(self, meas: Measurement) -> Command:
        """One control cycle.  Never raises on bad input: it degrades and counts."""
        t_start = _clock()
        try:
            return self._step(meas, t_start)
        except Exception as e:  # last line of defence: a bug must still stop the walker safely
            self._count("internal_error")
            self.log.warning("internal", "controller internal error %s: %s; safe stop", type(e).__name__, e)
            return self._safe_stop(meas.t_s if math.isfinite(meas.t_s) else 0.0, ["internal_error"], t_start)

    def _count(self, fault: str) -> None:
        self.stats.faults[fault] = self.stats.faults.get(fault, 0) + 1

    def _safe_stop(self, t_s: float, faults: list[str], t_start: float) -> Command:
        """Decelerate towards rest within the slip/decel bound and the wheel box."""
        t = self.odometry.frame.t
        u = self.stop_step(self.u_prev, t)  # within the deceleration bound and the wheel box at the casters now
        if self.stop_step.last == "box_first":  # no command satisfies both here: the wheel box won
            faults = [*faults, "stop_decel_exceeded"]
            self._count("stop_decel_exceeded")
            self.log.warning(
                "stop_decel",
                "t=%.3f: the casters turned too far for a stop within the deceleration bound; wheel box kept",
                t_s,
            )
        self.u_prev = u
        self.stats.cycles += 1
        self.stats.stop_cycles += 1
        bits = sum(FAULT_BITS.get(f, 0) for f in faults)
        self.record = {
            "t_s": t_s,
            "faults": faults,
            "stop": True,
            "u_cmd": u.tolist(),
            "step_us": (_clock() - t_start) * 1e6,
            "state": self.fall.state.value,
        }
        return Command(t_s, t @ u, u, self.fall.state.value, False, bits, True)

    def stage_times_us(self, res: FilterResult | None = None) -> dict[str, float]:
        """Time of each stage of :data:`STAGES` in the last full cycle [us].

        ``qp_build`` and ``solve`` are the safety filter's and the backend's own
        timings; ``guard`` is the rest of the filter (result checks, fallback,
        hard-limit scaling, the backend wrapper).  Meaningless after a safe stop.
        """
        m = self.marks
        out = {name: (m[i + 1] - m[i]) * 1e6 for i, name in enumerate(STAGES[:5])}
        r = self.record
        build, solve = float(r.get("qp_build_us", 0.0)), float(r.get("qp_solve_us", 0.0))
        out["qp_build"], out["solve"] = build, solve
        out["guard"] = (m[6] - m[5]) * 1e6 - build - solve
        out["inverse_kinematics"] = (m[7] - m[6]) * 1e6
        out["record"] = (m[8] - m[7]) * 1e6
        return out

    def _step(self, meas: Measurement, t_start: float) -> Command:
        marks = self.marks
        marks[0] = t_start
        wrench, wheels, faults = self._validate(meas)
        for f in faults:
            self._count(f)
        if faults:
            self.log.warning("faults", "cycle t=%.3f faults: %s", meas.t_s, ",".join(faults))
        marks[1] = _clock()
        odo = self.odometry
        if self._predict is not None:
            self._predict()
        if wheels is not None:
            pose = odo.update4(*self.encoders.update4(*wheels))
        else:  # no reading: the pose is held and the encoder filter starts again at the next one
            self.encoders.predict()
            pose = odo.pose
        if faults and any(f in STOP_FAULTS for f in faults):
            self._stale_estimates = True
            return self._safe_stop(meas.t_s, faults, t_start)
        marks[2] = _clock()
        restart = self._stale_estimates
        if restart:
            # the filters missed the cycles of a fault stop (through an encoder outage the pose was
            # held, then took the whole displacement at once): their velocities are stale, and one
            # update would read the jump as a lurch of the torso (seen: a fall trigger 50 ms after a
            # 0.5 s outage).  They start again at this cycle's pose and the trigger re-arms.
            self._stale_estimates = False
            self.estimator.reset(pose)
            self.trigger.reset()
        x, y, psi = pose.tolist()
        e = self.estimator.correct((x, y, psi))  # p, v, a of x, then of y, then of psi
        est_t = [e[0::3], e[1::3], e[2::3]]  # rows p, v, a; columns x, y, psi
        heading, yaw_rate = e[6], e[7]
        c, s = math.cos(heading), math.sin(heading)
        fx, fy = wrench[0], wrench[1]
        force_world = (c * fx - s * fy, s * fx + c * fy)
        up0, up1, up2 = self.u_prev.tolist()
        vel_cmd_world = (c * up0 - s * up1, s * up0 + c * up1)

        # torso estimate (section 7.4: the SGC watches the torso), then trigger and state machine
        z = self._z
        zt = torso_reading(x, y, psi, force_world, vel_cmd_world, self._k_int, self._b_int)
        PACK3(z, 0, *zt)
        if restart:
            self.torso.reset(z)
        tf = self.torso.correct(zt)
        tor_t = [tf[0::3], tf[1::3], tf[2::3]]
        marks[3] = _clock()
        views = self._views
        if views is None:
            est, torso = self.estimator.state, self.torso.state
            views = (est[:2, 0], est[:2, 1], est[:2, 2], torso[:2, 0], torso[:2, 1], torso[:2, 2])
        pos = views[0]
        if self._zone:  # eq 7.1: the walker's own displacement
            inputs = TriggerInputs(meas.t_s, self.dt_s, pos, views[1], views[2], heading, yaw_rate)
        else:
            # the raw reading too (NaN while the force is invalid: a zeroed force is no evidence of a fall)
            inputs = TriggerInputs(
                meas.t_s,
                self.dt_s,
                views[3],
                views[4],
                views[5],
                tor_t[0][2],
                tor_t[1][2],
                (up0, up1, up2 * self._lever_m),
                self._z_xy if "force_invalid" not in faults else NAN_XY,
                psi,
                self._pose_xy,
            )
        fired = self.trigger.update(inputs)
        prev_state = self.fall.state
        if self._zone:
            state = TunnelState.SUPPORTING if fired else TunnelState.NORMAL
            self.fall.state = state
            event = "trigger" if fired and prev_state is TunnelState.NORMAL else ""
        else:
            valid = "force_invalid" not in faults  # an invalid (zeroed) force is never a calm user
            state = self.fall.update(
                self.dt_s,
                fired,
                pos,
                self.speed.update((x, y)),
                math.hypot(fx, fy) if valid else math.nan,
                vel_cmd_world,
                force_world if valid else None,
            )
            event = self.fall.event
            if event == "released":
                self.trigger.reset()
        if event == "trigger":
            self.stats.triggers += 1
        marks[4] = _clock()

        # admittance reference and the support law
        u_ref = self.admittance.reference((up0, up1, up2), wrench)
        tunnel = None
        if not self._zone and self.fall.coasting:
            # the walker keeps its trigger speed until its shaped stop will end under the torso
            # (FallPrevention.coast_s): no tunnel force yet, the wheel box still hard
            v0 = self.fall.v0_mps
            u_ref = np.array([c * v0[0] + s * v0[1], -s * v0[0] + c * v0[1], u_ref[2]])
        elif self._zone or self.fall.tunnel_on:
            tunnel = self._tunnel_inputs(pos.copy(), np.array(vel_cmd_world), np.array(force_world), heading)
        t = odo.frame.t  # T at the caster angles now, built once by the odometry
        marks[5] = _clock()
        res = self.filter.filter(u_ref, self.u_prev, t, tunnel)
        marks[6] = _clock()
        if res.source == "secondary":  # counted by reason in self.filter.stats
            self.log.warning("secondary", "QP primary rejected (%s); second solver's command used", res.reason)
        if res.source == "fallback":
            self.stats.fallbacks += 1
            key = res.reason.split(":")[0]
            self.stats.fallback_reasons[key] = self.stats.fallback_reasons.get(key, 0) + 1
            faults.append("qp_fallback")
            self.log.warning("fallback", "QP rejected (%s); fallback command used", res.reason)
        u = res.command
        u_list = u.tolist()
        w0, w1, w2, w3 = odo.frame.inverse(*u_list)
        wm = self._w_max  # clamp_wheels, written out
        wheels_cmd = [
            wm if w0 > wm else (-wm if w0 < -wm else w0),
            wm if w1 > wm else (-wm if w1 < -wm else w1),
            wm if w2 > wm else (-wm if w2 < -wm else w2),
            wm if w3 > wm else (-wm if w3 < -wm else w3),
        ]
        self.u_prev = u
        self.stats.cycles += 1
        bits = sum(FAULT_BITS.get(f, 0) for f in faults) if faults else 0
        state_name = STATE_NAMES[state]
        marks[7] = _clock()
        self.record = {
            "t_s": meas.t_s,
            "wheel_positions_m": wheels if wheels is not None else list(map(float, meas.wheel_positions_m)),
            "wrench_base": wrench,
            "faults": faults,
            "pose": [x, y, psi],
            "alphas_rad": list(odo.frame.alphas_rad),
            "odometry_residual_m": list(odo.residual),
            "est_position": est_t[0],
            "est_velocity": est_t[1],
            "est_acceleration": est_t[2],
            "torso_position": tor_t[0][:2],
            "torso_velocity": tor_t[1][:2],
            "torso_acceleration": tor_t[2][:2],
            "gait_heading": [tor_t[0][2], tor_t[1][2]],
            "trigger": self.trigger.name,
            "trigger_value": float(self.trigger.value),
            "fired": bool(fired),
            "fired_axis": self.trigger.fired_axis,
            "state": state_name,
            "event": event,
            "anchor": self.fall.anchor_m.tolist() if tunnel is not None else None,
            "u_ref": u_ref.tolist(),
            "u_cmd": u_list,
            "wheel_cmd_mps": wheels_cmd,  # the clamp's own list (the command holds an array copy)
            "qp_source": res.source,
            "qp_reason": res.reason,
            "qp_secondary_reason": res.secondary_reason,  # the second solver's rejection (replay honours it)
            "qp_status": res.status,
            "qp_iterations": res.iterations,
            "qp_solve_us": res.solve_us,
            "qp_build_us": res.build_us,
            "qp_slack_n": res.slack_n.tolist(),
            "qp_scale": res.scale,
            "qp_hard_violation": res.hard_violation,
            "support_force_n": self._support_force(tunnel, u_list) if tunnel is not None else [0.0, 0.0],
            "stop": False,
        }
        t_end = marks[8] = _clock()
        self.record["step_us"] = (t_end - t_start) * 1e6
        return Command(meas.t_s, np.array(wheels_cmd), u, state_name, event == "trigger", bits, False)

    def _support_force(self, tunnel: TunnelInputs, u: list[float]) -> list[float]:
        """Support force ``F_sup`` of the command sent (eq 7.28-7.29), tunnel frame [N]."""
        v_next = rot2(tunnel.heading_rad) @ np.array(u[:2])
        f = support_force(
            v_next, tunnel.position_m, tunnel.anchor_m, tunnel.damping_ns_m, tunnel.stiffness_n_m, self.dt_s
        )
        return np.asarray(f).tolist()
