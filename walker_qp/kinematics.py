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

import math
import struct
from collections.abc import Callable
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


def wheel_rows(
    alpha1_rad: float, alpha2_rad: float, jw_inv: tuple[float, ...], platform: tuple[float, ...]
) -> tuple[float, ...]:
    """The 12 entries of ``T(alpha)`` (row-major, 4 x 3) as floats (eqs 4.4 and 4.6).

    ``T = blockdiag(J_w^{-1} R(alpha_1)^T, J_w^{-1} R(alpha_2)^T) P`` where ``P`` is
    :func:`platform_to_asoc_matrix`; ``jw_inv`` and ``platform`` are those matrices
    flattened row-major.  Scalar arithmetic: a 4 x 3 product is cheaper in floats
    than in numpy calls, and it allocates no arrays.
    """
    return wheel_rows_cs(
        math.cos(alpha1_rad), math.sin(alpha1_rad), math.cos(alpha2_rad), math.sin(alpha2_rad), jw_inv, platform
    )


def wheel_rows_cs(
    c: float, s: float, c2: float, s2: float, jw_inv: tuple[float, ...], platform: tuple[float, ...]
) -> tuple[float, ...]:
    """:func:`wheel_rows` from ``cos``, ``sin`` of ``alpha_1`` and of ``alpha_2`` (computed once by the caller)."""
    j00, j01, j10, j11 = jw_inv
    p = platform
    # rows of J_w^{-1} R^T, R^T = [[c, s], [-s, c]], times the pivot's two rows of P
    k00, k01, k10, k11 = j00 * c - j01 * s, j00 * s + j01 * c, j10 * c - j11 * s, j10 * s + j11 * c
    m00, m01, m10, m11 = j00 * c2 - j01 * s2, j00 * s2 + j01 * c2, j10 * c2 - j11 * s2, j10 * s2 + j11 * c2
    return (
        k00 * p[0] + k01 * p[3],
        k00 * p[1] + k01 * p[4],
        k00 * p[2] + k01 * p[5],
        k10 * p[0] + k11 * p[3],
        k10 * p[1] + k11 * p[4],
        k10 * p[2] + k11 * p[5],
        m00 * p[6] + m01 * p[9],
        m00 * p[7] + m01 * p[10],
        m00 * p[8] + m01 * p[11],
        m10 * p[6] + m11 * p[9],
        m10 * p[7] + m11 * p[10],
        m10 * p[8] + m11 * p[11],
    )


def wheel_rows_rigid(
    c: float, s: float, c2: float, s2: float, jw_inv: tuple[float, ...], platform: tuple[float, ...]
) -> tuple[float, ...]:
    """:func:`wheel_rows_cs` for a ``platform`` of :func:`platform_to_asoc_matrix`'s form, the same bits.

    Each pivot's two rows of ``P`` are ``[1, 0, -r_y]`` and ``[0, 1, r_x]``, so the first two entries
    of each row of ``T`` are ``k * 1 + k' * 0`` and ``k * 0 + k' * 1``: ``k`` and ``k'`` themselves,
    exactly, unless one is ``-0.0`` or not finite.  For the finite, nonzero ``J_w^{-1}`` entries
    :func:`rigid_form` checks, ``k = j c - j' s`` is neither for any finite caster angle (``cos`` of
    a double is never 0, and a nonzero product of these magnitudes is no zero either), and a NaN angle
    gives NaN both ways.  Only the third entries are products (issue #13: 16 operations of 36).
    """
    j00, j01, j10, j11 = jw_inv
    k00, k01, k10, k11 = j00 * c - j01 * s, j00 * s + j01 * c, j10 * c - j11 * s, j10 * s + j11 * c
    m00, m01, m10, m11 = j00 * c2 - j01 * s2, j00 * s2 + j01 * c2, j10 * c2 - j11 * s2, j10 * s2 + j11 * c2
    a1, b1, a2, b2 = platform[2], platform[5], platform[8], platform[11]
    return (
        k00,
        k01,
        k00 * a1 + k01 * b1,
        k10,
        k11,
        k10 * a1 + k11 * b1,
        m00,
        m01,
        m00 * a2 + m01 * b2,
        m10,
        m11,
        m10 * a2 + m11 * b2,
    )


def rigid_form(jw_inv: tuple[float, ...], platform: tuple[float, ...]) -> bool:
    """Whether :func:`wheel_rows_rigid` is :func:`wheel_rows_cs` for these matrices: ``platform`` of
    :func:`platform_to_asoc_matrix`'s form (its ones and zeros), finite, and ``J_w^{-1}``'s entries
    finite and of magnitude at least 1e-150 (no product with a cosine underflows to zero)."""
    ones_zeros = tuple(platform[i] for i in (0, 1, 3, 4, 6, 7, 9, 10))
    return (
        ones_zeros == (1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0)
        and all(math.isfinite(v) for v in platform)
        and all(math.isfinite(j) and abs(j) >= 1e-150 for j in jw_inv)
    )


def wheel_rows_builder(jw_inv: tuple[float, ...], platform: tuple[float, ...]) -> Callable[..., tuple[float, ...]]:
    """The builder of ``T``'s rows from the casters' cos and sin for these matrices: :func:`wheel_rows_rigid`
    where :func:`rigid_form` holds, else :func:`wheel_rows_cs` (the same bits either way)."""
    return wheel_rows_rigid if rigid_form(jw_inv, platform) else wheel_rows_cs


def left_inverse_rows(t: tuple[float, ...]) -> tuple[float, ...]:
    """The 12 entries of ``(T' T)^{-1} T'`` (row-major, 3 x 4): the least-squares forward map.

    ``T' T`` is symmetric positive definite for any caster angles of a valid
    geometry (two ASOCs at distinct pivots determine the platform twist); its
    inverse by the adjugate, in floats.
    """
    t00, t01, t02, t10, t11, t12, t20, t21, t22, t30, t31, t32 = t
    # normal matrix N = T' T (symmetric)
    n00 = t00 * t00 + t10 * t10 + t20 * t20 + t30 * t30
    n01 = t00 * t01 + t10 * t11 + t20 * t21 + t30 * t31
    n02 = t00 * t02 + t10 * t12 + t20 * t22 + t30 * t32
    n11 = t01 * t01 + t11 * t11 + t21 * t21 + t31 * t31
    n12 = t01 * t02 + t11 * t12 + t21 * t22 + t31 * t32
    n22 = t02 * t02 + t12 * t12 + t22 * t22 + t32 * t32
    c00 = n11 * n22 - n12 * n12
    c01 = n02 * n12 - n01 * n22
    c02 = n01 * n12 - n02 * n11
    c11 = n00 * n22 - n02 * n02
    c12 = n01 * n02 - n00 * n12
    c22 = n00 * n11 - n01 * n01
    inv_det = 1.0 / (n00 * c00 + n01 * c01 + n02 * c02)
    i00, i01, i02 = c00 * inv_det, c01 * inv_det, c02 * inv_det
    i11, i12, i22 = c11 * inv_det, c12 * inv_det, c22 * inv_det
    return (
        i00 * t00 + i01 * t01 + i02 * t02,
        i00 * t10 + i01 * t11 + i02 * t12,
        i00 * t20 + i01 * t21 + i02 * t22,
        i00 * t30 + i01 * t31 + i02 * t32,
        i01 * t00 + i11 * t01 + i12 * t02,
        i01 * t10 + i11 * t11 + i12 * t12,
        i01 * t20 + i11 * t21 + i12 * t22,
        i01 * t30 + i11 * t31 + i12 * t32,
        i02 * t00 + i12 * t01 + i22 * t02,
        i02 * t10 + i12 * t11 + i22 * t12,
        i02 * t20 + i12 * t21 + i22 * t22,
        i02 * t30 + i12 * t31 + i22 * t32,
    )


def wheel_matrix_into(out: Array, alpha1_rad: float, alpha2_rad: float, jw_inv: Array, platform: Array) -> Array:
    """Fill ``out`` (4, 3) with ``T(alpha)``: wheel speeds ``w = T u`` (eqs 4.4 and 4.6)."""
    return _fill(
        out, wheel_rows(alpha1_rad, alpha2_rad, tuple(jw_inv.ravel().tolist()), tuple(platform.ravel().tolist()))
    )


def _fill(out: Array, rows: tuple[float, ...]) -> Array:
    """Write 12 row-major entries into a (4, 3) array in place."""
    if out.flags.c_contiguous:
        out.reshape(-1)[:] = rows  # a view: no temporary array
    else:
        out[...] = np.reshape(rows, (4, 3))
    return out


#: Write 12 floats into a C-contiguous float64 buffer as they are (a numpy slice assignment from a
#: tuple converts element by element: ~3x the time; issue #13).
PACK12: Callable[..., None] = struct.Struct("12d").pack_into  # (numpy's stubs: no ndarray buffer before 3.12)
#: The same for 3 floats.
PACK3: Callable[..., None] = struct.Struct("3d").pack_into


class CasterFrame:
    """``T(alpha)`` and its least-squares left inverse at one pair of caster angles.

    Built once per caster state (:meth:`set`), in preallocated arrays, and then
    used for the inverse kinematics, the QP's wheel rows and the next forward
    kinematics without being rebuilt.

    Attributes
    ----------
    alphas_rad
        ``(alpha_1, alpha_2)`` the frame was built at.
    t
        (4, 3) ``T(alpha)``, ``w = T u``.
    rows, pinv_rows
        The entries of ``T`` and ``(T' T)^{-1} T'`` as float tuples (row-major).
    """

    def __init__(self, kin: Kinematics) -> None:
        self.kin = kin
        self._jw_inv, self._platform = kin.jw_inv_rows, kin.platform_rows
        self._rows_of = wheel_rows_builder(self._jw_inv, self._platform)
        self.t = np.zeros((4, 3))  # C-contiguous: written by PACK12
        self.alphas_rad = (math.nan, math.nan)
        #: ``cos``, ``sin`` of ``alpha_1``, then of ``alpha_2`` (the odometry's next interval starts here)
        self.cs = (math.nan, math.nan, math.nan, math.nan)
        self.rows: tuple[float, ...] = ()
        self.pinv_rows: tuple[float, ...] = ()

    def set(self, alpha1_rad: float, alpha2_rad: float) -> CasterFrame:
        """Rebuild at these caster angles (no-op when they have not changed)."""
        alphas = (alpha1_rad, alpha2_rad)
        if alphas != self.alphas_rad:
            self.alphas_rad = alphas
            c1, s1, c2, s2 = math.cos(alpha1_rad), math.sin(alpha1_rad), math.cos(alpha2_rad), math.sin(alpha2_rad)
            self.cs = (c1, s1, c2, s2)
            rows = self.rows = self._rows_of(c1, s1, c2, s2, self._jw_inv, self._platform)  # = wheel_rows_cs
            self.pinv_rows = left_inverse_rows(rows)
            PACK12(self.t, 0, *rows)
        return self

    def inverse(self, vx: float, vy: float, wz: float) -> tuple[float, float, float, float]:
        """Wheel speeds ``T u`` [m/s] of the twist ``(v_x, v_y, Omega)`` (eqs 4.4, 4.6)."""
        r = self.rows
        return (
            r[0] * vx + r[1] * vy + r[2] * wz,
            r[3] * vx + r[4] * vy + r[5] * wz,
            r[6] * vx + r[7] * vy + r[8] * wz,
            r[9] * vx + r[10] * vy + r[11] * wz,
        )

    def forward(self, w0: float, w1: float, w2: float, w3: float) -> tuple[float, float, float]:
        """Least-squares platform twist from four wheel speeds (see :meth:`Kinematics.forward`)."""
        p = self.pinv_rows
        return (
            p[0] * w0 + p[1] * w1 + p[2] * w2 + p[3] * w3,
            p[4] * w0 + p[5] * w1 + p[6] * w2 + p[7] * w3,
            p[8] * w0 + p[9] * w1 + p[10] * w2 + p[11] * w3,
        )


def caster_rate(v1: float, v2: float, wheel_separation_d_m: float, yaw_rate_rad_s: float) -> float:
    """One caster's angle rate relative to the platform, ``(v_1 - v_2)/D - Omega`` [rad/s].

    The ASOC turns at ``(v1 - v2)/D`` in the world (its differential drive,
    eq 4.1); the platform turns at ``Omega``.  Linear in the speeds, so the same
    formula maps wheel displacements and a yaw change to the angle increment.
    """
    return (v1 - v2) / wheel_separation_d_m - yaw_rate_rad_s


def baseline_rotation(
    alpha1_rad: float,
    alpha2_rad: float,
    d0: float,
    d1: float,
    d2: float,
    d3: float,
    jw: tuple[float, ...],
    baseline_m: tuple[float, float],
) -> float:
    """Platform yaw change [rad] from the turn of the pivot-to-pivot baseline (eqs 4.1-4.3).

    Each pivot's displacement in the base frame is ``R(alpha_i) J_w [d_i1, d_i2]``
    (eq 4.3 over one interval); a rigid platform turns the baseline ``b = r_2 - r_1``
    by ``dpsi = (b x (dp_2 - dp_1)) / |b|^2``.  Only the relative displacement
    *across* the baseline is a rotation: the component *along* it is the
    rigid-body inconsistency (noise, slip, a wrong caster angle), and it is
    dropped here.  The least-squares twist (:meth:`CasterFrame.forward`) instead
    weights each pivot's axle direction ``(D/2S)^2`` times its rolling direction
    (eq 4.4), so with the two casters turned differently (a U-turn at low speed)
    part of that along-baseline inconsistency becomes yaw rate, and the heading
    error then feeds back into itself through the caster angles (issue 11).
    """
    lx1, ly1, lx2, ly2 = pivot_displacements(d0, d1, d2, d3, jw)
    return baseline_turn(
        math.cos(alpha1_rad),
        math.sin(alpha1_rad),
        math.cos(alpha2_rad),
        math.sin(alpha2_rad),
        lx1,
        ly1,
        lx2,
        ly2,
        baseline_m,
    )


def pivot_displacements(d0: float, d1: float, d2: float, d3: float, jw: tuple[float, ...]) -> tuple[float, ...]:
    """Each pivot's displacement in its ASOC frame, ``J_w [d_i1, d_i2]`` (eq 4.1 over one interval):
    ``(x'_1, y'_1, x'_2, y'_2)`` [m]."""
    j00, j01, j10, j11 = jw
    return j00 * d0 + j01 * d1, j10 * d0 + j11 * d1, j00 * d2 + j01 * d3, j10 * d2 + j11 * d3


def baseline_turn(
    c1: float,
    s1: float,
    c2: float,
    s2: float,
    lx1: float,
    ly1: float,
    lx2: float,
    ly2: float,
    baseline_m: tuple[float, float],
) -> float:
    """:func:`baseline_rotation` from ``cos``, ``sin`` of the caster angles and the
    :func:`pivot_displacements` (the odometry evaluates it at three pairs of angles a cycle)."""
    bx, by = baseline_m
    # the pivot displacements in the base frame (eq 4.2), their difference across the baseline
    ddx = (c2 * lx2 - s2 * ly2) - (c1 * lx1 - s1 * ly1)
    ddy = (s2 * lx2 + c2 * ly2) - (s1 * lx1 + c1 * ly1)
    return (bx * ddy - by * ddx) / (bx * bx + by * by)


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
        self.jw_inv_rows = tuple(float(v) for v in self.jw_inv.ravel())
        self.platform_rows = tuple(float(v) for v in self.platform.ravel())
        self.jw_rows = tuple(float(v) for v in self.jw.ravel())
        b = self.positions_in_base_m[1] - self.positions_in_base_m[0]
        self.baseline_m = (float(b[0]), float(b[1]))

    def frame(self) -> CasterFrame:
        """A preallocated :class:`CasterFrame` of this geometry (set its angles with ``set``)."""
        return CasterFrame(self)

    def wheel_matrix(self, alphas_rad: Array, out: Array | None = None) -> Array:
        """``T(alpha_1, alpha_2)`` of shape (4, 3): ``w = T u``."""
        out = np.empty((4, 3)) if out is None else out
        return _fill(out, wheel_rows(float(alphas_rad[0]), float(alphas_rad[1]), self.jw_inv_rows, self.platform_rows))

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
        t = wheel_rows(float(alphas_rad[0]), float(alphas_rad[1]), self.jw_inv_rows, self.platform_rows)
        p = left_inverse_rows(t)
        w0, w1, w2, w3 = (float(v) for v in np.asarray(wheel_speeds_mps, dtype=float))
        u = (
            p[0] * w0 + p[1] * w1 + p[2] * w2 + p[3] * w3,
            p[4] * w0 + p[5] * w1 + p[6] * w2 + p[7] * w3,
            p[8] * w0 + p[9] * w1 + p[10] * w2 + p[11] * w3,
        )
        res = [
            w - (t[3 * i] * u[0] + t[3 * i + 1] * u[1] + t[3 * i + 2] * u[2]) for i, w in enumerate((w0, w1, w2, w3))
        ]
        return np.array(u), np.array(res)

    def yaw_change(self, alphas_rad: Array, wheel_displacements_m: Array) -> float:
        """:func:`baseline_rotation` at these caster angles [rad]."""
        d0, d1, d2, d3 = np.asarray(wheel_displacements_m, dtype=float).tolist()
        return baseline_rotation(
            float(alphas_rad[0]), float(alphas_rad[1]), d0, d1, d2, d3, self.jw_rows, self.baseline_m
        )

    def caster_rates(self, wheel_speeds_mps: Array, yaw_rate_rad_s: float) -> Array:
        """Caster angle rates relative to the platform [rad/s].

        Each ASOC turns at ``(v1 - v2)/D`` in the world (its differential drive);
        relative to the platform that is ``alpha_dot_i = (v_i1 - v_i2)/D - Omega``.
        """
        w0, w1, w2, w3 = np.asarray(wheel_speeds_mps, dtype=float).tolist()
        d = self.geometry.wheel_separation_d_m
        return np.array([caster_rate(w0, w1, d, yaw_rate_rad_s), caster_rate(w2, w3, d, yaw_rate_rad_s)])

    def caster_increments(
        self, alpha1_rad: float, alpha2_rad: float, d0: float, d1: float, d2: float, d3: float, yaw_change_rad: float
    ) -> tuple[float, float]:
        """:meth:`propagate_casters` in floats: new ``(alpha_1, alpha_2)`` after wheel displacements ``d0..d3``."""
        d = self.geometry.wheel_separation_d_m
        return (
            alpha1_rad + caster_rate(d0, d1, d, yaw_change_rad),
            alpha2_rad + caster_rate(d2, d3, d, yaw_change_rad),
        )

    def propagate_casters(self, alphas_rad: Array, wheel_displacements_m: Array, yaw_change_rad: float) -> Array:
        """New caster angles after wheel displacements and a platform yaw change.

        The integral of :meth:`caster_rates` over one interval; exact for any
        interval because the rate is linear in the wheel speeds.
        """
        return np.asarray(alphas_rad, dtype=float) + self.caster_rates(wheel_displacements_m, yaw_change_rad)
