"""Acceleration to attitude and collective thrust with the quadratic drag model (paper §4).

The translational dynamics in NED are
    m a = [0, 0, m g] - R^N_B [0, 0, T] ... + F_D,   F_D = -k_d v|v| per axis.
For a horizontal command a_h at yaw psi, with the horizontal force f = m a_h + k_d v|v|
expressed in the yaw frame (x along the heading, y to its right), the paper gives
    theta = -atan(f_x / (m g)),   phi = atan(cos(theta) f_y / (m g)),
and tan(tilt) = |f| / (m g) exactly, so the tilt limit is a bound on |f|.
The collective thrust solves the vertical row for T and scales by the hover thrust:
    thrust = hover * (g - a_z - k_d v_z|v_z|/m) / (g cos(phi) cos(theta)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.frames import FloatArray

G_M_S2 = 9.80665


@dataclass(frozen=True, slots=True)
class AttitudeCommand:
    """Roll and pitch [rad] that produce the horizontal command, and what was flown.

    ``a_h_flown_ned_m_s2`` is the horizontal acceleration the attitude produces under the
    model (equal to the request unless ``tilt_limited``).
    """

    roll_rad: float
    pitch_rad: float
    tilt_limited: bool
    a_h_flown_ned_m_s2: FloatArray


def drag_force_n(v_ned_m_s: FloatArray, kd_kg_per_m: float) -> FloatArray:
    """Drag magnitude term k_d v|v| per axis [N] (the force is its negative)."""
    v = np.asarray(v_ned_m_s, dtype=np.float64)
    return np.asarray(kd_kg_per_m * v * np.abs(v))


def attitude_from_accel(
    a_h_ned_m_s2: FloatArray,
    v_ned_m_s: FloatArray,
    yaw_rad: float,
    mass_kg: float,
    kd_kg_per_m: float,
    max_tilt_rad: float,
    g_m_s2: float = G_M_S2,
) -> AttitudeCommand:
    """Roll/pitch for a horizontal acceleration at yaw ``yaw_rad`` (paper §4, theta/phi).

    The horizontal force f = m a_h + k_d v|v| is rotated into the yaw frame; its norm is
    limited to m g tan(max_tilt) keeping its direction, which limits the tilt exactly.
    """
    # The horizontal drag terms k_d v|v| (as drag_force_n, on floats: only two are needed).
    vn, ve = float(v_ned_m_s[0]), float(v_ned_m_s[1])
    drag_n, drag_e = kd_kg_per_m * vn * abs(vn), kd_kg_per_m * ve * abs(ve)
    f_n = mass_kg * float(a_h_ned_m_s2[0]) + drag_n
    f_e = mass_kg * float(a_h_ned_m_s2[1]) + drag_e
    f_max = mass_kg * g_m_s2 * math.tan(max_tilt_rad)
    f_norm = math.hypot(f_n, f_e)
    limited = f_norm > f_max
    if limited:
        scale = f_max / f_norm
        f_n, f_e = f_n * scale, f_e * scale
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    f_x = c * f_n + s * f_e
    f_y = -s * f_n + c * f_e
    pitch = -math.atan(f_x / (mass_kg * g_m_s2))
    roll = math.atan(math.cos(pitch) * f_y / (mass_kg * g_m_s2))
    a_flown = np.array([(f_n - drag_n) / mass_kg, (f_e - drag_e) / mass_kg, 0.0])
    return AttitudeCommand(roll, pitch, limited, a_flown)


def tilt_of(roll_rad: float, pitch_rad: float) -> float:
    """Angle between body z and NED down for ZYX Euler angles [rad]."""
    return math.acos(max(-1.0, min(1.0, math.cos(roll_rad) * math.cos(pitch_rad))))


def thrust_from_accel(
    a_z_ned_m_s2: float,
    v_z_ned_m_s: float,
    roll_rad: float,
    pitch_rad: float,
    hover_thrust: float,
    mass_kg: float,
    kd_kg_per_m: float,
    g_m_s2: float = G_M_S2,
) -> float:
    """Collective thrust (unclipped) for a vertical acceleration ``a_z`` (NED, down +).

    thrust = hover * (g - a_z - k_d v_z|v_z|/m) / (g cos(phi) cos(theta)).
    """
    drag_z = kd_kg_per_m * v_z_ned_m_s * abs(v_z_ned_m_s) / mass_kg
    cc = max(math.cos(roll_rad) * math.cos(pitch_rad), 1e-3)
    return hover_thrust * (g_m_s2 - a_z_ned_m_s2 - drag_z) / (g_m_s2 * cc)
