"""What crosses the controller's boundary: measurements in, commands out, and the
abstract walker backend (in-memory simulation, simulated CAN, real CAN).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass
class Measurement:
    """One cycle's sensor readings, base frame.

    Attributes
    ----------
    t_s
        Time of the reading [s].
    wheel_positions_m
        Four encoder positions [m] (wheel order of :mod:`walker_qp.kinematics`).
    wrench_base
        Handle wrench ``(F_x [N], F_y [N], M_z [N m])`` after the F/T offset.
    age_s
        Age of the oldest reading in this measurement [s] (0 in memory).
    faults
        Fault names raised by the backend (stale drive, bus-off, bad checksum...).
    """

    t_s: float
    wheel_positions_m: Array
    wrench_base: Array
    age_s: float = 0.0
    faults: tuple[str, ...] = ()


@dataclass
class Command:
    """What leaves the controller each cycle.

    Attributes
    ----------
    t_s
        Time of the measurement this command answers [s].
    wheel_velocities_mps
        Four wheel-speed commands [m/s]; ``|w_i| <= wheel_speed_max_mps`` always.
    velocity_base
        The filtered twist ``(v_x [m/s], v_y [m/s], Omega [rad/s])``.
    state
        Fall-prevention state name.
    triggered
        The trigger fired this cycle.
    fault_bits
        Bit set of :data:`walker_qp.controller.FAULT_BITS`.
    stop
        True when the controller is bringing the walker to rest because of a fault.
    """

    t_s: float
    wheel_velocities_mps: Array
    velocity_base: Array
    state: str = "normal"
    triggered: bool = False
    fault_bits: int = 0
    stop: bool = False
    extras: dict[str, float] = field(default_factory=dict)


class WalkerBackend(ABC):
    """Where measurements come from and commands go (upkie-style backend).

    Implementations: the in-memory simulator (:mod:`sim.backend`), the simulated
    walker on a CAN bus and the real walker (:mod:`hw`).
    """

    dt_s: float

    @abstractmethod
    def reset(self) -> Measurement:
        """Start (or restart) and return the first measurement."""

    @abstractmethod
    def step(self, command: Command) -> Measurement:
        """Apply ``command`` for one control period and return the next measurement."""

    @abstractmethod
    def close(self) -> None:
        """Bring the walker to rest and release resources (idempotent)."""

    def __enter__(self) -> WalkerBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
