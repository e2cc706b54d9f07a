"""Guidance, control and mission settings (paper §4)."""

from __future__ import annotations

from pydantic import Field

from app.settings_base import Section


class GuidanceSettings(Section):
    """PN approach, PID terminal controller, switching and vertical control."""

    pn_lambda: float = Field(3.0, gt=0.0, le=20.0, description="PN gain lambda [-].")
    switch_distance_m: float = Field(
        6.0, gt=0.5, le=100.0, description="PN -> PID switch distance [m] (paper: 6)."
    )
    switch_back_distance_m: float = Field(
        8.0, gt=0.5, le=200.0, description="PID -> PN switch-back distance (hysteresis) [m]."
    )
    approach_altitude_m: float = Field(
        10.0, gt=1.0, le=120.0, description="Approach height above the pad [m]."
    )
    tracking_height_m: float = Field(
        3.0, gt=0.5, le=30.0, description="Height above the pad while stabilising [m]."
    )
    descent_rate_m_s: float = Field(
        0.6, gt=0.05, le=3.0, description="Constant descent speed [m/s]."
    )
    cut_height_m: float = Field(
        0.2, ge=0.0, le=2.0, description="Height above the pad at which motors are cut [m]."
    )


class MissionSettings(Section):
    """Mission state machine thresholds and timeouts."""

    takeoff_altitude_m: float = Field(10.0, gt=1.0, le=120.0, description="Take-off height [m].")
    tag_recent_s: float = Field(
        0.5, gt=0.0, le=10.0, description="A visual fix younger than this is 'recent' [s]."
    )
