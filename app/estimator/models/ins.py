"""Drone INS: position, velocity and gravity-compensated acceleration in NED (paper eq. 4).

z = [p_m, v_m, a_m], H = [I9 0]. The velocity sigma is 0.1 m/s in approach and 10 m/s in
the landing phase: over the car, optical flow measures the car, not the ground.
"""

from __future__ import annotations

import numpy as np

from app.estimator.config import EstimatorSettings
from app.estimator.models import ModelOutput, model_output
from app.estimator.observation import MeasurementKind, Observation, Row, full3
from app.estimator.process import BLK_A_M, BLK_P_M, BLK_V_M
from app.frames import FloatArray
from app.measurements import FlightPhase, InsMeasurement

H_P_M = ((BLK_P_M, 1.0),)
H_V_M = ((BLK_V_M, 1.0),)
H_A_M = ((BLK_A_M, 1.0),)


def ins_sigma_v_m_s(settings: EstimatorSettings, phase: FlightPhase) -> float:
    """INS velocity sigma for the flight phase (paper §3.2)."""
    if phase is FlightPhase.LANDING:
        return settings.ins_sigma_v_landing_m_s
    return settings.ins_sigma_v_approach_m_s


def ins_observation(
    m: InsMeasurement, settings: EstimatorSettings, phase: FlightPhase
) -> Observation:
    """Rows p_m, v_m, a_m with the settings' sigmas (velocity by phase)."""
    sv = ins_sigma_v_m_s(settings, phase)
    return Observation(
        MeasurementKind.INS,
        m.t_s,
        (
            Row(H_P_M, np.asarray(m.p_ned_m, float), full3(settings.ins_sigma_p_m**2)),
            Row(H_V_M, np.asarray(m.v_ned_m_s, float), full3(sv * sv)),
            Row(H_A_M, np.asarray(m.a_ned_m_s2, float), full3(settings.ins_sigma_a_m_s2**2)),
        ),
    )


def ins_model(
    x: FloatArray,
    P: FloatArray,
    m: InsMeasurement,
    settings: EstimatorSettings,
    phase: FlightPhase,
) -> ModelOutput:
    """Innovation, S, H = [I9 0], R of an INS measurement against x (n,), P (n, n)."""
    return model_output(ins_observation(m, settings, phase), x, P)
