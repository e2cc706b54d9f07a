"""The guidance laws of paper §4 as pure functions on NED vectors of shape (3,).

u = p_a - p_m is the line of sight (LOS) from the drone to the pad and u_dot = v_a - v_m
its rate, both from the filter. All laws here are horizontal: they read and return only
the north/east components (the third component of every result is 0).
"""

from __future__ import annotations

import math

import numpy as np

from app.frames import FloatArray

_EPS = 1e-9


def horizontal(v_ned: FloatArray) -> FloatArray:
    """The north/east part of ``v_ned`` as a (3,) vector with a zero down component."""
    return np.array([float(v_ned[0]), float(v_ned[1]), 0.0])


def vec_norm(v: FloatArray) -> float:
    """``np.linalg.norm(v)``: for a 1-D float64 array numpy computes sqrt(v . v), done here
    directly (the same number, without norm's checks and dispatch)."""
    if type(v) is np.ndarray and v.dtype == np.float64 and v.ndim == 1:
        return math.sqrt(v.dot(v))
    return float(np.linalg.norm(v))


def saturate(v: FloatArray, limit: float) -> FloatArray:
    """``v`` scaled down (direction kept) so that its norm is at most ``limit``."""
    n = vec_norm(v)
    if n <= limit or n < _EPS:
        return np.asarray(v, dtype=np.float64)
    return np.asarray(v, dtype=np.float64) * (limit / n)


def _cross(a: FloatArray, b: FloatArray) -> tuple[float, float, float]:
    """``np.cross`` of two 3-vectors on floats: the same products and differences (np.cross
    spends ~16 us per call on axis handling, this ~0.5 us)."""
    a0, a1, a2 = np.asarray(a, dtype=np.float64).tolist()
    b0, b1, b2 = np.asarray(b, dtype=np.float64).tolist()
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


def los_rate(u: FloatArray, u_dot: FloatArray) -> FloatArray:
    """Rotation vector of the LOS, Omega = (u x u_dot) / (u . u) [rad/s] (paper eq. 6)."""
    uu = float(np.dot(u, u))
    if uu < _EPS:
        return np.zeros(3)
    cx, cy, cz = _cross(u, u_dot)
    return np.array([cx / uu, cy / uu, cz / uu])


def pn_accel(u: FloatArray, u_dot: FloatArray, lambda_: float) -> FloatArray:
    """PN command normal to the LOS: a_perp = -lambda |u_dot| (u/|u|) x Omega (paper eq. 6).

    Horizontal only: u and u_dot are projected on the north/east plane first.
    """
    uh, udh = horizontal(u), horizontal(u_dot)
    n = vec_norm(uh)
    if n < _EPS:
        return np.zeros(3)
    omega = los_rate(uh, udh)
    k = -lambda_ * vec_norm(udh)
    ax, ay, _ = _cross(uh / n, omega)
    return np.array([k * ax, k * ay, 0.0])


def closing_pd(
    u: FloatArray,
    u_dot: FloatArray,
    kp_1_s2: float,
    kd_1_s: float,
    closing_speed_max_m_s: float,
) -> FloatArray:
    """Closing PD along the LOS: a_par = K_p|| u + K_d|| u_dot (paper §4, after eq. 6).

    The paper defines a_par as the acceleration *along the LOS direction*, so both terms
    are taken along u/|u| (the part of u_dot across the LOS is PN's to null):
    a_par = (K_p min(|u|, r_sat) + K_d (u_dot . u/|u|)) u/|u|. The position term is
    saturated at r_sat = K_d v_max / K_p, so the closing speed it asks for in steady
    state, min(K_p/K_d |u|, v_max), stays flyable far away yet overtakes the car.
    """
    uh, udh = horizontal(u), horizontal(u_dot)
    n = vec_norm(uh)
    if n < _EPS:
        return np.zeros(3)
    e = uh / n
    r = n if kp_1_s2 <= 0.0 else min(n, kd_1_s * closing_speed_max_m_s / kp_1_s2)
    return np.asarray((kp_1_s2 * r + kd_1_s * float(np.dot(udh, e))) * e)


def pid_accel(
    u: FloatArray,
    u_dot: FloatArray,
    integral_m_s: FloatArray,
    kp_1_s2: float,
    ki_1_s3: float,
    kd_1_s: float,
) -> FloatArray:
    """Terminal PID: a = K_p u + K_i int(u) + K_d u_dot (paper §4, "PID controller").

    ``u_dot`` is the filter's relative velocity, never a differentiated position.
    ``integral_m_s`` is int(u) dt, kept (and anti-windup limited) by the caller.
    """
    # Per component on floats (the same products and sums, in the same order, as the numpy
    # expression kp u + ki int(u) + kd u_dot; a 3-vector is too small for numpy to pay off).
    ux, uy = float(u[0]), float(u[1])
    ix, iy = float(integral_m_s[0]), float(integral_m_s[1])
    dx, dy = float(u_dot[0]), float(u_dot[1])
    return np.array(
        [
            kp_1_s2 * ux + ki_1_s3 * ix + kd_1_s * dx,
            kp_1_s2 * uy + ki_1_s3 * iy + kd_1_s * dy,
            0.0,
        ]
    )


def blend_weight(t_since_switch_s: float, blend_s: float) -> float:
    """Weight 0..1 of the new law during the bumpless cross-fade (smoothstep in time)."""
    if blend_s <= 0.0:
        return 1.0
    x = min(1.0, max(0.0, t_since_switch_s / blend_s))
    return x * x * (3.0 - 2.0 * x)


def slew(
    x: float, x_dot: float, target: float, v_max: float, a_max: float, dt: float
) -> tuple[float, float, float]:
    """Move a reference ``x`` toward ``target`` with |x_dot| <= v_max and |x_ddot| <= a_max.

    A trapezoidal profile: the rate eases in and out (it never jumps), so a PD tracking
    the reference gets no step in its command. Returns (x, x_dot, x_ddot) after ``dt``.
    """
    if dt <= 0.0:
        return x, x_dot, 0.0
    err = target - x
    # Fastest rate from which a stop at the target is still possible in steps of a_max*dt
    # (the discrete form of sqrt(2 a |err|), so the reference does not overshoot).
    adt = a_max * dt
    v_stop = adt * (math.sqrt(0.25 + 2.0 * abs(err) / (adt * dt)) - 0.5)
    v_des = math.copysign(min(v_max, v_stop), err)
    dv = max(-adt, min(adt, v_des - x_dot))
    x_dot_new = x_dot + dv
    x_new = x + x_dot_new * dt
    if (target - x_new) * err <= 0.0 and abs(x_dot) <= adt + 1e-12:
        # Arrived this step: settle exactly (the last velocity step is below a_max*dt).
        return target, 0.0, -x_dot / dt
    return x_new, x_dot_new, dv / dt


def heading_of(v_ned: FloatArray) -> float:
    """Course over ground of a NED velocity [rad], clockwise from north."""
    return math.atan2(float(v_ned[1]), float(v_ned[0]))
