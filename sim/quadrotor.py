"""Quadrotor rigid-body translation with a PX4-like attitude response.

Translation (paper §4): m a = m g e_z + R^N_B [0, 0, -T] - k_d (v - w)|v - w| per axis.
Attitude: the commanded attitude is tracked like PX4's attitude loop, a first-order lag
(time constant ``attitude_time_constant_s``) on the rotation error with body-rate limits.
Thrust: collective command 0..1 maps linearly to 0..T_max with a short motor lag.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from app.airframe import AirframeSettings
from app.frames import FloatArray, R_ned_from_body, euler_from_R_ned_from_body

G_M_S2 = 9.80665
E_Z = np.array([0.0, 0.0, 1.0])


def _skew(w: FloatArray) -> FloatArray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _rot_exp(w_rad: FloatArray) -> FloatArray:
    """Rodrigues: rotation matrix of the rotation vector ``w_rad``."""
    th = float(np.linalg.norm(w_rad))
    if th < 1e-12:
        return np.eye(3) + _skew(w_rad)
    k = _skew(w_rad / th)
    return np.eye(3) + math.sin(th) * k + (1 - math.cos(th)) * (k @ k)


def _rot_log(R: FloatArray) -> FloatArray:
    """Rotation vector of the rotation matrix ``R`` (inverse of :func:`_rot_exp`)."""
    c = max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))
    th = math.acos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-9:
        return 0.5 * v
    if math.pi - th < 1e-6:
        # Near 180 deg: take the axis from the symmetric part.
        axis = np.sqrt(np.maximum((np.diag(R) + 1.0) / 2.0, 0.0))
        return th * axis
    return th / (2.0 * math.sin(th)) * v


@dataclass(slots=True)
class QuadrotorState:
    """Ground truth of the drone: NED position/velocity/acceleration, attitude, body rates."""

    p_ned_m: FloatArray
    v_ned_m_s: FloatArray
    a_ned_m_s2: FloatArray
    R_ned_from_body: FloatArray
    omega_body_rad_s: FloatArray
    thrust_n: float
    motors_on: bool


class Quadrotor:
    """Free-flying quadrotor with a flat ground at ``ground_down_m`` (set per step)."""

    MOTOR_TIME_CONSTANT_S = 0.05

    def __init__(
        self,
        airframe: AirframeSettings,
        p0_ned_m: FloatArray | None = None,
        yaw0_rad: float = 0.0,
    ) -> None:
        self.airframe = airframe
        self.mass_kg = airframe.mass_kg
        self.thrust_max_n = airframe.thrust_to_weight * airframe.mass_kg * G_M_S2
        self.max_rate_rad_s = math.radians(airframe.max_body_rate_deg_s)
        self.state = QuadrotorState(
            p_ned_m=np.zeros(3) if p0_ned_m is None else np.array(p0_ned_m, dtype=float),
            v_ned_m_s=np.zeros(3),
            a_ned_m_s2=np.zeros(3),
            R_ned_from_body=R_ned_from_body(0.0, 0.0, yaw0_rad),
            omega_body_rad_s=np.zeros(3),
            thrust_n=0.0,
            motors_on=False,
        )
        self._R_cmd = self.state.R_ned_from_body.copy()
        self._thrust_cmd = 0.0

    def command(self, R_ned_from_body_cmd: FloatArray, thrust_0_1: float) -> None:
        """Set the attitude and collective-thrust command (held until the next call)."""
        self._R_cmd = np.asarray(R_ned_from_body_cmd, dtype=float)
        self._thrust_cmd = float(np.clip(thrust_0_1, 0.0, 1.0))

    def command_euler(
        self, roll_rad: float, pitch_rad: float, yaw_rad: float, thrust: float
    ) -> None:
        """:meth:`command` from Euler ZYX angles."""
        self.command(R_ned_from_body(roll_rad, pitch_rad, yaw_rad), thrust)

    def set_motors(self, on: bool) -> None:
        """Arm (True) or cut (False) the motors; cutting drops thrust at once (kill)."""
        self.state.motors_on = on
        if not on:
            self.state.thrust_n = 0.0

    def specific_force_body_m_s2(self) -> FloatArray:
        """What an accelerometer measures: R^T (a - g e_z) in body FRD (z ~ -g at rest)."""
        s = self.state
        return np.asarray(s.R_ned_from_body.T @ (s.a_ned_m_s2 - G_M_S2 * E_Z))

    def euler_rad(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) [rad] of the true attitude."""
        return euler_from_R_ned_from_body(self.state.R_ned_from_body)

    def tilt_rad(self) -> float:
        """Angle between body z and NED down [rad]."""
        return math.acos(max(-1.0, min(1.0, float(self.state.R_ned_from_body[2, 2]))))

    def step(
        self,
        dt_s: float,
        wind_ned_m_s: FloatArray | None = None,
        ground_down_m: float | None = None,
    ) -> QuadrotorState:
        """Advance by ``dt_s`` (semi-implicit Euler); returns the new state."""
        s = self.state
        # Attitude: first-order tracking of the rotation error, rate limited per axis.
        err_body = _rot_log(s.R_ned_from_body.T @ self._R_cmd)
        tau = max(self.airframe.attitude_time_constant_s, 1e-3)
        omega = err_body / tau
        omega = np.clip(omega, -self.max_rate_rad_s, self.max_rate_rad_s)
        if not s.motors_on:
            omega = np.zeros(3)
        s.omega_body_rad_s = omega
        s.R_ned_from_body = s.R_ned_from_body @ _rot_exp(omega * dt_s)
        # Thrust with motor lag.
        t_target = self._thrust_cmd * self.thrust_max_n if s.motors_on else 0.0
        alpha = min(1.0, dt_s / self.MOTOR_TIME_CONSTANT_S)
        s.thrust_n += alpha * (t_target - s.thrust_n)
        # Translation.
        v_air = s.v_ned_m_s - (np.zeros(3) if wind_ned_m_s is None else wind_ned_m_s)
        drag = -self.airframe.drag_kd_kg_per_m * v_air * np.abs(v_air)
        thrust_ned = s.R_ned_from_body @ np.array([0.0, 0.0, -s.thrust_n])
        a = G_M_S2 * E_Z + (thrust_ned + drag) / self.mass_kg
        v = s.v_ned_m_s + a * dt_s
        p = s.p_ned_m + v * dt_s
        if ground_down_m is not None and p[2] >= ground_down_m:
            # Resting on flat ground: no penetration, no sliding.
            p[2] = ground_down_m
            if v[2] > 0.0:
                v = np.zeros(3)
            a = (v - s.v_ned_m_s) / dt_s
        s.a_ned_m_s2, s.v_ned_m_s, s.p_ned_m = a, v, p
        return s
