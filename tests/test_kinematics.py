"""ASOC and platform kinematics (thesis ch. 4) against rigid-body motion and the printed equations."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from walker_qp.config import GeometryConfig
from walker_qp.kinematics import (
    THESIS_WHEEL_SIGNS,
    Kinematics,
    asoc_jacobian,
    asoc_jacobian_inverse,
    platform_to_asoc_matrix,
    rotation,
    thesis_to_base,
)

angles = st.floats(-math.pi, math.pi, allow_nan=False)
speeds = st.floats(-2.0, 2.0, allow_nan=False)
geometries = st.builds(
    GeometryConfig,
    caster_offset_s_m=st.floats(0.01, 0.3),
    wheel_separation_d_m=st.floats(0.05, 0.6),
    asoc_distance_l_m=st.floats(0.05, 1.0),
    asoc_angle_theta_rad=angles,
)


@settings(max_examples=300, deadline=None)
@given(geometries, angles, angles, speeds, speeds, speeds)
def test_inverse_then_forward_is_identity(geom: GeometryConfig, a1: float, a2: float, vx: float, vy: float, w: float):
    kin = Kinematics(geom)
    u = np.array([vx, vy, w])
    wheels = kin.inverse(u, np.array([a1, a2]))
    u_back, residual = kin.forward(wheels, np.array([a1, a2]))
    np.testing.assert_allclose(u_back, u, atol=1e-9)
    np.testing.assert_allclose(residual, 0.0, atol=1e-9)


def test_jacobian_inverse_closed_form():
    for s, d in [(0.05, 0.18), (0.1, 0.2), (0.2, 0.1)]:
        np.testing.assert_allclose(asoc_jacobian_inverse(s, d) @ asoc_jacobian(s, d), np.eye(2), atol=1e-12)


def pivot_velocity(kin: Kinematics, wheels: np.ndarray, alphas: np.ndarray, i: int) -> np.ndarray:
    """Pivot velocity of ASOC i in the base frame from its wheels: R(alpha) J_w u (eq 4.3)."""
    return rotation(alphas[i]) @ kin.jw @ wheels[2 * i : 2 * i + 2]


def test_pure_rotation_moves_each_pivot_on_a_circle():
    kin = Kinematics(GeometryConfig())
    omega = 0.7
    alphas = np.array([0.3, -1.2])
    wheels = kin.inverse(np.array([0.0, 0.0, omega]), alphas)
    for i, r in enumerate(kin.positions_in_base_m):
        v = pivot_velocity(kin, wheels, alphas, i)
        np.testing.assert_allclose(v, omega * np.array([-r[1], r[0]]), atol=1e-12)  # Omega z x r
        assert abs(v @ r) < 1e-12  # tangential
        assert math.isclose(np.linalg.norm(v), abs(omega) * np.linalg.norm(r), rel_tol=1e-12)


def test_pure_translation_moves_both_pivots_alike():
    kin = Kinematics(GeometryConfig())
    v = np.array([0.4, -0.2])
    alphas = np.array([2.0, -0.4])
    wheels = kin.inverse(np.array([*v, 0.0]), alphas)
    for i in range(2):
        np.testing.assert_allclose(pivot_velocity(kin, wheels, alphas, i), v, atol=1e-12)


def test_d_equals_2s_reproduces_eq_4_5_in_thesis_axes():
    """With D = 2S, J_w^{-1} R(alpha)^T is eq 4.5's block once mapped to the thesis's left-handed axes."""
    s = 0.07
    inv = asoc_jacobian_inverse(s, 2 * s)
    for a_thesis in np.linspace(-3, 3, 13):
        _, a_base, _ = thesis_to_base(angle_rad=a_thesis)
        block_base = inv @ rotation(a_base).T  # maps our (v_X, v_Y)
        flip_y = np.diag([1.0, -1.0])  # our (X, Y) from the thesis's
        block_thesis = np.diag(THESIS_WHEEL_SIGNS[:2]) @ block_base @ flip_y
        c, sn = math.cos(a_thesis), math.sin(a_thesis)
        eq_4_5 = np.array([[c + sn, sn - c], [c - sn, sn + c]])
        np.testing.assert_allclose(block_thesis, eq_4_5, atol=1e-12)


def test_platform_matrix_is_eq_4_6_with_row_3_corrected():
    geom = GeometryConfig(asoc_distance_l_m=0.4, asoc_angle_theta_rad=0.6)
    kin = Kinematics(geom)
    lp, th = 0.4, 0.6
    # eq 4.6 in the thesis axes, row 3's sign corrected (DESIGN.md known slips)
    eq_4_6 = np.array(
        [[1, 0, lp * math.sin(th)], [0, 1, -lp * math.cos(th)], [1, 0, -lp * math.sin(th)], [0, 1, lp * math.cos(th)]]
    )
    to_thesis_rows = np.diag([1.0, -1.0, 1.0, -1.0])  # y flips
    from_thesis_cols = np.diag([1.0, -1.0, -1.0])  # y and yaw flip
    np.testing.assert_allclose(to_thesis_rows @ kin.platform @ from_thesis_cols, eq_4_6, atol=1e-12)
    # the printed '+' in row 3 would contradict v_i = v_p + Omega x r_i with r_2 = -r_1
    printed = eq_4_6.copy()
    printed[2, 2] = lp * math.sin(th)
    assert not np.allclose(to_thesis_rows @ kin.platform @ from_thesis_cols, printed)


def test_thesis_axis_map_is_an_involution():
    v, a, w = thesis_to_base(np.array([0.3, -0.2]), 0.5, 1.5)
    v2, a2, w2 = thesis_to_base(v, a, w)
    np.testing.assert_allclose(v2, [0.3, -0.2])
    assert (a2, w2) == (0.5, 1.5)


def test_platform_matrix_from_positions_is_rigid_body():
    pos = np.array([[0.1, 0.3], [-0.2, -0.1]])
    m = platform_to_asoc_matrix(pos)
    u = np.array([0.2, -0.1, 0.5])
    for i, r in enumerate(pos):
        expected = u[:2] + u[2] * np.array([-r[1], r[0]])
        np.testing.assert_allclose(m[2 * i : 2 * i + 2] @ u, expected)


def test_forward_residual_flags_inconsistent_wheels():
    kin = Kinematics(GeometryConfig())
    alphas = np.array([-1.0, -2.0])
    t = kin.wheel_matrix(alphas)
    wheels = t @ np.array([0.3, 0.1, 0.2])
    n = np.linalg.svd(t)[0][:, 3]  # the one wheel-speed pattern no rigid motion produces
    _, residual = kin.forward(wheels + 0.05 * n, alphas)
    np.testing.assert_allclose(residual, 0.05 * n, atol=1e-12)
    _, residual = kin.forward(wheels + t @ np.array([0.1, 0.0, 0.0]), alphas)  # consistent: no residual
    np.testing.assert_allclose(residual, 0.0, atol=1e-12)


def test_caster_propagation_matches_asoc_heading_rate():
    """Integrated caster angles follow the ASOCs' own rotation: alpha = ASOC heading - platform heading."""
    kin = Kinematics(GeometryConfig())
    alphas = np.array([-math.pi / 2, -math.pi / 2])
    dt = 1e-4
    u = np.array([0.2, 0.15, 0.3])
    psi = 0.0
    asoc_heading = alphas.copy()
    for _ in range(5000):
        w = kin.inverse(u, alphas)
        asoc_heading += dt * np.array([(w[0] - w[1]), (w[2] - w[3])]) / kin.geometry.wheel_separation_d_m
        alphas = kin.propagate_casters(alphas, w * dt, u[2] * dt)
        psi += u[2] * dt
    np.testing.assert_allclose(alphas, asoc_heading - psi, atol=1e-9)


def test_general_s_and_d_differ_from_eq_4_5_structure():
    kin = Kinematics(dataclasses.replace(GeometryConfig(), caster_offset_s_m=0.05, wheel_separation_d_m=0.18))
    t = kin.wheel_matrix(np.array([0.0, 0.0]))
    assert t.shape == (4, 3)
    assert not np.allclose(np.abs(t[0, :2]), [1.0, 1.0])


@pytest.mark.parametrize("alpha", [-math.pi / 2, 0.0, 1.0])
def test_wheel_matrix_matches_block_formula(alpha: float):
    kin = Kinematics(GeometryConfig())
    alphas = np.array([alpha, alpha + 0.3])
    blocks = np.zeros((4, 4))
    for i, a in enumerate(alphas):
        blocks[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = kin.jw_inv @ rotation(a).T
    np.testing.assert_allclose(kin.wheel_matrix(alphas), blocks @ kin.platform, atol=1e-12)


def test_baseline_rotation_is_the_rigid_yaw_and_ignores_the_along_baseline_inconsistency():
    """Issue 11: the odometry's yaw change from the baseline's turn equals the platform's yaw for
    any consistent wheel increments ``T(alpha) u`` (eqs 4.1-4.6), and a pivot displacement along the
    baseline (the rigid-body inconsistency) leaves it unchanged, where the least-squares twist turns
    part of it into yaw when the casters point differently."""
    from walker_qp.kinematics import baseline_rotation

    kin = Kinematics(GeometryConfig())
    rng = np.random.default_rng(11)
    for _ in range(200):
        al = rng.uniform(-math.pi, math.pi, 2)
        u = rng.uniform(-0.05, 0.05, 3)
        d = kin.wheel_matrix(al) @ u
        assert baseline_rotation(*al, *d, kin.jw_rows, kin.baseline_m) == pytest.approx(u[2], abs=1e-12)
        assert kin.yaw_change(al, d) == pytest.approx(u[2], abs=1e-12)
    # ASOC 2's pivot pushed 1 cm along the baseline (left-right: y), the casters 45 degrees apart
    al = np.array([-math.pi / 2, -math.pi / 4])
    push = np.linalg.solve(kin.jw, rotation(al[1]).T @ np.array([0.0, 0.01]))  # its two wheel increments
    d = np.concatenate([np.zeros(2), push])
    assert baseline_rotation(*al, *d, kin.jw_rows, kin.baseline_m) == pytest.approx(0.0, abs=1e-15)
    assert abs(kin.forward(d, al)[0][2]) > 5e-3  # least squares: 6e-3 rad of yaw from it


@settings(max_examples=200, deadline=None)
@given(geometries)
def test_rigid_wheel_rows_are_the_general_products_bit_for_bit(geom: GeometryConfig) -> None:
    """:func:`wheel_rows_rigid` (the caster frame's ``T``, issue #13) drops the products with the ones
    and zeros of ``P``: the same bits as :func:`wheel_rows_cs` at any finite caster angle -- signed
    zeros of the sine, angles at the float grid's points nearest to +-pi/2 (the smallest cosines),
    huge and tiny angles -- and NaN where it is NaN."""
    from walker_qp.kinematics import rigid_form, wheel_rows_cs, wheel_rows_rigid

    kin = Kinematics(geom)
    jw, pl = kin.jw_inv_rows, kin.platform_rows
    assert rigid_form(jw, pl) and kin.frame()._rows_of is wheel_rows_rigid
    rng = np.random.default_rng(int(geom.caster_offset_s_m * 1e6))
    half = math.pi / 2
    special = [0.0, -0.0, half, -half, math.nextafter(half, 0.0), math.nextafter(half, 4.0), 5e-324, 1e-300,
               math.pi, 3 * half, 1e10, -1e22, 1e300]
    angles_ = special + rng.uniform(-50.0, 50.0, 60).tolist()
    for a1, a2 in zip(angles_, angles_[3:] + angles_[:3], strict=True):
        cs = (math.cos(a1), math.sin(a1), math.cos(a2), math.sin(a2))
        got, want = wheel_rows_rigid(*cs, jw, pl), wheel_rows_cs(*cs, jw, pl)
        assert np.array(got).tobytes() == np.array(want).tobytes(), (a1, a2)
    nan = (math.nan, math.nan, 1.0, 0.0)
    assert np.array_equal(np.isnan(wheel_rows_rigid(*nan, jw, pl)), np.isnan(wheel_rows_cs(*nan, jw, pl)))
    # a matrix not of P's form keeps the general products
    assert not rigid_form(jw, (2.0, *pl[1:])) and not rigid_form((0.0, *jw[1:]), pl)
