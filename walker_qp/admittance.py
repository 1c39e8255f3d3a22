"""Admittance law ``M0 dv/dt + b0 v = F`` per axis (thesis ch. 5, eqs 7.24-7.25), exact ZOH.

Axes: forward ``x`` and lateral ``y`` share ``M0 = J`` and ``b0 = b`` (section 5.4);
yaw uses its own inertia and damping on the moment ``M_z``.  The state is the
velocity actually commanded, so when the safety filter overrides the reference
the admittance restarts from what was sent and cannot wind up.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from walker_qp.config import AdmittanceConfig

Array = NDArray[np.float64]


def zoh_coefficients(mass: float, damping: float, dt_s: float) -> tuple[float, float]:
    """Exact zero-order-hold discretisation of ``M dv/dt + b v = F``.

    ``v[k+1] = a v[k] + g F[k]`` with ``a = exp(-b dt / M)`` and ``g = (1 - a)/b``.

    Parameters
    ----------
    mass
        Inertia ``M`` [kg] (or [kg m^2] for yaw).
    damping
        Damping ``b`` [N s/m] (or [N m s/rad]).
    dt_s
        Sample time [s].
    """
    a = float(np.exp(-damping * dt_s / mass))
    return a, (1.0 - a) / damping


class Admittance:
    """Three-axis admittance ``(x, y, yaw)`` in the base frame.

    Parameters
    ----------
    cfg
        Admittance parameters.
    dt_s
        Control period [s].
    """

    def __init__(self, cfg: AdmittanceConfig, dt_s: float) -> None:
        ax = zoh_coefficients(cfg.mass_kg, cfg.damping_ns_m, dt_s)
        yaw = zoh_coefficients(cfg.yaw_inertia_kgm2, cfg.yaw_damping_nms_rad, dt_s)
        self.a = np.array([ax[0], ax[0], yaw[0]])
        self.g = np.array([ax[1], ax[1], yaw[1]])
        self._ag = (ax[0], ax[0], yaw[0], ax[1], ax[1], yaw[1])  # the same, as floats

    def reference(self, velocity_sent: Array | Sequence[float], wrench_base: Array | Sequence[float]) -> Array:
        """Next reference twist ``(v_x, v_y, Omega)`` from the twist last sent and the wrench.

        Parameters
        ----------
        velocity_sent
            Command sent last cycle ``(m/s, m/s, rad/s)``.
        wrench_base
            ``(F_x [N], F_y [N], M_z [N m])`` measured at the handle, base frame.
        """
        v0, v1, v2 = _floats3(velocity_sent)
        f0, f1, f2 = _floats3(wrench_base)
        a0, a1, a2, g0, g1, g2 = self._ag
        # ``a * v + g * F`` per axis: the elementwise operations numpy makes, in floats (issue #13)
        return np.array((a0 * v0 + g0 * f0, a1 * v1 + g1 * f1, a2 * v2 + g2 * f2))


def _floats3(v: Array | Sequence[float]) -> tuple[float, float, float]:
    """Three floats of a 3-vector (numpy array, list or tuple)."""
    a, b, c = v.tolist() if isinstance(v, np.ndarray) else v
    return float(a), float(b), float(c)
