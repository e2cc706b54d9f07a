"""Offboard setpoints as PX4's mavlink_receiver reads them, and the offboard signal.

SET_ATTITUDE_TARGET: type_mask bits 1/2/4 ignore body rates, 64 ignores thrust, 128 ignores
the attitude; q is [w, x, y, z]; thrust is collective 0..1 (thrust_body = [0, 0, -thrust]).
SET_POSITION_TARGET_LOCAL_NED: each ignored field becomes NaN (position 1/2/4, velocity
8/16/32, acceleration 64/128/256, force 512, yaw 1024, yaw rate 2048); all-NaN or FORCE
with acceleration is refused; frames LOCAL_NED and BODY_NED. Every accepted setpoint
refreshes the offboard signal, in any mode; it is lost COM_OF_LOSS_T after the last one.
Pure: no sockets, time is an argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.frames import FloatArray

FRAME_LOCAL_NED = 1
FRAME_BODY_NED = 8
FRAME_LOCAL_OFFSET_NED = 7
FRAME_BODY_OFFSET_NED = 9

ATT_IGNORE_BODY_RATES = 1 | 2 | 4
ATT_THRUST_BODY_SET = 32
ATT_IGNORE_THROTTLE = 64
ATT_IGNORE_ATTITUDE = 128

POS_IGNORE_X, POS_IGNORE_Y, POS_IGNORE_Z = 1, 2, 4
POS_IGNORE_VX, POS_IGNORE_VY, POS_IGNORE_VZ = 8, 16, 32
POS_IGNORE_AX, POS_IGNORE_AY, POS_IGNORE_AZ = 64, 128, 256
POS_FORCE = 512
POS_IGNORE_YAW = 1024
POS_IGNORE_YAW_RATE = 2048


@dataclass(frozen=True, slots=True)
class AttitudeTarget:
    """Attitude (and/or body rates) plus collective thrust for the attitude loop."""

    q_wxyz: FloatArray | None
    body_rates_rad_s: FloatArray | None
    thrust_0_1: float | None


@dataclass(frozen=True, slots=True)
class TrajectoryTarget:
    """PX4's trajectory_setpoint: NaN marks an axis the setpoint does not control."""

    p_ned_m: FloatArray
    v_ned_m_s: FloatArray
    a_ned_m_s2: FloatArray
    yaw_rad: float
    yaw_rate_rad_s: float


OffboardTarget = AttitudeTarget | TrajectoryTarget


def parse_attitude_target(
    type_mask: int,
    q_wxyz: tuple[float, float, float, float] | list[float],
    body_roll_rate: float,
    body_pitch_rate: float,
    body_yaw_rate: float,
    thrust: float,
) -> AttitudeTarget | None:
    """A SET_ATTITUDE_TARGET as PX4 uses it, or None if it controls nothing."""
    q: FloatArray | None = None
    if not type_mask & ATT_IGNORE_ATTITUDE:
        qa = np.asarray(q_wxyz, dtype=float)
        if np.all(np.isfinite(qa)) and float(np.linalg.norm(qa)) > 1e-6:
            q = qa
    rates: FloatArray | None = None
    if (type_mask & ATT_IGNORE_BODY_RATES) != ATT_IGNORE_BODY_RATES:
        ra = np.array([body_roll_rate, body_pitch_rate, body_yaw_rate], dtype=float)
        for bit, i in ((1, 0), (2, 1), (4, 2)):
            if type_mask & bit:
                ra[i] = 0.0
        if np.all(np.isfinite(ra)):
            rates = ra
    thr: float | None = None
    if not type_mask & ATT_IGNORE_THROTTLE and math.isfinite(thrust):
        thr = float(min(max(thrust, 0.0), 1.0))
    if q is None and rates is None:
        return None
    return AttitudeTarget(q, rates, thr)


def parse_position_target(
    coordinate_frame: int,
    type_mask: int,
    xyz: tuple[float, float, float],
    vxyz: tuple[float, float, float],
    axyz: tuple[float, float, float],
    yaw: float,
    yaw_rate: float,
    p_now_ned_m: FloatArray,
    yaw_now_rad: float,
) -> TrajectoryTarget | None:
    """A SET_POSITION_TARGET_LOCAL_NED as PX4 uses it, or None if PX4 would drop it."""
    if coordinate_frame not in (FRAME_LOCAL_NED, FRAME_BODY_NED):
        return None
    if type_mask & POS_FORCE and not (type_mask & (POS_IGNORE_AX | POS_IGNORE_AY | POS_IGNORE_AZ)):
        return None

    def pick(values: tuple[float, float, float], bits: tuple[int, int, int]) -> FloatArray:
        out = np.array(values, dtype=float)
        for i, bit in enumerate(bits):
            if type_mask & bit:
                out[i] = math.nan
        return out

    p = pick(xyz, (POS_IGNORE_X, POS_IGNORE_Y, POS_IGNORE_Z))
    v = pick(vxyz, (POS_IGNORE_VX, POS_IGNORE_VY, POS_IGNORE_VZ))
    a = pick(axyz, (POS_IGNORE_AX, POS_IGNORE_AY, POS_IGNORE_AZ))
    # x and y go together in PX4.
    for arr in (p, v, a):
        if math.isnan(arr[0]) or math.isnan(arr[1]):
            arr[0] = arr[1] = math.nan
    yaw_sp = math.nan if type_mask & POS_IGNORE_YAW else float(yaw)
    yaw_rate_sp = math.nan if type_mask & POS_IGNORE_YAW_RATE else float(yaw_rate)
    if coordinate_frame == FRAME_BODY_NED:
        c, s = math.cos(yaw_now_rad), math.sin(yaw_now_rad)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        p = R @ p + p_now_ned_m
        v = R @ v
        a = R @ a
        if math.isfinite(yaw_sp):
            yaw_sp = yaw_sp + yaw_now_rad
    controls_motion = bool(np.any(np.isfinite(p)) or np.any(np.isfinite(v)))
    controls_motion = controls_motion or bool(np.any(np.isfinite(a)))
    if not controls_motion and not (math.isfinite(yaw_sp) or math.isfinite(yaw_rate_sp)):
        return None
    return TrajectoryTarget(p, v, a, yaw_sp, yaw_rate_sp)


class OffboardSignal:
    """The last offboard setpoint and whether it is fresh (COM_OF_LOSS_T)."""

    def __init__(self) -> None:
        self.last_t_s: float | None = None
        self.target: OffboardTarget | None = None

    def receive(self, t_s: float, target: OffboardTarget) -> None:
        self.last_t_s = t_s
        self.target = target

    def present(self, t_s: float, loss_timeout_s: float) -> bool:
        """PX4: the signal is there while the last setpoint is younger than COM_OF_LOSS_T."""
        return self.last_t_s is not None and (t_s - self.last_t_s) < loss_timeout_s
