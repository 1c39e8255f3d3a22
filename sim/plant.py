"""Simulated walker: four wheel drives with the velocity response of eq 5.6, the ASOC
casters, and the encoders and F/T sensor with the accuracy of section 3.3.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm

from walker_qp.config import PlantConfig, SensorConfig
from walker_qp.kinematics import (
    Kinematics,
    caster_rate,
    left_inverse_rows,
    wheel_rows,
    wheel_rows_builder,
)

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


@lru_cache(maxsize=16)
def _zoh_floats(zeta: float, wn_rad_s: float, dt_s: float) -> tuple[float, ...]:
    """``(ad00, ad01, ad10, ad11, bd0, bd1)`` of :func:`second_order_zoh`, memoised."""
    ad, bd = second_order_zoh(zeta, wn_rad_s, dt_s)
    return (float(ad[0, 0]), float(ad[0, 1]), float(ad[1, 0]), float(ad[1, 1]), float(bd[0]), float(bd[1]))


class WalkerPlant:
    """Ground truth of the platform.

    The drives and casters together give the platform the velocity response of
    eq 5.6 on each axis (section 5.1 identifies it on the platform): the wheel
    commands are mapped to the commanded twist by the least-squares forward
    kinematics at the true caster angles, each axis of the twist follows it
    through eq 5.3, the wheels turn as the rigid-body kinematics of that twist
    require, and the casters turn as their differential drives dictate
    (:func:`walker_qp.kinematics.caster_rate`).

    A physics step is a few dozen float operations: ``T(alpha)`` and its left
    inverse (the rows of a :class:`~walker_qp.kinematics.CasterFrame`) are built
    once per caster state and reused by the next step's forward kinematics, the
    mid-step ``T`` once; :meth:`advance` runs a control period's steps with the
    state in local floats, and the wheel speeds and command residual are computed
    when read.  The array attributes below are read-only copies made on access.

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
        # T's rows as the controller's CasterFrame makes them (the same bits as wheel_rows_cs, fewer products)
        self._rows_of = wheel_rows_builder(kin.jw_inv_rows, kin.platform_rows)
        self.plant_cfg = plant
        self.retime(dt_s)
        self.reset(alphas0_rad)

    def retime(self, dt_s: float) -> None:
        """Change the physics step (the state is kept)."""
        self.dt_s = dt_s
        self._zoh = _zoh_floats(self.plant_cfg.zeta, self.plant_cfg.wn_rad_s, dt_s)

    @property
    def ad(self) -> Array:
        a = self._zoh
        return np.array([[a[0], a[1]], [a[2], a[3]]])

    @property
    def bd(self) -> Array:
        return np.array(self._zoh[4:])

    def _set_casters(self, a1: float, a2: float) -> None:
        """``T(alpha)`` and its left inverse at the true caster angles (a :class:`CasterFrame`'s rows)."""
        self._alphas = (a1, a2)
        self._rows = wheel_rows(a1, a2, self.kin.jw_inv_rows, self.kin.platform_rows)
        self._pinv = left_inverse_rows(self._rows)

    def reset(self, alphas0_rad: Array | None = None, pose0: Array | None = None) -> None:
        a1, a2 = (0.0, 0.0) if alphas0_rad is None else np.asarray(alphas0_rad, dtype=float).tolist()
        self._pose = [0.0, 0.0, 0.0] if pose0 is None else np.asarray(pose0, dtype=float).tolist()
        self._axis = [0.0] * 6  # per axis [v, dv/dt]: v_x, dv_x, v_y, dv_y, Omega, dOmega
        self._wheel_pos = [0.0] * 4
        self._last: tuple[float, ...] = ()  # (T rows, u, command) of the last step: residual on demand
        self._set_casters(a1, a2)

    # -- read-only views of the state -----------------------------------------------------
    @property
    def pose(self) -> Array:
        return np.array(self._pose)

    @property
    def pose_floats(self) -> list[float]:
        """:attr:`pose` without a copy (do not modify)."""
        return self._pose

    @property
    def yaw_rate(self) -> float:
        """``Omega`` [rad/s] of the base."""
        return self._axis[4]

    @property
    def axis_state(self) -> Array:
        return np.array(self._axis).reshape(3, 2)

    @property
    def twist_base(self) -> Array:
        a = self._axis
        return np.array([a[0], a[2], a[4]])

    @property
    def alphas_rad(self) -> Array:
        return np.array(self._alphas)

    @property
    def alphas_floats(self) -> tuple[float, float]:
        """:attr:`alphas_rad` as floats."""
        return self._alphas

    @property
    def wheel_positions_m(self) -> Array:
        return np.array(self._wheel_pos)

    @property
    def wheel_positions_floats(self) -> list[float]:
        """:attr:`wheel_positions_m` without a copy (do not modify)."""
        return self._wheel_pos

    def wheel_speeds_floats(self) -> tuple[float, float, float, float]:
        """True wheel speeds ``T(alpha) (v_x, v_y, Omega)`` [m/s] (the rigid-body kinematics of the twist now)."""
        if not self._last:  # at rest since the reset
            return (0.0, 0.0, 0.0, 0.0)
        r = self._rows
        a = self._axis
        vx, vy, wz = a[0], a[2], a[4]
        return (
            r[0] * vx + r[1] * vy + r[2] * wz,
            r[3] * vx + r[4] * vy + r[5] * wz,
            r[6] * vx + r[7] * vy + r[8] * wz,
            r[9] * vx + r[10] * vy + r[11] * wz,
        )

    @property
    def wheel_speeds_mps(self) -> Array:
        return np.array(self.wheel_speeds_floats())

    @property
    def command_residual_mps(self) -> Array:
        """Last step's wheel commands minus ``T`` times their least-squares twist [m/s]."""
        if not self._last:
            return np.zeros(4)
        r0, r1, r2, r3, r4, r5, r6, r7, r8, r9, r10, r11, u0, u1, u2, c0, c1, c2, c3 = self._last
        return np.array(
            [
                c0 - (r0 * u0 + r1 * u1 + r2 * u2),
                c1 - (r3 * u0 + r4 * u1 + r5 * u2),
                c2 - (r6 * u0 + r7 * u1 + r8 * u2),
                c3 - (r9 * u0 + r10 * u1 + r11 * u2),
            ]
        )

    @property
    def velocity_world(self) -> Array:
        """Planar velocity of the platform centre in the world [m/s]."""
        return np.array(self.velocity_world_floats())

    def velocity_world_floats(self) -> tuple[float, float]:
        psi = self._pose[2]
        c, s = math.cos(psi), math.sin(psi)
        vx, vy = self._axis[0], self._axis[2]
        return (c * vx - s * vy, s * vx + c * vy)

    def step(self, wheel_cmd_mps: Array) -> None:
        """Advance ``dt_s`` with the wheel commands held (ZOH)."""
        c0, c1, c2, c3 = np.asarray(wheel_cmd_mps, dtype=float).tolist()
        self.advance(c0, c1, c2, c3, 1)

    def step4(self, c0: float, c1: float, c2: float, c3: float) -> None:
        """:meth:`step` with the four wheel commands as floats."""
        self.advance(c0, c1, c2, c3, 1)

    def advance(
        self, c0: float, c1: float, c2: float, c3: float, n: int, trajectory: list[tuple[float, ...]] | None = None
    ) -> None:
        """``n`` steps of ``dt_s`` with the four wheel commands held (ZOH).

        ``trajectory``, when given, receives after each step ``(x, y, psi, v_x, v_y, Omega)``:
        the pose, the world velocity (:meth:`velocity_world_floats`) and the yaw rate, what the
        patient model is driven with.  The state lives in local floats for the ``n`` steps;
        every step is the same operations in the same order as a single step.
        """
        dt = self.dt_s
        h = 0.5 * dt
        a00, a01, a10, a11, b0, b1 = self._zoh
        vx, dvx, vy, dvy, wz, dwz = self._axis
        x, y, psi = self._pose
        p0, p1, p2, p3 = self._wheel_pos
        a1, a2 = self._alphas
        r = self._rows
        q = self._pinv
        kin = self.kin
        d = kin.geometry.wheel_separation_d_m
        jw, pl = kin.jw_inv_rows, kin.platform_rows
        cos, sin = math.cos, math.sin
        rows_of = self._rows_of  # = wheel_rows_cs
        add = trajectory.append if trajectory is not None else None
        u0 = u1 = u2 = 0.0
        r_start = r
        for _ in range(n):
            r_start = r
            # the least-squares twist of the commands, T(alpha)+ c, at the true caster angles now
            u0 = q[0] * c0 + q[1] * c1 + q[2] * c2 + q[3] * c3
            u1 = q[4] * c0 + q[5] * c1 + q[6] * c2 + q[7] * c3
            u2 = q[8] * c0 + q[9] * c1 + q[10] * c2 + q[11] * c3
            # each axis through eq 5.3 (exact ZOH): [v, dv]+ = Ad [v, dv] + Bd u
            nvx, nvy, nwz = (
                vx * a00 + dvx * a01 + u0 * b0,
                vy * a00 + dvy * a01 + u1 * b0,
                wz * a00 + dwz * a01 + u2 * b0,
            )
            dvx = vx * a10 + dvx * a11 + u0 * b1
            dvy = vy * a10 + dvy * a11 + u1 * b1
            dwz = wz * a10 + dwz * a11 + u2 * b1
            tx, ty, tz = 0.5 * (vx + nvx), 0.5 * (vy + nvy), 0.5 * (wz + nwz)  # trapezoid over the step
            vx, vy, wz = nvx, nvy, nwz
            psi_mid = psi + 0.5 * tz * dt
            c, s = cos(psi_mid), sin(psi_mid)
            x, y, psi = x + dt * (c * tx - s * ty), y + dt * (s * tx + c * ty), psi + dt * tz
            # wheels at the mid-step caster angles (T of the twist now), casters by their differential drives
            e0 = r[0] * tx + r[1] * ty + r[2] * tz
            e1 = r[3] * tx + r[4] * ty + r[5] * tz
            e2 = r[6] * tx + r[7] * ty + r[8] * tz
            e3 = r[9] * tx + r[10] * ty + r[11] * tz
            m1, m2 = a1 + h * caster_rate(e0, e1, d, tz), a2 + h * caster_rate(e2, e3, d, tz)
            m = rows_of(cos(m1), sin(m1), cos(m2), sin(m2), jw, pl)  # = wheel_rows(m1, m2, jw, pl)
            dw0 = (m[0] * tx + m[1] * ty + m[2] * tz) * dt
            dw1 = (m[3] * tx + m[4] * ty + m[5] * tz) * dt
            dw2 = (m[6] * tx + m[7] * ty + m[8] * tz) * dt
            dw3 = (m[9] * tx + m[10] * ty + m[11] * tz) * dt
            dpsi = tz * dt
            n1, n2 = a1 + caster_rate(dw0, dw1, d, dpsi), a2 + caster_rate(dw2, dw3, d, dpsi)
            if n1 != a1 or n2 != a2:  # T(alpha) and its left inverse once per caster state
                a1, a2 = n1, n2
                r = rows_of(cos(a1), sin(a1), cos(a2), sin(a2), jw, pl)
                q = left_inverse_rows(r)
            p0, p1, p2, p3 = p0 + dw0, p1 + dw1, p2 + dw2, p3 + dw3
            if add is not None:
                cp, sp = cos(psi), sin(psi)
                add((x, y, psi, cp * vx - sp * vy, sp * vx + cp * vy, wz))
        self._axis = [vx, dvx, vy, dvy, wz, dwz]
        self._pose = [x, y, psi]
        self._wheel_pos = [p0, p1, p2, p3]
        self._alphas, self._rows, self._pinv = (a1, a2), r, q
        if n > 0:
            self._last = (*r_start, u0, u1, u2, c0, c1, c2, c3)


class Sensors:
    """Encoder and F/T readings with noise and quantisation (section 3.3).

    The datasheet accuracies are taken as 3-sigma bounds of white Gaussian noise;
    encoder readings are then quantised to one count.  Deterministic given ``rng``:
    one reading draws four encoder then three F/T standard normals.
    """

    def __init__(self, cfg: SensorConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng
        self._enc_sigma = cfg.encoder_accuracy_m / 3.0
        self._res = cfg.encoder_resolution_m
        self._ft_sigma = np.array([cfg.ft_force_accuracy_n, cfg.ft_force_accuracy_n, cfg.ft_torque_accuracy_nm]) / 3.0
        self._ft_sigma_floats: list[float] = self._ft_sigma.tolist()

    def _quantised(self, true_positions_m: Sequence[float], z: Sequence[float]) -> list[float]:
        """Encoder readings from the true positions and four standard normals ``z``.

        ``Generator.normal(0, sigma)`` is ``0.0 + sigma * z``; the rounding is numpy's (half to
        even, the sign of a zero kept), in floats; a non-finite reading takes numpy's path.
        """
        sigma, res = self._enc_sigma, self._res
        counts = [(p + (0.0 + sigma * v)) / res for p, v in zip(true_positions_m, z, strict=True)]
        try:
            return [(r if (r := round(c)) else 0.0 * c) * res for c in counts]
        except (ValueError, OverflowError):  # NaN or infinite: round() raises, numpy does not
            return (np.round(np.array(counts)) * res).tolist()

    def _noisy_wrench(self, true_wrench: Sequence[float], z: Sequence[float]) -> list[float]:
        """F/T reading from the true wrench and three standard normals ``z``."""
        return [w + (0.0 + v) * s for w, v, s in zip(true_wrench, z, self._ft_sigma_floats, strict=True)]

    def encoders(self, true_positions_m: Array) -> Array:
        z = self.rng.standard_normal(4).tolist()
        return np.array(self._quantised(np.asarray(true_positions_m, dtype=float).tolist(), z))

    def wrench(self, true_wrench: Array) -> Array:
        z = self.rng.standard_normal(3).tolist()
        return np.array(self._noisy_wrench(np.asarray(true_wrench, dtype=float).tolist(), z))

    def read(self, true_positions_m: Sequence[float], true_wrench: Sequence[float]) -> tuple[Array, Array]:
        """:meth:`encoders` then :meth:`wrench` (the same draws, one call to the generator)."""
        z = self.rng.standard_normal(7).tolist()
        return np.array(self._quantised(true_positions_m, z[:4])), np.array(self._noisy_wrench(true_wrench, z[4:]))
