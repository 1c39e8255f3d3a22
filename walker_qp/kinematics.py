"""ASOC and platform kinematics (thesis ch. 4), in our right-handed base frame.

Frames: base frame ``x`` forward, ``y`` left, ``z`` up (REP 103).  The thesis
uses a left-handed frame (section 4.1); :func:`thesis_to_base` is the single
place where the two meet.

Wheel order everywhere: ``[ASOC1 wheel1, ASOC1 wheel2, ASOC2 wheel1, ASOC2 wheel2]``,
the thesis's ``(v_ll, v_lr, v_rl, v_rr)``.  In ASOC ``i``'s own frame
(``X'`` along the axle, ``Y'`` the rolling direction, right-handed) wheel 1
sits at ``X' = +D/2`` and the pivot trails the axle by ``S``, which gives
eq 4.1 exactly: ``v_X' = S/D (v1 - v2)``, ``v_Y' = (v1 + v2)/2``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from walker_qp.config import GeometryConfig

Array = NDArray[np.float64]


def asoc_jacobian(caster_offset_s_m: float, wheel_separation_d_m: float) -> Array:
    """ASOC pivot velocity from its two wheel speeds, ``q_w = J_w u`` (eq 4.1).

    Parameters
    ----------
    caster_offset_s_m
        Offset ``S`` between the wheel axle and the pivot [m].
    wheel_separation_d_m
        Wheel track ``D`` [m].

    Returns
    -------
    (2, 2) array mapping ``[v1, v2]`` [m/s] to ``[v_X', v_Y']`` [m/s].
    """
    r = caster_offset_s_m / wheel_separation_d_m
    return np.array([[r, -r], [0.5, 0.5]])


def asoc_jacobian_inverse(caster_offset_s_m: float, wheel_separation_d_m: float) -> Array:
    """``J_w^{-1}`` of eq 4.4, closed form: ``[[D/2S, 1], [-D/2S, 1]]``."""
    k = wheel_separation_d_m / (2.0 * caster_offset_s_m)
    return np.array([[k, 1.0], [-k, 1.0]])


def rotation(angle_rad: float) -> Array:
    """Planar rotation ``R(alpha)`` of eq 4.2 (counter-clockwise about +z)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s], [s, c]])


def asoc_positions_in_base(geometry: GeometryConfig) -> Array:
    """Pivot positions of ASOC 1 and 2 in the base frame [m], shape (2, 2).

    Parametrised as in the thesis (eq 4.6, fig 4.4) by ``l'`` and ``theta``:
    ``r_1 = l' (-cos theta, sin theta)`` and ``r_2 = -r_1`` in our axes, which is
    ``l' (-cos theta, -sin theta)`` in the thesis's left-handed axes.
    """
    lp, th = geometry.asoc_distance_l_m, geometry.asoc_angle_theta_rad
    r1 = np.array([-lp * np.cos(th), lp * np.sin(th)])
    return np.stack([r1, -r1])


def platform_to_asoc_matrix(positions_in_base_m: Array) -> Array:
    """Rigid-body map from platform twist to the two pivot velocities (eq 4.6, corrected).

    ``v_i = v_p + Omega z x r_i``, i.e. ``v_ix = v_px - Omega r_iy`` and
    ``v_iy = v_py + Omega r_ix``.  The thesis's row 3 prints ``+ l' sin(theta)``;
    the rigid-body relation gives ``- l' sin(theta)`` (DESIGN.md, known slips).

    Returns
    -------
    (4, 3) array mapping ``[v_px, v_py, Omega]`` to ``[v_x1, v_y1, v_x2, v_y2]``.
    """
    m = np.zeros((4, 3))
    for i, (rx, ry) in enumerate(positions_in_base_m):
        m[2 * i] = [1.0, 0.0, -ry]
        m[2 * i + 1] = [0.0, 1.0, rx]
    return m


def thesis_to_base(
    vector_xy: Array | None = None, angle_rad: float | None = None, yaw_rate: float | None = None
) -> tuple[Array | None, float | None, float | None]:
    """Map quantities from the thesis's left-handed axes to our base frame (section 4.1).

    The thesis's ``x`` is forward and its ``y`` points right: ``y`` flips sign and so
    do every planar angle and yaw rate (counter-clockwise in one is clockwise in
    the other).  Its wheel 2 of each ASOC is also counted positive the other way
    (see :data:`THESIS_WHEEL_SIGNS`).  The map is its own inverse.
    """
    v = None if vector_xy is None else np.asarray(vector_xy, dtype=float) * np.array([1.0, -1.0])
    a = None if angle_rad is None else -angle_rad
    w = None if yaw_rate is None else -yaw_rate
    return v, a, w


#: Sign of each wheel's positive direction in the thesis relative to ours (eq 4.5).
THESIS_WHEEL_SIGNS = np.array([1.0, -1.0, 1.0, -1.0])


def wheel_matrix_into(out: Array, alpha1_rad: float, alpha2_rad: float, jw_inv: Array, platform: Array) -> Array:
    """Fill ``out`` (4, 3) with ``T(alpha)``: wheel speeds ``w = T u`` (eqs 4.4 and 4.6).

    ``T = blockdiag(J_w^{-1} R(alpha_1)^T, J_w^{-1} R(alpha_2)^T) P`` where ``P`` is
    :func:`platform_to_asoc_matrix`.  Written without temporaries because it runs
    every control cycle.
    """
    for i, a in enumerate((alpha1_rad, alpha2_rad)):
        c, s = np.cos(a), np.sin(a)
        # rows of J_w^{-1} R^T, R^T = [[c, s], [-s, c]]
        k00 = jw_inv[0, 0] * c - jw_inv[0, 1] * s
        k01 = jw_inv[0, 0] * s + jw_inv[0, 1] * c
        k10 = jw_inv[1, 0] * c - jw_inv[1, 1] * s
        k11 = jw_inv[1, 0] * s + jw_inv[1, 1] * c
        px, py = platform[2 * i], platform[2 * i + 1]
        out[2 * i] = k00 * px + k01 * py
        out[2 * i + 1] = k10 * px + k11 * py
    return out


@dataclass
class Kinematics:
    """Precomputed kinematics of one walker geometry.

    Attributes
    ----------
    geometry
        The geometry it was built from.
    jw, jw_inv
        ``J_w`` (eq 4.1) and its inverse (eq 4.4).
    platform
        (4, 3) rigid-body map of :func:`platform_to_asoc_matrix`.
    """

    geometry: GeometryConfig

    def __post_init__(self) -> None:
        g = self.geometry
        self.jw = asoc_jacobian(g.caster_offset_s_m, g.wheel_separation_d_m)
        self.jw_inv = asoc_jacobian_inverse(g.caster_offset_s_m, g.wheel_separation_d_m)
        self.positions_in_base_m = asoc_positions_in_base(g)
        self.platform = platform_to_asoc_matrix(self.positions_in_base_m)

    def wheel_matrix(self, alphas_rad: Array, out: Array | None = None) -> Array:
        """``T(alpha_1, alpha_2)`` of shape (4, 3): ``w = T u``."""
        out = np.empty((4, 3)) if out is None else out
        return wheel_matrix_into(out, float(alphas_rad[0]), float(alphas_rad[1]), self.jw_inv, self.platform)

    def inverse(self, velocity_base: Array, alphas_rad: Array) -> Array:
        """Four wheel speeds [m/s] from the platform twist ``(v_x, v_y, Omega)`` (eq 4.4, 4.6)."""
        return self.wheel_matrix(alphas_rad) @ np.asarray(velocity_base, dtype=float)

    def forward(self, wheel_speeds_mps: Array, alphas_rad: Array) -> tuple[Array, Array]:
        """Platform twist from four wheel speeds by least squares.

        Four wheel speeds over-determine the three platform velocities; the
        residual ``w - T u`` is zero for a rigid, non-slipping platform and is the
        wheel-slip / inconsistency signal.

        Returns
        -------
        velocity_base
            ``(v_x [m/s], v_y [m/s], Omega [rad/s])``.
        residual
            (4,) wheel-speed residual [m/s].
        """
        t = self.wheel_matrix(alphas_rad)
        w = np.asarray(wheel_speeds_mps, dtype=float)
        u = np.linalg.solve(t.T @ t, t.T @ w)
        return u, w - t @ u

    def caster_rates(self, wheel_speeds_mps: Array, yaw_rate_rad_s: float) -> Array:
        """Caster angle rates relative to the platform [rad/s].

        Each ASOC turns at ``(v1 - v2)/D`` in the world (its differential drive);
        relative to the platform that is ``alpha_dot_i = (v_i1 - v_i2)/D - Omega``.
        """
        w = np.asarray(wheel_speeds_mps, dtype=float)
        d = self.geometry.wheel_separation_d_m
        return np.array([(w[0] - w[1]) / d, (w[2] - w[3]) / d]) - yaw_rate_rad_s

    def propagate_casters(self, alphas_rad: Array, wheel_displacements_m: Array, yaw_change_rad: float) -> Array:
        """New caster angles after wheel displacements and a platform yaw change.

        The integral of :meth:`caster_rates` over one interval; exact for any
        interval because the rate is linear in the wheel speeds.
        """
        return np.asarray(alphas_rad, dtype=float) + self.caster_rates(wheel_displacements_m, yaw_change_rad)
