"""State estimation: odometry from the wheel encoders and the triple-integrator
Kalman filter per axis (thesis ch. 6, eqs 6.1-6.9), with filterpy.
"""

from __future__ import annotations

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray

from walker_qp.config import EstimatorConfig
from walker_qp.kinematics import Kinematics

Array = NDArray[np.float64]


def triple_integrator(dt_s: float) -> tuple[Array, Array]:
    """Prediction and jerk-input matrices ``F``, ``G`` of eq 6.3.

    ``G = [0, dt^2/2, dt]`` as printed in eq 6.3 (the jerk input is zero in use,
    so the missing ``dt^3/6`` in the position row never matters).
    """
    f = np.array([[1.0, dt_s, 0.5 * dt_s**2], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]])
    g = np.array([[0.0], [0.5 * dt_s**2], [dt_s]])
    return f, g


def thesis_noise(cfg: EstimatorConfig) -> tuple[Array, float]:
    """``Q_d = q I`` (eq 6.6) and ``R_d`` (eq 6.7) of the thesis's walker filter."""
    return cfg.process_noise_q * np.eye(3), cfg.measurement_noise_r


def torso_noise(cfg: EstimatorConfig, dt_s: float) -> tuple[Array, float]:
    """White-jerk process noise (the jerk input of eq 6.2-6.3) and the reading's variance.

    The thesis's ``Q_d = 0.1 I`` puts most of the uncertainty on the position
    itself, so velocity and acceleration lag by seconds; the SGC needs the
    torso's acceleration within a fraction of a step, so the torso filter uses
    the jerk-driven model (``filterpy.common.Q_discrete_white_noise``).
    """
    q = Q_discrete_white_noise(dim=3, dt=dt_s, var=cfg.torso_jerk_std**2)
    return q, cfg.torso_measurement_std_m**2


def make_axis_filter(cfg: EstimatorConfig, dt_s: float, position0: float = 0.0,
                     noise: tuple[Array, float] | None = None, h: Array | None = None) -> KalmanFilter:
    """One axis's Kalman filter: state ``[p, v, a]``, ``F`` of eq 6.3, ``H = [1 0 0]``
    (eq 6.7) unless ``h`` says otherwise; noise ``(Q_d, R_d)`` defaults to the
    thesis's (eqs 6.6-6.7).
    """
    q, r = thesis_noise(cfg) if noise is None else noise
    kf = KalmanFilter(dim_x=3, dim_z=1)
    kf.F, _ = triple_integrator(dt_s)
    kf.H = np.array([[1.0, 0.0, 0.0]]) if h is None else np.asarray(h, dtype=float).reshape(1, 3)
    kf.Q = q
    kf.R = np.array([[r]])
    kf.x = np.array([[position0], [0.0], [0.0]])
    kf.P = np.eye(3)
    return kf


class Odometry:
    """Pose in the world from encoder wheel positions and the caster angles.

    Each cycle the wheel displacements give the platform displacement by the
    least-squares forward kinematics (:meth:`Kinematics.forward`); it is rotated
    into the world at the mid-interval heading and summed.  The caster angles are
    propagated from the same displacements (:meth:`Kinematics.propagate_casters`).
    The least-squares residual is kept as a wheel-slip signal.
    """

    def __init__(self, kin: Kinematics, alphas0_rad: Array, pose0: Array | None = None) -> None:
        self.kin = kin
        self.reset(alphas0_rad, pose0)

    def reset(self, alphas0_rad: Array, pose0: Array | None = None, wheel_positions_m: Array | None = None) -> None:
        """Restart from known caster angles and pose ``(x [m], y [m], psi [rad])``."""
        self.alphas_rad = np.array(alphas0_rad, dtype=float)
        self.pose = np.zeros(3) if pose0 is None else np.array(pose0, dtype=float)
        self.last_wheel_positions_m = None if wheel_positions_m is None else np.array(wheel_positions_m, dtype=float)
        self.residual_m = np.zeros(4)

    def update(self, wheel_positions_m: Array) -> Array:
        """Integrate one encoder reading; returns the pose ``(x, y, psi)``."""
        w = np.asarray(wheel_positions_m, dtype=float)
        if self.last_wheel_positions_m is None:
            self.last_wheel_positions_m = w.copy()
            return self.pose
        dw = w - self.last_wheel_positions_m
        self.last_wheel_positions_m = w.copy()
        d_base, self.residual_m = self.kin.forward(dw, self.alphas_rad)
        psi_mid = self.pose[2] + 0.5 * d_base[2]
        c, s = np.cos(psi_mid), np.sin(psi_mid)
        self.pose += (c * d_base[0] - s * d_base[1], s * d_base[0] + c * d_base[1], d_base[2])
        self.alphas_rad = self.kin.propagate_casters(self.alphas_rad, dw, d_base[2])
        return self.pose


class StateEstimator:
    """Kalman filters on world ``x``, ``y`` (and heading ``psi``) (eqs 6.4-6.9).

    Attributes
    ----------
    position, velocity, acceleration
        (3,) estimates ``(x, y, psi)`` in [m], [m/s], [m/s^2] (rad for psi).
    """

    def __init__(self, cfg: EstimatorConfig, dt_s: float, pose0: Array | None = None,
                 noise: tuple[Array, float] | None = None, axes: int = 3,
                 h_rows: list[Array] | None = None) -> None:
        self.cfg, self.dt_s, self.noise, self.axes = cfg, dt_s, noise, axes
        self.h_rows = h_rows
        self.reset(pose0)

    def reset(self, pose0: Array | None = None) -> None:
        """Restart the filters at ``pose0`` with zero velocity and acceleration."""
        p0 = np.zeros(self.axes) if pose0 is None else np.asarray(pose0, dtype=float)[: self.axes]
        hs = self.h_rows or [None] * self.axes
        self.filters = [make_axis_filter(self.cfg, self.dt_s, float(p), self.noise, h) for p, h in zip(p0, hs, strict=True)]
        self.state = np.zeros((self.axes, 3))  # rows: axis; cols: p, v, a
        self.state[:, 0] = p0

    def update(self, pose: Array) -> Array:
        """Predict (eq 6.4-6.5) and correct (eq 6.7-6.9) each axis with one pose reading."""
        for i, kf in enumerate(self.filters):
            kf.predict()
            kf.update(np.array([[pose[i]]]))
            self.state[i] = kf.x[:, 0]
        return self.state

    @property
    def position(self) -> Array:
        return self.state[:, 0]

    @property
    def velocity(self) -> Array:
        return self.state[:, 1]

    @property
    def acceleration(self) -> Array:
        return self.state[:, 2]
