"""Simulated walker: four wheel drives with the velocity response of eq 5.6, the ASOC
casters, and the encoders and F/T sensor with the accuracy of section 3.3.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm

from walker_qp.config import PlantConfig, SensorConfig
from walker_qp.kinematics import Kinematics

Array = NDArray[np.float64]


def second_order_zoh(zeta: float, wn_rad_s: float, dt_s: float) -> tuple[Array, Array]:
    """Exact ZOH discretisation of ``H(s) = wn^2 / (s^2 + 2 zeta wn s + wn^2)`` (eq 5.3).

    State ``[v, dv/dt]``; returns ``(Ad, Bd)`` with ``x+ = Ad x + Bd v_ref``.
    """
    a = np.array([[0.0, 1.0], [-(wn_rad_s**2), -2.0 * zeta * wn_rad_s]])
    b = np.array([[0.0], [wn_rad_s**2]])
    m = np.zeros((3, 3))
    m[:2, :2], m[:2, 2:] = a, b
    e = expm(m * dt_s)
    return e[:2, :2], e[:2, 2]


class WalkerPlant:
    """Ground truth of the platform.

    The drives and casters together give the platform the velocity response of
    eq 5.6 on each axis (section 5.1 identifies it on the platform): the wheel
    commands are mapped to the commanded twist by the least-squares forward
    kinematics at the true caster angles, each axis of the twist follows it
    through eq 5.3, the wheels turn as the rigid-body kinematics of that twist
    require, and the casters turn as their differential drives dictate
    (:meth:`Kinematics.caster_rates`).

    Attributes
    ----------
    pose
        ``(x [m], y [m], psi [rad])`` in the world.
    twist_base
        ``(v_x, v_y, Omega)`` in the base frame.
    alphas_rad
        True caster angles.
    wheel_positions_m, wheel_speeds_mps
        True encoder positions and wheel speeds.
    """

    def __init__(self, kin: Kinematics, plant: PlantConfig, dt_s: float, alphas0_rad: Array | None = None) -> None:
        self.kin = kin
        self.dt_s = dt_s
        self.ad, self.bd = second_order_zoh(plant.zeta, plant.wn_rad_s, dt_s)
        self.reset(alphas0_rad)

    def reset(self, alphas0_rad: Array | None = None, pose0: Array | None = None) -> None:
        self.alphas_rad = np.zeros(2) if alphas0_rad is None else np.array(alphas0_rad, dtype=float)
        self.pose = np.zeros(3) if pose0 is None else np.array(pose0, dtype=float)
        self.axis_state = np.zeros((3, 2))  # per axis [v, dv/dt]
        self.wheel_positions_m = np.zeros(4)
        self.wheel_speeds_mps = np.zeros(4)
        self.command_residual_mps = np.zeros(4)

    @property
    def twist_base(self) -> Array:
        return self.axis_state[:, 0]

    @property
    def velocity_world(self) -> Array:
        """Planar velocity of the platform centre in the world [m/s]."""
        c, s = np.cos(self.pose[2]), np.sin(self.pose[2])
        vx, vy = self.twist_base[:2]
        return np.array([c * vx - s * vy, s * vx + c * vy])

    def step(self, wheel_cmd_mps: Array) -> None:
        """Advance ``dt_s`` with the wheel commands held (ZOH)."""
        twist_cmd, self.command_residual_mps = self.kin.forward(wheel_cmd_mps, self.alphas_rad)
        v0 = self.twist_base.copy()
        self.axis_state = self.axis_state @ self.ad.T + np.outer(twist_cmd, self.bd)
        twist = 0.5 * (v0 + self.twist_base)  # trapezoid over the step
        psi_mid = self.pose[2] + 0.5 * twist[2] * self.dt_s
        c, s = np.cos(psi_mid), np.sin(psi_mid)
        self.pose += self.dt_s * np.array([c * twist[0] - s * twist[1], s * twist[0] + c * twist[1], twist[2]])
        w_mid = self.kin.inverse(twist, self.alphas_rad + 0.5 * self.dt_s * self.kin.caster_rates(
            self.kin.inverse(twist, self.alphas_rad), twist[2]))
        dw = w_mid * self.dt_s
        self.alphas_rad = self.kin.propagate_casters(self.alphas_rad, dw, twist[2] * self.dt_s)
        self.wheel_positions_m += dw
        self.wheel_speeds_mps = self.kin.inverse(self.twist_base, self.alphas_rad)


class Sensors:
    """Encoder and F/T readings with noise and quantisation (section 3.3).

    The datasheet accuracies are taken as 3-sigma bounds of white Gaussian noise;
    encoder readings are then quantised to one count.  Deterministic given ``rng``.
    """

    def __init__(self, cfg: SensorConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng

    def encoders(self, true_positions_m: Array) -> Array:
        c = self.cfg
        noisy = true_positions_m + self.rng.normal(0.0, c.encoder_accuracy_m / 3.0, 4)
        return np.round(noisy / c.encoder_resolution_m) * c.encoder_resolution_m

    def wrench(self, true_wrench: Array) -> Array:
        c = self.cfg
        sig = np.array([c.ft_force_accuracy_n, c.ft_force_accuracy_n, c.ft_torque_accuracy_nm]) / 3.0
        return true_wrench + self.rng.normal(0.0, 1.0, 3) * sig
