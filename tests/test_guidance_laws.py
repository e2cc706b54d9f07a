"""The guidance laws of paper §4 against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.guidance.laws import (
    blend_weight,
    closing_pd,
    heading_of,
    horizontal,
    los_rate,
    pid_accel,
    pn_accel,
    saturate,
    slew,
)


def v(*xs: float) -> np.ndarray:
    return np.array(xs, dtype=float)


def test_los_rate_hand_case() -> None:
    # Omega = u x u_dot / (u.u) = (10,0,0) x (0,1,0) / 100 = (0, 0, 0.1)
    np.testing.assert_allclose(los_rate(v(10, 0, 0), v(0, 1, 0)), v(0, 0, 0.1), atol=1e-15)
    np.testing.assert_allclose(los_rate(v(0, 0, 0), v(0, 1, 0)), v(0, 0, 0))


def test_pn_accel_turns_toward_the_pads_relative_motion() -> None:
    # u = (10,0,0), u_dot = (0,1,0), lambda = 3: Omega = (0,0,0.1),
    # (u/|u|) x Omega = (0,-0.1,0), a = -3 * 1 * (0,-0.1,0) = (0, 0.3, 0): accelerate east.
    np.testing.assert_allclose(pn_accel(v(10, 0, 0), v(0, 1, 0), 3.0), v(0, 0.3, 0), atol=1e-15)


def test_pn_accel_second_hand_case() -> None:
    # u = (3,4,0), u_dot = (0,-2,0), lambda = 2: u x u_dot = (0,0,-6), Omega = (0,0,-0.24);
    # u/|u| = (0.6,0.8,0); (u/|u|) x Omega = (-0.192, 0.144, 0);
    # a = -2 * 2 * (-0.192, 0.144, 0) = (0.768, -0.576, 0).
    a = pn_accel(v(3, 4, 0), v(0, -2, 0), 2.0)
    np.testing.assert_allclose(a, v(0.768, -0.576, 0), atol=1e-12)
    assert float(np.dot(a, v(3, 4, 0))) == pytest.approx(0.0, abs=1e-12)


def test_pn_accel_is_horizontal_and_ignores_vertical_parts() -> None:
    a = pn_accel(v(10, 0, -5), v(0, 1, 3), 3.0)
    np.testing.assert_allclose(a, v(0, 0.3, 0), atol=1e-15)


def test_pn_accel_is_zero_on_a_collision_course_and_normal_to_the_los() -> None:
    np.testing.assert_allclose(pn_accel(v(10, 5, 0), v(-2, -1, 0), 3.0), 0.0, atol=1e-12)
    rng = np.random.default_rng(7)
    for _ in range(200):
        u, ud = rng.normal(0, 20, 3), rng.normal(0, 10, 3)
        a = pn_accel(u, ud, 4.0)
        assert a[2] == 0.0
        assert abs(float(np.dot(a, horizontal(u)))) < 1e-9 * (1 + float(np.linalg.norm(a)))


def test_closing_pd_hand_case_along_the_los() -> None:
    # u = (6,8,0), |u| = 10, e = (0.6,0.8,0); u_dot = (-1,0,0), u_dot.e = -0.6;
    # r_sat = 1.2*6/0.5 = 14.4 > 10; scalar = 0.5*10 + 1.2*(-0.6) = 4.28 -> 4.28 e.
    a = closing_pd(v(6, 8, 0), v(-1, 0, 0), 0.5, 1.2, 6.0)
    np.testing.assert_allclose(a, v(2.568, 3.424, 0), atol=1e-12)


def test_closing_pd_saturates_the_closing_speed() -> None:
    # Far away the position term is K_p * r_sat = K_d * v_max = 7.2 m/s^2 ...
    np.testing.assert_allclose(closing_pd(v(30, 0, 0), v(0, 0, 0), 0.5, 1.2, 6.0), v(7.2, 0, 0))
    # ... so the command vanishes at a closing speed of exactly v_max.
    np.testing.assert_allclose(
        closing_pd(v(30, 0, 0), v(-6, 0, 0), 0.5, 1.2, 6.0), v(0, 0, 0), atol=1e-12
    )
    # Inside r_sat the steady closing speed is K_p/K_d |u|.
    np.testing.assert_allclose(
        closing_pd(v(6, 0, 0), v(-2.5, 0, 0), 0.5, 1.2, 6.0), v(0, 0, 0), atol=1e-12
    )


def test_closing_pd_leaves_motion_across_the_los_to_pn() -> None:
    a = closing_pd(v(10, 0, 0), v(0, 3, 0), 0.5, 1.2, 6.0)
    np.testing.assert_allclose(a, v(5.0, 0, 0), atol=1e-12)


def test_pid_accel_hand_case() -> None:
    # a = 1.8 u + 0.3 I + 2.6 u_dot, horizontal: x = 1.8 + 0.6 + 1.3, y = 3.6 + 0 - 2.6.
    a = pid_accel(v(1, 2, 3), v(0.5, -1, 7), v(2, 0, 5), 1.8, 0.3, 2.6)
    np.testing.assert_allclose(a, v(3.7, 1.0, 0.0), atol=1e-12)


def test_pid_accel_is_the_numpy_expression_bit_for_bit() -> None:
    """pid_accel works on floats: the same products and sums as the vector form."""
    rng = np.random.default_rng(4)
    for _ in range(500):
        u, i, d = rng.normal(0.0, 10.0, (3, 3))
        kp, ki, kd = rng.uniform(0.0, 3.0, 3)
        expected = horizontal(kp * u + ki * i + kd * d)
        assert np.array_equal(pid_accel(u, d, i, kp, ki, kd), expected)


def test_saturate_keeps_direction() -> None:
    np.testing.assert_allclose(saturate(v(3, 4, 0), 2.5), v(1.5, 2.0, 0))
    np.testing.assert_allclose(saturate(v(3, 4, 0), 6.0), v(3, 4, 0))


def test_blend_weight_is_a_smooth_ramp() -> None:
    assert blend_weight(0.0, 1.0) == 0.0
    assert blend_weight(0.5, 1.0) == pytest.approx(0.5)
    assert blend_weight(1.0, 1.0) == 1.0
    assert blend_weight(5.0, 1.0) == 1.0
    assert blend_weight(0.0, 0.0) == 1.0
    ws = [blend_weight(t, 1.0) for t in np.linspace(-0.5, 1.5, 201)]
    assert all(b >= a for a, b in zip(ws, ws[1:], strict=False))


def test_slew_trapezoid_respects_rate_and_acceleration() -> None:
    dt, x, xd = 0.02, 10.0, 0.0
    xs, xds = [x], [xd]
    for _ in range(1000):
        x, xd, xdd = slew(x, xd, 3.0, 1.0, 1.0, dt)
        assert abs(xdd) <= 1.0 + 1e-9
        xs.append(x)
        xds.append(xd)
    assert xs[-1] == 3.0
    assert xds[-1] == 0.0
    assert max(abs(a) for a in xds) <= 1.0 + 1e-12
    steps = np.abs(np.diff(xds))
    assert steps.max() <= 1.0 * dt + 1e-12
    # 7 m at 1 m/s plus the 1 s it takes to speed up and slow down (0.5 s each way, twice).
    t_arrive = dt * next(i for i, x_ in enumerate(xs) if x_ == 3.0)
    assert t_arrive == pytest.approx(8.0, abs=0.15)
    assert min(xs) >= 3.0 - 1e-9


def test_heading_of() -> None:
    assert heading_of(v(0, 5, 0)) == pytest.approx(math.pi / 2)
    assert heading_of(v(-1, 0, 0)) == pytest.approx(math.pi)


def test_pn_and_los_rate_are_the_numpy_expressions_bit_for_bit() -> None:
    """los_rate and pn_accel form the cross products on floats: np.cross's numbers."""
    rng = np.random.default_rng(8)
    for _ in range(500):
        u, u_dot = rng.normal(0.0, 30.0, 3), rng.normal(0.0, 10.0, 3)
        lam = float(rng.uniform(1.0, 5.0))
        uu = float(np.dot(u, u))
        assert np.array_equal(los_rate(u, u_dot), np.cross(u, u_dot) / uu)
        uh, udh = horizontal(u), horizontal(u_dot)
        n = float(np.linalg.norm(uh))
        omega = np.cross(uh, udh) / float(np.dot(uh, uh))
        expected = horizontal(-lam * float(np.linalg.norm(udh)) * np.cross(uh / n, omega))
        assert np.array_equal(pn_accel(u, u_dot, lam), expected)
