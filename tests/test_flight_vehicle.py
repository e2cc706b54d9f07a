"""The vehicle adapter's pure parts: clock mapping, attitude history, INS assembly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.frames import R_ned_from_body
from app.vehicle.interface import GRAVITY_M_S2, VehicleHealth
from app.vehicle.telemetry import (
    AttitudeHistory,
    ClockMapper,
    InsAssembler,
    ned_accel_from_specific_force,
)


def test_specific_force_at_rest_is_zero_acceleration() -> None:
    # Level, at rest: the accelerometer reads -g on body z.
    a = ned_accel_from_specific_force(np.eye(3), np.array([0.0, 0.0, -GRAVITY_M_S2]))
    np.testing.assert_allclose(a, np.zeros(3), atol=1e-12)


def test_specific_force_tilted_hover_gives_horizontal_acceleration() -> None:
    # Pitched down 10 deg with thrust T = g / cos(10 deg) along -z_body: a_n = g tan(10 deg).
    pitch = math.radians(-10.0)
    R = R_ned_from_body(0.0, pitch, 0.0)
    T = GRAVITY_M_S2 / math.cos(pitch)
    a = ned_accel_from_specific_force(R, np.array([0.0, 0.0, -T]))
    assert a[0] == pytest.approx(GRAVITY_M_S2 * math.tan(-pitch), rel=1e-9)
    assert a[1] == pytest.approx(0.0, abs=1e-9)
    assert a[2] == pytest.approx(0.0, abs=1e-9)


def test_specific_force_yawed_roll_points_east_of_heading() -> None:
    # Heading east (yaw 90 deg), rolled right 15 deg: acceleration to the south (body right).
    roll = math.radians(15.0)
    R = R_ned_from_body(roll, 0.0, math.radians(90.0))
    T = GRAVITY_M_S2 / math.cos(roll)
    a = ned_accel_from_specific_force(R, np.array([0.0, 0.0, -T]))
    np.testing.assert_allclose(a, [-GRAVITY_M_S2 * math.tan(roll), 0.0, 0.0], atol=1e-9)


def test_clock_mapper_takes_least_delayed_sample() -> None:
    cm = ClockMapper(window_s=10.0)
    rng = np.random.default_rng(3)
    offset = 1000.0  # local = remote + 1000 s + delay
    outs = []
    for k in range(200):
        remote_s = 5.0 + 0.02 * k
        delay = 0.001 + float(rng.exponential(0.01))
        outs.append((remote_s, cm.observe(int(remote_s * 1e6), remote_s + offset + delay)))
    # After many samples the mapped time is within the smallest delay (~1 ms) of the truth.
    for remote_s, local in outs[50:]:
        assert local - (remote_s + offset) == pytest.approx(0.001, abs=0.004)
    assert cm.offset_s == pytest.approx(offset + 0.001, abs=0.003)


def test_clock_mapper_follows_a_step_after_the_window() -> None:
    cm = ClockMapper(window_s=1.0)
    for k in range(100):
        cm.observe(int(k * 0.02 * 1e6), k * 0.02 + 10.0)
    # Remote clock reboots: offset changes by +500 s; old minimum expires after the window.
    for k in range(100, 200):
        cm.observe(int(k * 0.02 * 1e6), k * 0.02 + 510.0)
    assert cm.offset_s == pytest.approx(510.0, abs=1e-6)


def test_clock_mapper_without_stamp_uses_arrival() -> None:
    assert ClockMapper().observe(0, 42.0) == 42.0


def test_attitude_history_nearest_within_gap() -> None:
    h = AttitudeHistory(horizon_s=1.0)
    for k in range(100):
        h.add(k * 0.02, R_ned_from_body(0.0, 0.0, k * 0.01))
    R = h.at(1.0)
    assert R is not None
    np.testing.assert_allclose(R, R_ned_from_body(0.0, 0.0, 0.5), atol=1e-12)
    assert h.at(5.0) is None  # too far in the future
    assert h.at(1.5) is not None
    assert h.at(0.5) is None  # pruned: older than the horizon before the newest sample


def test_ins_assembler_averages_imu_between_ins() -> None:
    h = AttitudeHistory(2.0)
    h.add(0.0, np.eye(3))
    asm = InsAssembler(h)
    assert asm.make(0.0, np.zeros(3), np.zeros(3), 0.0) is None  # no IMU yet
    for f_n in (1.0, 2.0, 3.0):
        asm.add_imu(0.01, np.array([f_n, 0.0, -GRAVITY_M_S2]))
    m = asm.make(0.02, np.array([1.0, 2.0, -3.0]), np.array([0.5, 0.0, 0.0]), 0.025)
    assert m is not None
    np.testing.assert_allclose(m.a_ned_m_s2, [2.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(m.p_ned_m, [1.0, 2.0, -3.0])
    assert m.t_s == 0.02 and m.t_arrival_s == 0.025
    # With no new IMU sample, the last one is reused while recent.
    m2 = asm.make(0.05, np.zeros(3), np.zeros(3), 0.05)
    assert m2 is not None
    np.testing.assert_allclose(m2.a_ned_m_s2, [3.0, 0.0, 0.0], atol=1e-12)
    assert asm.make(1.0, np.zeros(3), np.zeros(3), 1.0) is None  # IMU too old


def test_ins_assembler_rejects_non_finite() -> None:
    h = AttitudeHistory(2.0)
    h.add(0.0, np.eye(3))
    asm = InsAssembler(h)
    asm.add_imu(0.0, np.array([math.nan, 0.0, 0.0]))
    asm.add_imu(0.0, np.array([0.0, 0.0, -GRAVITY_M_S2]))
    assert asm.make(0.0, np.array([math.nan, 0.0, 0.0]), np.zeros(3), 0.0) is None
    assert asm.rejected == 2


def test_health_problems_are_plain_words() -> None:
    ok = VehicleHealth(True, True, True, True, True, True, True)
    assert ok.problems() == []
    bad = VehicleHealth(True, True, True, True, False, False, False)
    msgs = bad.problems()
    assert "no global position (GPS) estimate" in msgs
    assert "PX4 pre-arm checks not passing" in msgs
    assert "home position not set" not in bad.problems(need_global=False)
