"""Input sanity: non-finite or absurd measurements are refused before they reach the filter.

Pure functions returning the refusal :class:`~app.estimator.status.Reason`, or ``None``.
"""

from __future__ import annotations

import math

import numpy as np

from app.estimator.config import EstimatorSettings
from app.estimator.status import Reason
from app.frames import FloatArray
from app.measurements import InsMeasurement, PhoneGpsFix, PhoneImuSample, TagDetection

_ROTATION_TOL = 1e-3


def _shape(a: FloatArray) -> tuple[int, ...]:
    """``np.shape(a)``, read directly off an array (np.shape's dispatch costs more)."""
    return a.shape if type(a) is np.ndarray else np.shape(a)


def _values(*arrays: FloatArray) -> list[list[float]] | None:
    """The arrays as lists of 3 floats, or None if one is not a 3-vector."""
    out = []
    for a in arrays:
        if _shape(a) != (3,):
            return None
        out.append(np.asarray(a, float).tolist())
    return out


def _finite(*arrays: FloatArray) -> bool:
    return all(bool(np.isfinite(np.asarray(a, float)).all()) for a in arrays)


def _all_finite(vs: list[list[float]]) -> bool:
    return all(all(map(math.isfinite, v)) for v in vs)


def _norm(v: FloatArray) -> float:
    """Euclidean norm of a finite 3-vector (math.hypot: no overflow warning)."""
    return math.hypot(*np.asarray(v, float).tolist())


def _matrix_values(R: FloatArray) -> list[float] | None:
    """The nine entries of a (3, 3) matrix, row major, or None if it is not (3, 3)."""
    if _shape(R) != (3, 3):
        return None
    (a, b, c), (d, e, f), (g, h, i) = np.asarray(R, float).tolist()
    return [a, b, c, d, e, f, g, h, i]


def is_rotation(R: FloatArray) -> bool:
    """True for a proper rotation matrix (orthonormal to 1e-3, determinant +1)."""
    v = _matrix_values(R)
    return v is not None and _is_rotation_values(v)


def _is_rotation_values(v: list[float]) -> bool:
    """:func:`is_rotation` on the nine entries of a (3, 3) matrix, row major."""
    a, b, c, d, e, f, g, h, i = v
    if not (all(map(math.isfinite, v)) and max(map(abs, v)) <= 2.0):
        return False
    tol = _ROTATION_TOL
    # R'R = I, column by column
    if (
        abs(a * a + d * d + g * g - 1.0) >= tol
        or abs(b * b + e * e + h * h - 1.0) >= tol
        or abs(c * c + f * f + i * i - 1.0) >= tol
        or abs(a * b + d * e + g * h) >= tol
        or abs(a * c + d * f + g * i) >= tol
        or abs(b * c + e * f + h * i) >= tol
    ):
        return False
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return det > 0.0


def check_ins(m: InsMeasurement, s: EstimatorSettings) -> Reason | None:
    """Refusal reason of an INS measurement, or None."""
    vs = _values(m.p_ned_m, m.v_ned_m_s, m.a_ned_m_s2)
    if not math.isfinite(m.t_s) or vs is None or not _all_finite(vs):
        return Reason.NON_FINITE
    p, v, a = vs
    if (
        math.hypot(*p) > s.max_abs_position_m
        or math.hypot(*v) > s.max_speed_m_s
        or math.hypot(*a) > s.max_accel_m_s2
    ):
        return Reason.OUT_OF_RANGE
    return None


def check_phone_imu(m: PhoneImuSample, s: EstimatorSettings) -> Reason | None:
    """Refusal reason of a phone IMU sample, or None."""
    vs = _values(m.a_ned_m_s2)
    if not math.isfinite(m.t_s) or vs is None or not _all_finite(vs):
        return Reason.NON_FINITE
    if math.hypot(*vs[0]) > s.max_accel_m_s2:
        return Reason.OUT_OF_RANGE
    return None


def check_phone_gps(m: PhoneGpsFix, s: EstimatorSettings) -> Reason | None:
    """Refusal reason of a phone GPS fix (before conversion to NED), or None."""
    values = [m.t_s, m.lat_deg, m.lon_deg, m.alt_m, m.h_accuracy_m, m.v_accuracy_m]
    values += [v for v in (m.speed_m_s, m.heading_rad) if v is not None]
    if not all(math.isfinite(v) for v in values):
        return Reason.NON_FINITE
    if not (-90.0 <= m.lat_deg <= 90.0 and -180.0 <= m.lon_deg <= 180.0):
        return Reason.OUT_OF_RANGE
    if abs(m.alt_m) > s.max_abs_position_m:
        return Reason.OUT_OF_RANGE
    if not 0.0 < m.h_accuracy_m <= s.gps_max_accuracy_m or not m.v_accuracy_m > 0.0:
        return Reason.OUT_OF_RANGE
    # A vertical accuracy beyond gps_max_accuracy_m (a browser that gives no altitude, or
    # no altitude accuracy) refuses only the vertical component: see phone_gps_observation.
    if m.speed_m_s is not None and not 0.0 <= m.speed_m_s <= s.max_speed_m_s:
        return Reason.OUT_OF_RANGE
    return None


def check_position(p_ned_m: FloatArray, s: EstimatorSettings) -> Reason | None:
    """Refusal reason of a converted NED position, or None."""
    if not _finite(p_ned_m):
        return Reason.NON_FINITE
    if _norm(p_ned_m) > s.max_abs_position_m:
        return Reason.OUT_OF_RANGE
    return None


def check_tag(m: TagDetection, s: EstimatorSettings) -> Reason | None:
    """Refusal reason of a tag detection, or None."""
    # Each array is read once into floats (one detection per camera frame; numpy calls on
    # 3-vectors were most of this check's cost).
    if not math.isfinite(m.t_s):
        return Reason.NON_FINITE
    p = _values(m.p_tag_cam_m)
    if p is None or not _all_finite(p):
        return Reason.NON_FINITE
    R = _matrix_values(m.R_ned_from_cam)
    if R is None or not all(map(math.isfinite, R)):
        return Reason.NON_FINITE
    if not _is_rotation_values(R):
        return Reason.BAD_ROTATION
    if m.sigma_m is not None and not (math.isfinite(m.sigma_m) and m.sigma_m > 0.0):
        return Reason.OUT_OF_RANGE
    px, py, pz = p[0]
    rng = math.hypot(px, py, pz)
    if pz <= 0.0 or rng > s.camera_max_range_m:
        return Reason.OUT_OF_RANGE  # behind the camera, or farther than any camera sees
    if m.lever_arm_body_m is not None:
        if m.R_ned_from_body is None or not is_rotation(m.R_ned_from_body):
            return Reason.BAD_ROTATION
        lever = _values(m.lever_arm_body_m)
        if lever is None or not _all_finite(lever):
            return Reason.NON_FINITE
    return None
