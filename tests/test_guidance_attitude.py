"""Acceleration -> attitude and thrust with the quadratic drag model (paper §4)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.frames import R_ned_from_body
from app.guidance.attitude import (
    G_M_S2,
    attitude_from_accel,
    drag_force_n,
    thrust_from_accel,
    tilt_of,
)

M, KD = 2.8, 0.045
MAX_TILT = math.radians(35.0)
MG = M * G_M_S2  # 27.45862 N


def v(*xs: float) -> np.ndarray:
    return np.array(xs, dtype=float)


def test_paper_formula_forward_accel_psi_zero() -> None:
    # theta = -atan(m ax / m g) = -atan(1 / 9.80665) = -5.8225 deg, phi = 0.
    c = attitude_from_accel(v(1, 0, 0), v(0, 0, 0), 0.0, M, KD, MAX_TILT)
    assert math.degrees(c.pitch_rad) == pytest.approx(-5.8225, abs=1e-4)
    assert c.roll_rad == pytest.approx(0.0, abs=1e-15)
    assert not c.tilt_limited


def test_paper_formula_drag_compensation_in_steady_flight() -> None:
    # 10 m/s north, no acceleration: f_x = k_d 10|10| = 4.5 N,
    # theta = -atan(4.5 / 27.45862) = -atan(0.163883) = -9.3071 deg.
    c = attitude_from_accel(v(0, 0, 0), v(10, 0, 0), 0.0, M, KD, MAX_TILT)
    assert math.degrees(c.pitch_rad) == pytest.approx(-9.3071, abs=1e-4)
    # 14 m/s (50 km/h) needs 15..20 deg of pitch (DESIGN.md, airframe row).
    c50 = attitude_from_accel(v(0, 0, 0), v(50 / 3.6, 0, 0), 0.0, M, KD, MAX_TILT)
    assert -20.0 <= math.degrees(c50.pitch_rad) <= -15.0


def test_paper_formula_roll_with_pitch_coupling() -> None:
    # a = (1, 2), v = 0: theta = -atan(2.8/27.45862) = -0.101621 rad,
    # phi = atan(cos(theta) * 5.6 / 27.45862) = atan(0.994841 * 0.203943) = 0.200174 rad.
    c = attitude_from_accel(v(1, 2, 0), v(0, 0, 0), 0.0, M, KD, MAX_TILT)
    assert c.pitch_rad == pytest.approx(-0.101621, abs=1e-6)
    assert c.roll_rad == pytest.approx(0.200174, abs=1e-6)
    # Lateral with drag: f_y = 2.8*2 + 0.045*(-5)*5 = 4.475 N -> phi = atan(0.162973).
    c2 = attitude_from_accel(v(0, 2, 0), v(0, -5, 0), 0.0, M, KD, MAX_TILT)
    assert c2.roll_rad == pytest.approx(math.atan(4.475 / MG), abs=1e-12)
    assert c2.pitch_rad == pytest.approx(0.0, abs=1e-15)


def test_yaw_rotates_the_command_into_the_heading_frame() -> None:
    east = math.pi / 2
    fwd = attitude_from_accel(v(0, 1, 0), v(0, 0, 0), east, M, KD, MAX_TILT)
    assert math.degrees(fwd.pitch_rad) == pytest.approx(-5.8225, abs=1e-4)
    assert fwd.roll_rad == pytest.approx(0.0, abs=1e-12)
    # North is to the left of an east heading: roll left (negative).
    left = attitude_from_accel(v(1, 0, 0), v(0, 0, 0), east, M, KD, MAX_TILT)
    assert left.roll_rad == pytest.approx(-math.atan(1 / G_M_S2), abs=1e-12)


def _flown_accel(roll: float, pitch: float, yaw: float, vel: np.ndarray) -> np.ndarray:
    """m a = m g e_z + R^N_B [0,0,-T] - k_d v|v| with T = m g / (c_phi c_theta)."""
    T = MG / (math.cos(roll) * math.cos(pitch))
    f = np.array([0, 0, MG]) + R_ned_from_body(roll, pitch, yaw) @ v(0, 0, -T)
    return np.asarray((f - drag_force_n(vel, KD)) / M)


def test_attitude_reproduces_the_requested_acceleration_for_any_yaw() -> None:
    """Independent check with the paper's R^N_B: the attitude flies the request."""
    rng = np.random.default_rng(3)
    for _ in range(300):
        a = np.array([*rng.normal(0, 2.0, 2), 0.0])
        vel = np.array([*rng.normal(0, 8.0, 2), 0.0])
        yaw = float(rng.uniform(-math.pi, math.pi))
        c = attitude_from_accel(a, vel, yaw, M, KD, math.radians(60))
        if c.tilt_limited:
            continue
        flown = _flown_accel(c.roll_rad, c.pitch_rad, yaw, vel)
        np.testing.assert_allclose(flown, a, atol=1e-9)
        np.testing.assert_allclose(c.a_h_flown_ned_m_s2, a, atol=1e-12)


def test_attitude_drag_terms_are_drag_force_n_bit_for_bit() -> None:
    """attitude_from_accel forms k_d v|v| on floats; drag_force_n's numbers, bit for bit."""
    rng = np.random.default_rng(6)
    for _ in range(500):
        a_h, vel = rng.normal(0.0, 3.0, 3), rng.normal(0.0, 15.0, 3)
        att = attitude_from_accel(a_h, vel, float(rng.uniform(-3, 3)), M, KD, MAX_TILT)
        if att.tilt_limited:
            continue
        drag = drag_force_n(vel, KD)
        f_n, f_e = M * float(a_h[0]) + float(drag[0]), M * float(a_h[1]) + float(drag[1])
        flown = [(f_n - float(drag[0])) / M, (f_e - float(drag[1])) / M, 0.0]
        assert att.a_h_flown_ned_m_s2.tolist() == flown


def test_tilt_limit_is_exact_and_keeps_direction() -> None:
    c = attitude_from_accel(v(15, 15, 0), v(0, 0, 0), 0.3, M, KD, MAX_TILT)
    assert c.tilt_limited
    assert tilt_of(c.roll_rad, c.pitch_rad) == pytest.approx(MAX_TILT, abs=1e-12)
    a = c.a_h_flown_ned_m_s2
    assert math.atan2(a[1], a[0]) == pytest.approx(math.pi / 4, abs=1e-12)
    # What is flown is g tan(35 deg) = 6.8667 m/s^2.
    assert float(np.hypot(a[0], a[1])) == pytest.approx(G_M_S2 * math.tan(MAX_TILT), abs=1e-9)
    np.testing.assert_allclose(_flown_accel(c.roll_rad, c.pitch_rad, 0.3, v(0, 0, 0)), a, atol=1e-9)


def test_tilt_limit_counts_the_drag_term() -> None:
    # At 22 m/s the drag alone needs atan(0.045*484/27.46) = 38.4 deg > 35: limited.
    c = attitude_from_accel(v(0, 0, 0), v(22, 0, 0), 0.0, M, KD, MAX_TILT)
    assert c.tilt_limited
    assert tilt_of(c.roll_rad, c.pitch_rad) == pytest.approx(MAX_TILT, abs=1e-12)
    assert c.a_h_flown_ned_m_s2[0] < 0.0  # it cannot hold 22 m/s: it decelerates


def test_thrust_mapping_hand_cases() -> None:
    assert thrust_from_accel(0.0, 0.0, 0.0, 0.0, 0.5, M, KD) == pytest.approx(0.5)
    r, p = math.radians(10), math.radians(-20)
    assert thrust_from_accel(0.0, 0.0, r, p, 0.5, M, KD) == pytest.approx(
        0.5 / (math.cos(r) * math.cos(p))
    )
    # 1 m/s^2 up (a_z = -1 in NED): 0.5 * (g + 1) / g.
    assert thrust_from_accel(-1.0, 0.0, 0.0, 0.0, 0.5, M, KD) == pytest.approx(
        0.5 * (G_M_S2 + 1.0) / G_M_S2
    )
    # Descending at 2 m/s, drag k_d v|v|/m = 0.045*4/2.8 helps hold the weight.
    assert thrust_from_accel(0.0, 2.0, 0.0, 0.0, 0.5, M, KD) == pytest.approx(
        0.5 * (G_M_S2 - 0.045 * 4 / 2.8) / G_M_S2
    )


def test_thrust_and_attitude_hold_altitude_in_the_physics() -> None:
    """The collective thrust for a_z = 0 makes the vertical acceleration zero."""
    c = attitude_from_accel(v(2, -1, 0), v(12, 3, 0), 0.7, M, KD, MAX_TILT)
    hover = 0.5  # thrust_to_weight = 2
    th = thrust_from_accel(0.0, 0.0, c.roll_rad, c.pitch_rad, hover, M, KD)
    T = th / hover * MG
    f = np.array([0, 0, MG]) + R_ned_from_body(c.roll_rad, c.pitch_rad, 0.7) @ v(0, 0, -T)
    assert f[2] == pytest.approx(0.0, abs=1e-9)
