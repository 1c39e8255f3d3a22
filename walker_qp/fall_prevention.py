"""Fall-prevention state machine: when the force tunnel is on, and where its anchor is.

States (explicit, logged every cycle)::

    normal --trigger--> supporting --at rest--> holding --rest + normal force
       ^                    ^                      |        for hold_time--> releasing
       |                    +------trigger---------+--------------------------+
       +---------------------------- ramp reaches 0 --------------------------+

* ``supporting``: tunnel on (ramp 1), anchor ``x*, y*`` latched at the trigger
  (eqs 7.28-7.29); the response time (section 8.1) ends when the walker is at rest.
* ``holding``: tunnel still on; the walker is at rest.  It is left when the
  walker has stayed at rest and the user's force has stayed below
  ``release_force_n`` for ``hold_time_s`` -- or, with ``manual_reset``, only by
  :meth:`FallPrevention.manual_reset`.
* ``releasing``: the slack weight ramps smoothly from 1 to 0 over
  ``release_ramp_s``; a new trigger goes back to ``supporting``.

No chatter at the threshold: the trigger is latched (leaving ``supporting``
needs rest, not ``g <= delta``), and the trigger is re-armed only when the
ramp has finished.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from walker_qp.config import TunnelConfig

Array = NDArray[np.float64]


class TunnelState(StrEnum):
    NORMAL = "normal"
    SUPPORTING = "supporting"
    HOLDING = "holding"
    RELEASING = "releasing"


@dataclass
class FallPrevention:
    """The state machine; :meth:`update` once per cycle."""

    cfg: TunnelConfig

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.state = TunnelState.NORMAL
        self.anchor_m = np.zeros(2)
        self.ramp = 0.0
        self._calm_s = 0.0
        self.trigger_count = 0
        self.event = ""

    @property
    def tunnel_on(self) -> bool:
        return self.state is not TunnelState.NORMAL

    def manual_reset(self) -> None:
        """Operator release from ``holding`` (``manual_reset = true``)."""
        if self.state is TunnelState.HOLDING:
            self.state = TunnelState.RELEASING

    def update(self, dt_s: float, fired: bool, position_m: Array, speed_mps: float, force_n: float) -> TunnelState:
        """Advance one cycle.

        Parameters
        ----------
        fired
            The trigger says unstable this cycle.
        position_m
            Estimated world position ``(x, y)`` (latched as the anchor on a trigger).
        speed_mps
            Estimated planar speed of the walker.
        force_n
            Magnitude of the user's planar force.
        """
        c = self.cfg
        self.event = ""
        s = self.state
        if fired and s in (TunnelState.NORMAL, TunnelState.RELEASING):
            self.state = TunnelState.SUPPORTING
            self.anchor_m = np.array(position_m[:2], dtype=float)
            self.ramp = 1.0
            self._calm_s = 0.0
            self.trigger_count += 1
            self.event = "trigger"
            return self.state
        at_rest = speed_mps < c.rest_speed_mps
        if s is TunnelState.SUPPORTING and at_rest:
            self.state = TunnelState.HOLDING
            self._calm_s = 0.0
            self.event = "at_rest"
        elif s is TunnelState.HOLDING:
            self._calm_s = self._calm_s + dt_s if (at_rest and force_n < c.release_force_n) else 0.0
            if not c.manual_reset and self._calm_s >= c.hold_time_s:
                self.state = TunnelState.RELEASING
                self.event = "release"
        elif s is TunnelState.RELEASING:
            self.ramp = max(0.0, self.ramp - dt_s / c.release_ramp_s) if c.release_ramp_s > 0 else 0.0
            if self.ramp <= 0.0:
                self.state = TunnelState.NORMAL
                self.event = "released"
        return self.state
