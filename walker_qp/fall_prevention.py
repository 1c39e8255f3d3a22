"""Fall-prevention state machine: when the force tunnel is on, and where its anchor is.

States (explicit, logged every cycle)::

    normal --trigger--> supporting --at rest--> holding --rest + calm force
       ^                    ^                      |        for hold_time--> releasing
       |                    +------trigger---------+--------------------------+
       +---------------------------- ramp reaches 0 --------------------------+

* ``supporting``: tunnel on (ramp 1).  With ``tunnel.shaped_stop`` it begins with
  the platform's zero-vibration stop (:func:`walker_qp.tunnel.stop_profile`, eq
  5.3): the law's velocity state is the shaped stop for half a damped period,
  and the anchor ``x*, y*`` (eqs 7.28-7.29) is latched where that stop brings the
  walker to rest (the position at the trigger plus ``v0 d/v0``), so the spring
  does not pull the walker back through the stop; then eqs 7.26-7.29 hold the
  patient, damped so that no push within the slip bound moves the held walker
  above the rest speed (:func:`walker_qp.tunnel.rest_damping`).
* ``holding``: tunnel still on; the walker is at rest.  It is left when the
  walker has stayed at rest and the user has stayed calm -- force below
  ``release_force_n`` *and* not growing or turning faster than ``K_i v_rest`` (a
  torso still moving against the walker, section 5.2; relaxing is calm) -- for
  ``hold_time_s``, or, with
  ``manual_reset``, only by :meth:`FallPrevention.manual_reset`.  An invalid
  force (NaN: the controller flags and zeroes it) is never calm.
* ``releasing``: the slack weight ramps smoothly from 1 to 0 over
  ``release_ramp_s``; a new trigger goes back to ``supporting``.

"At rest" is judged on :class:`SpeedObserver` (odometry through a continuous-time
filter, lag ``2 / w`` = 0.13 s), not on the thesis's Kalman velocity, which lags
by about half a second (tested).  So a false trigger is released
``hold_time_s + release_ramp_s`` (2 s by default) after the user, at rest, has
relaxed their push below ``release_force_n``.

No chatter at the threshold: the trigger is latched (leaving ``supporting``
needs rest, not the trigger going quiet), and the trigger is re-armed only when
the ramp has finished.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from walker_qp.config import InteractionConfig, PlantConfig, TunnelConfig
from walker_qp.tunnel import coast_time, shaped_stop_distance, stop_displacement, stop_profile
from walker_qp.xcom import StateVariableFilter

Array = NDArray[np.float64]


class TunnelState(StrEnum):
    NORMAL = "normal"
    SUPPORTING = "supporting"
    HOLDING = "holding"
    RELEASING = "releasing"


class SpeedObserver:
    """Walker speed [m/s] from the odometry position: critically damped filter ``w^2/(s+w)^2``
    discretised exactly, so its lag (``2/w``) is the same at every control rate."""

    def __init__(self, bandwidth_rad_s: float, dt_s: float) -> None:
        self.svf = StateVariableFilter(bandwidth_rad_s, dt_s, 2)
        self.speed_mps = 0.0

    def reset(self) -> None:
        self.svf.reset()
        self.speed_mps = 0.0

    def update(self, position_m: Array | Sequence[float]) -> float:
        """The speed after this position ``(x, y, ...)`` (the last speed while it is not finite).

        Read as two floats (issue #13: ``np.all(np.isfinite(...))`` of a 2-vector costs
        microseconds a cycle); the filter gets the same two floats either way.
        """
        x0, x1 = float(position_m[0]), float(position_m[1])
        if not (math.isfinite(x0) and math.isfinite(x1)):
            return self.speed_mps
        _, v0, _, v1 = self.svf.update_floats((x0, x1))
        self.speed_mps = math.hypot(v0, v1)
        return self.speed_mps


@dataclass
class FallPrevention:
    """The state machine; :meth:`update` once per cycle."""

    cfg: TunnelConfig
    plant: PlantConfig = field(default_factory=PlantConfig)
    interaction: InteractionConfig = field(default_factory=InteractionConfig)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.state = TunnelState.NORMAL
        self.anchor_m = np.zeros(2)
        self.ramp = 0.0
        self._calm_s = 0.0
        self.trigger_count = 0
        self.event = ""
        self.since_trigger_s = 0.0
        self.v0_mps = np.zeros(2)
        self.stopping = False
        self._stop_ending = False
        self.coast_s = 0.0
        self.origin_m = np.zeros(2)
        self._force_filter: StateVariableFilter | None = None
        self._force_filter_dt = 0.0
        self.force_rate_n_s = 0.0

    @property
    def tunnel_on(self) -> bool:
        return self.state is not TunnelState.NORMAL

    def manual_reset(self) -> None:
        """Operator release from ``holding`` (``manual_reset = true``)."""
        if self.state is TunnelState.HOLDING:
            self.state = TunnelState.RELEASING

    @property
    def coasting(self) -> bool:
        """The walker keeps its trigger speed (``stop_under_torso``): no tunnel rows yet."""
        return self.stopping and self.since_trigger_s < self.coast_s - 1e-9

    def stop_velocity(self) -> Array | None:
        """The shaped stop's command [m/s, world] while it lasts, else None."""
        if not self.stopping:
            return None
        return self._profile()

    def stop_anchor(self) -> Array:
        """The anchor while the shaped stop lasts: where the planned stop has the platform now
        (:func:`walker_qp.tunnel.stop_displacement`), so the tunnel's spring acts on the deviation
        from the plan, and the stop is not capped by the 80 N rows as if it were a push."""
        pl = self.plant
        return self.origin_m + stop_displacement(self.since_trigger_s, self.v0_mps, pl.zeta, pl.wn_rad_s, self.coast_s)

    def _profile(self) -> Array | None:
        return stop_profile(self.since_trigger_s, self.v0_mps, self.plant.zeta, self.plant.wn_rad_s, self.coast_s)

    def _track_force_rate(self, dt_s: float, force_world_n: Array | Sequence[float] | None) -> float | None:
        """How fast [N/s] the user's planar force grows or turns; None when the force vector is not
        given or invalid (the filter restarts at the next valid reading).

        ``F`` and ``dF/dt`` through a critically damped filter of ``speed_filter_bandwidth_rad_s``
        (the lag of the speed judged "at rest"); the part of ``dF/dt`` along ``-F`` is dropped (the
        push shrinking towards zero: a user relaxing the arms, the torso stepping back to the
        handle, is calm), what is left is the torso moving away from the handle or across it.  A
        push below ``K_i v_rest hold_time_s`` (4.5 N: the torso within ``v_rest hold_time_s`` = 3 cm
        of the relaxed handle, by the interaction model) has no direction above the sensor's noise
        and the standing patient's sway, and counts as not changing.
        """
        f0 = f1 = math.nan
        if force_world_n is not None:  # two floats (issue #13: no numpy call on a 2-vector)
            f0, f1 = float(force_world_n[0]), float(force_world_n[1])
        if not (math.isfinite(f0) and math.isfinite(f1)):
            if self._force_filter is not None:
                self._force_filter.reset()
            self.force_rate_n_s = math.nan
            return None
        if self._force_filter is None or self._force_filter_dt != dt_s:
            self._force_filter = StateVariableFilter(self.cfg.speed_filter_bandwidth_rad_s, dt_s, 2)
            self._force_filter_dt = dt_s
        fx, rx, fy, ry = self._force_filter.update_floats((f0, f1))
        n = math.hypot(fx, fy)
        if n < self.interaction.stiffness_n_m * self.cfg.rest_speed_mps * self.cfg.hold_time_s:
            self.force_rate_n_s = 0.0
            return 0.0
        shrink = min(0.0, (rx * fx + ry * fy) / n)  # the radial rate, when the push shrinks
        self.force_rate_n_s = math.hypot(rx - shrink * fx / n, ry - shrink * fy / n)
        return self.force_rate_n_s

    def law_velocity(self, command_velocity_mps: Array) -> Array:
        """The velocity the tunnel law (eq 7.26, ``a = (v+ - v)/dt``) starts from this cycle.

        During the shaped stop it is the stop profile (``A2 v0``), at its end the
        profile's final value 0 (the shaper's second step), then the command sent
        last cycle (the thesis's law, integrated from its own output).
        """
        stop = self.stop_velocity()
        if stop is not None:
            return stop
        if self._stop_ending:
            self._stop_ending = False
            return np.zeros(2)
        return np.asarray(command_velocity_mps, dtype=float)

    def update(
        self,
        dt_s: float,
        fired: bool,
        position_m: Array,
        speed_mps: float,
        force_n: float,
        velocity_mps: Array | Sequence[float] | None = None,
        force_world_n: Array | Sequence[float] | None = None,
    ) -> TunnelState:
        """Advance one cycle.

        Parameters
        ----------
        fired
            The trigger says unstable this cycle.
        position_m
            Estimated world position ``(x, y)``.
        speed_mps
            Walker speed (:class:`SpeedObserver`).
        force_n
            Magnitude of the user's planar force; NaN when the reading is invalid.
        velocity_mps
            World velocity commanded last cycle (the shaped stop starts from it).
        force_world_n
            The user's force, world ``(F_x, F_y)``: when the shaped stop ends the
            anchor is re-latched so that the spring balances it (no step in force).
        """
        c = self.cfg
        self.event = ""
        s = self.state
        self.since_trigger_s += dt_s
        force_rate = self._track_force_rate(dt_s, force_world_n)
        if self.stopping and (self.state is not TunnelState.SUPPORTING or self._profile() is None):
            self.stopping, self._stop_ending = False, True
            f = None if force_world_n is None else np.asarray(force_world_n[:2], dtype=float)
            if f is not None and np.all(np.isfinite(f)):
                # the walker has come to rest: hold it here against the push it feels now (eq 7.28-7.29
                # with K (x - x*) = F), so the spring does not start by giving way to that push
                self.anchor_m = np.array(position_m[:2], dtype=float) - f / c.stiffness_n_m
        if fired and s in (TunnelState.NORMAL, TunnelState.RELEASING):
            self.state = TunnelState.SUPPORTING
            p = np.array(position_m[:2], dtype=float)
            v0 = np.zeros(2) if velocity_mps is None else np.array(velocity_mps[:2], dtype=float)
            if not np.all(np.isfinite(v0)):
                v0 = np.zeros(2)
            self.v0_mps = v0
            self.since_trigger_s = 0.0
            self.stopping, self._stop_ending = c.shaped_stop, False
            self.coast_s = 0.0
            f = None if force_world_n is None else np.asarray(force_world_n[:2], dtype=float)
            moving = math.hypot(float(v0[0]), float(v0[1])) >= c.rest_speed_mps
            if c.shaped_stop and c.stop_under_torso and moving and f is not None and np.all(np.isfinite(f)):
                # the torso leads the walker by F/K_i (section 5.2): go on until the stop ends under it.
                # Not a walker at rest: keeping it going (seen: a start at 0.02 m/s, the platform still
                # rising to 0.035 m/s) is a rebound above the rest speed
                pl = self.plant
                self.coast_s = coast_time(v0, f / self.interaction.stiffness_n_m, pl.zeta, pl.wn_rad_s, c.max_coast_s)
            ahead = shaped_stop_distance(self.plant.zeta, self.plant.wn_rad_s) if c.shaped_stop else 0.0
            self.origin_m = p.copy()
            self.anchor_m = p + (self.coast_s + ahead) * v0
            self.ramp = 1.0
            self._calm_s = 0.0
            self.trigger_count += 1
            self.event = "trigger"
            return self.state
        at_rest = speed_mps < c.rest_speed_mps
        if s is TunnelState.SUPPORTING and at_rest and not self.stopping:
            self.state = TunnelState.HOLDING
            self._calm_s = 0.0
            self.event = "at_rest"
        elif s is TunnelState.HOLDING:
            # a calm user: a small push that is not growing or turning.  By the interaction model
            # (section 5.2, F = K_i (x_t - x) + b_i (x_t' - x')) a torso moving at v against the held
            # walker changes the force at K_i v: a patient still falling slowly (seen: a lateral fall
            # at 0.1 m/s under a 23 N push, released and fell) is not calm; one relaxing the push is
            steady = force_rate is None or force_rate < self.interaction.stiffness_n_m * c.rest_speed_mps
            calm = at_rest and math.isfinite(force_n) and force_n < c.release_force_n and steady
            self._calm_s = self._calm_s + dt_s if calm else 0.0
            if not c.manual_reset and self._calm_s >= c.hold_time_s - 1e-9:
                self.state = TunnelState.RELEASING
                self.event = "release"
        elif s is TunnelState.RELEASING:
            self.ramp = max(0.0, self.ramp - dt_s / c.release_ramp_s) if c.release_ramp_s > 0 else 0.0
            if self.ramp <= 0.0:
                self.state = TunnelState.NORMAL
                self.event = "released"
        return self.state
