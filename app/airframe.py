"""Airframe description shared by guidance (drag model) and the simulator."""

from __future__ import annotations

from pydantic import Field

from app.settings_base import Section


class AirframeSettings(Section):
    """Physical parameters of the multirotor (DESIGN.md, 'airframe': DJI M100 class)."""

    name: str = Field("m100", description="Free-form airframe name, shown in logs.")
    mass_kg: float = Field(2.8, gt=0.1, le=50.0, description="Take-off mass [kg].")
    drag_kd_kg_per_m: float = Field(
        0.045,
        ge=0.0,
        le=5.0,
        description=(
            "Quadratic drag coefficient k_d [kg/m]: F_D = -k_d v|v| per axis (paper §4). "
            "0.045 gives about 18 deg of pitch in steady flight at 14 m/s for 2.8 kg."
        ),
    )
    max_tilt_deg: float = Field(35.0, gt=1.0, le=70.0, description="Maximum tilt [deg].")
    max_speed_m_s: float = Field(22.0, gt=0.0, le=80.0, description="Maximum speed [m/s].")
    thrust_to_weight: float = Field(
        2.0, gt=1.05, le=10.0, description="Maximum thrust over weight [-]."
    )
    hover_thrust: float = Field(
        0.5,
        gt=0.05,
        lt=0.95,
        description="Collective thrust (0..1) that holds hover; refined online in flight.",
    )
    attitude_time_constant_s: float = Field(
        0.25, gt=0.0, le=2.0, description="First-order attitude response time constant [s]."
    )
    max_body_rate_deg_s: float = Field(
        220.0, gt=1.0, le=2000.0, description="Roll/pitch rate limit [deg/s]."
    )
