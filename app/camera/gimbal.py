"""Gimbal pointing (paper §3.2): centre the tag when it is seen; when it is lost, point
along the filter's line of sight (the strategy of Lin & Yang the paper follows), leading
the target by the line of sight's rate, rate limited and within the gimbal's limits.

Pure functions of their inputs; the vehicle layer sends the result through MAVSDK's
gimbal plugin (``set_angles(..., GimbalMode.YAW_LOCK, SendMode.STREAM)`` in degrees, see
:meth:`GimbalCommand.mavsdk_degrees`). Angles are the camera's pitch and yaw in NED
(pitch -pi/2 = straight down, yaw clockwise from north), roll held level.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.camera.config import GimbalSettings
from app.frames import FloatArray, wrap_pi


@dataclass(frozen=True, slots=True)
class GimbalCommand:
    """Commanded gimbal attitude in NED [rad] and the reason for it."""

    pitch_rad: float
    yaw_rad: float
    tracking_tag: bool
    saturated: bool

    def mavsdk_degrees(self, body_yaw_rad: float, yaw_lock: bool = True) -> tuple[float, float]:
        """(pitch_deg, yaw_deg) for MAVSDK: yaw north-referenced in lock mode, else
        relative to the body's heading (follow mode)."""
        yaw = self.yaw_rad if yaw_lock else wrap_pi(self.yaw_rad - body_yaw_rad)
        return math.degrees(self.pitch_rad), math.degrees(yaw)


def direction_angles(v_ned: FloatArray) -> tuple[float, float]:
    """(pitch, yaw) [rad] of a direction in NED (pitch positive up)."""
    v = np.asarray(v_ned, dtype=float)
    yaw = math.atan2(float(v[1]), float(v[0]))
    pitch = -math.atan2(float(v[2]), math.hypot(float(v[0]), float(v[1])))
    return pitch, yaw


def pointing_command(
    current_pitch_rad: float,
    current_yaw_rad: float,
    body_yaw_rad: float,
    dt_s: float,
    settings: GimbalSettings,
    tag_in_cam_ned_m: FloatArray | None = None,
    los_ned_m: FloatArray | None = None,
    los_rate_ned_m_s: FloatArray | None = None,
) -> GimbalCommand:
    """Next gimbal set-point.

    ``tag_in_cam_ned_m``: the detected pad's position relative to the camera, rotated into
    NED (R^N_G p^G), when this frame saw it: the gimbal centres it. Otherwise
    ``los_ned_m`` = p_a - p_m from the filter, with its rate ``los_rate_ned_m_s`` = v_a - v_m
    for the lead. Without either (or with a non-finite one) the gimbal holds. The step
    towards the target is limited to ``rate_max_rad_s * dt_s`` per axis, pitch to its
    range, yaw to within ``yaw_rel_max_rad`` of the body's heading.
    """
    tracking = tag_in_cam_ned_m is not None
    target = tag_in_cam_ned_m if tracking else los_ned_m
    if (
        target is None
        or not bool(np.isfinite(target).all())
        or float(np.linalg.norm(target)) < 1e-6
    ):
        want_pitch, want_yaw = current_pitch_rad, current_yaw_rad  # nothing (finite) to aim at
    else:
        aim = np.asarray(target, dtype=float)
        lead = los_rate_ned_m_s
        if settings.los_rate_feedforward and lead is not None and np.isfinite(lead).all():
            aim = aim + np.asarray(lead, dtype=float) * settings.lead_time_s
        want_pitch, want_yaw = direction_angles(aim)
    saturated = False
    # Limits: pitch range, yaw relative to the body.
    p_lim = min(max(want_pitch, settings.pitch_min_rad), settings.pitch_max_rad)
    rel = wrap_pi(want_yaw - body_yaw_rad)
    rel_lim = min(max(rel, -settings.yaw_rel_max_rad), settings.yaw_rel_max_rad)
    saturated = p_lim != want_pitch or rel_lim != rel
    want_pitch, want_yaw = p_lim, wrap_pi(body_yaw_rad + rel_lim)
    # Rate limit (shortest way round in yaw).
    step = settings.rate_max_rad_s * max(dt_s, 0.0)
    d_pitch = want_pitch - current_pitch_rad
    d_yaw = wrap_pi(want_yaw - current_yaw_rad)
    if abs(d_pitch) > step or abs(d_yaw) > step:
        saturated = True
    pitch = current_pitch_rad + max(-step, min(step, d_pitch))
    yaw = wrap_pi(current_yaw_rad + max(-step, min(step, d_yaw)))
    return GimbalCommand(pitch, yaw, tracking, saturated)
