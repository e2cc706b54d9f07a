"""Phone IMU: the pad's acceleration in NED (paper §3.2): z = a_a, H = [0 I3], sigma 0.6.

With the IMU bias states the row is a_a + c (c: the phone accelerometer's slowly varying
bias in NED, not in the paper); without them the c column is dropped and it is the paper's.
"""

from __future__ import annotations

import numpy as np

from app.estimator.config import EstimatorSettings
from app.estimator.models import ModelOutput, model_output
from app.estimator.observation import MeasurementKind, Observation, Row, full3
from app.estimator.process import BLK_A_A, BLK_C
from app.frames import FloatArray
from app.measurements import PhoneImuSample

H_A_A = ((BLK_A_A, 1.0),)
H_A_A_BIAS = ((BLK_A_A, 1.0), (BLK_C, 1.0))


def phone_imu_observation(m: PhoneImuSample, settings: EstimatorSettings) -> Observation:
    """One row a_a (+ c) with variance phone_imu_sigma^2 per axis."""
    var = full3(settings.phone_imu_sigma_m_s2**2)
    return Observation(
        MeasurementKind.PHONE_IMU, m.t_s, (Row(H_A_A_BIAS, np.asarray(m.a_ned_m_s2, float), var),)
    )


def phone_imu_model(
    x: FloatArray, P: FloatArray, m: PhoneImuSample, settings: EstimatorSettings
) -> ModelOutput:
    """Innovation, S, H, R of a phone IMU sample against x (n,), P (n, n)."""
    return model_output(phone_imu_observation(m, settings), x, P)
