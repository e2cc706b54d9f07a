"""Gimbal pointing: centre the tag, follow the filter's LOS when lost, limits and rates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.camera.config import GimbalSettings
from app.camera.gimbal import direction_angles, pointing_command
from app.frames import R_ned_from_gimbal_cam

S = GimbalSettings()


def test_centres_the_detected_tag() -> None:
    # Tag 5 m ahead and 5 m below: pitch -45 deg, yaw 0; the step is within the rate limit.
    cmd = pointing_command(-0.75, 0.02, 0.0, 0.1, S, tag_in_cam_ned_m=np.array([5.0, 0.0, 5.0]))
    assert cmd.tracking_tag
    assert cmd.pitch_rad == pytest.approx(-math.pi / 4)
    assert cmd.yaw_rad == pytest.approx(0.0)
    # Once there, the tag is on the optical axis.
    R = R_ned_from_gimbal_cam(0.0, cmd.pitch_rad, cmd.yaw_rad)
    axis = R @ np.array([0.0, 0.0, 1.0])
    assert np.allclose(axis, np.array([1.0, 0.0, 1.0]) / math.sqrt(2), atol=1e-9)


def test_follows_the_filter_los_when_lost_with_lead() -> None:
    los = np.array([0.0, 10.0, 10.0])
    plain = pointing_command(-0.78, 1.57, 1.57, 1.0, S, los_ned_m=los)
    assert not plain.tracking_tag
    assert plain.yaw_rad == pytest.approx(math.pi / 2)
    lead = pointing_command(
        -0.78, 1.57, 1.57, 1.0, S, los_ned_m=los, los_rate_ned_m_s=np.array([10.0, 0.0, 0.0])
    )
    # Leading a target moving north makes the gimbal look a little further north.
    assert lead.yaw_rad < plain.yaw_rad


def test_rate_limit_and_wrap() -> None:
    cmd = pointing_command(0.0, math.radians(170), 0.0, 0.1, S, los_ned_m=np.array([-1, -0.2, 0]))
    # Shortest way round through +-180 deg, no more than rate * dt.
    step = S.rate_max_rad_s * 0.1
    assert cmd.saturated
    d = math.remainder(cmd.yaw_rad - math.radians(170), 2 * math.pi)
    assert d == pytest.approx(step)


def test_limits() -> None:
    up = pointing_command(0.0, 0.0, 0.0, 10.0, S, los_ned_m=np.array([1.0, 0.0, -10.0]))
    assert up.pitch_rad == pytest.approx(S.pitch_max_rad)
    behind = pointing_command(0.0, 0.0, 0.0, 10.0, S, los_ned_m=np.array([-1.0, -0.01, 0.0]))
    assert abs(behind.yaw_rad) == pytest.approx(S.yaw_rel_max_rad)
    assert up.saturated and behind.saturated


def test_holds_without_information() -> None:
    cmd = pointing_command(-0.3, 0.4, 0.0, 0.1, S)
    assert (cmd.pitch_rad, cmd.yaw_rad) == pytest.approx((-0.3, 0.4))
    assert cmd.mavsdk_degrees(0.4, yaw_lock=False) == pytest.approx((math.degrees(-0.3), 0.0))


def test_direction_angles() -> None:
    assert direction_angles(np.array([0.0, 0.0, 1.0]))[0] == pytest.approx(-math.pi / 2)
    assert direction_angles(np.array([1.0, 1.0, 0.0])) == pytest.approx((0.0, math.pi / 4))


def test_a_non_finite_los_holds_the_gimbal() -> None:
    nan = np.array([math.nan, 1.0, 1.0])
    for kw in (dict(los_ned_m=nan), dict(tag_in_cam_ned_m=nan)):
        cmd = pointing_command(-0.5, 0.3, 0.3, 0.1, S, **kw)
        assert cmd.pitch_rad == -0.5 and cmd.yaw_rad == pytest.approx(0.3, abs=1e-12)
    los = np.array([0.0, 10.0, 10.0])
    plain = pointing_command(-0.78, 1.57, 1.57, 1.0, S, los_ned_m=los)
    bad_lead = pointing_command(-0.78, 1.57, 1.57, 1.0, S, los_ned_m=los, los_rate_ned_m_s=nan)
    assert (bad_lead.pitch_rad, bad_lead.yaw_rad) == (plain.pitch_rad, plain.yaw_rad)
