"""Estimator settings (paper §3)."""

from __future__ import annotations

from pydantic import Field

from app.settings_base import Section


class EstimatorSettings(Section):
    """Kalman filter tuning. Standard deviations are 1-sigma, per axis."""

    rate_hz: float = Field(
        100.0, gt=1.0, le=1000.0, description="Prediction rate [Hz] (paper: 100)."
    )
    q_w_drone: float = Field(
        4.0, gt=0.0, le=1e4, description="PSD of the drone's jerk noise q_w_m [m^2/s^5]."
    )
    q_w_pad: float = Field(
        1.0, gt=0.0, le=1e4, description="PSD of the pad's jerk noise q_w_a [m^2/s^5]."
    )
    ins_sigma_p_m: float = Field(0.05, gt=0.0, description="INS position sigma [m].")
    ins_sigma_v_approach_m_s: float = Field(
        0.1, gt=0.0, description="INS velocity sigma in approach [m/s] (paper: 0.1)."
    )
    ins_sigma_v_landing_m_s: float = Field(
        10.0, gt=0.0, description="INS velocity sigma in the landing phase [m/s] (paper: 10)."
    )
    ins_sigma_a_m_s2: float = Field(0.3, gt=0.0, description="INS acceleration sigma [m/s^2].")
    gps_min_speed_m_s: float = Field(
        2.5, ge=0.0, description="Below this speed the phone's velocity is not fused [m/s]."
    )
    phone_imu_sigma_m_s2: float = Field(
        0.6, gt=0.0, description="Phone IMU acceleration sigma [m/s^2] (paper: 0.6)."
    )
    camera_sigma_m: float = Field(
        0.2, gt=0.0, description="Tag relative-position sigma [m] (paper: 0.2)."
    )
    history_s: float = Field(
        2.5, ge=0.0, le=30.0, description="History kept to fuse late measurements [s]."
    )
