"""Phone link settings."""

from __future__ import annotations

from pydantic import Field

from app.settings_base import Section


class PhoneLinkSettings(Section):
    """Where the car-side phone sends its GPS and IMU."""

    host: str = Field("0.0.0.0", description="Address the phone endpoint listens on.")
    https_port: int = Field(8443, ge=1, le=65535, description="HTTPS/WebSocket port.")
    udp_port: int = Field(14600, ge=1, le=65535, description="UDP JSON port for native senders.")
    silence_timeout_s: float = Field(
        3.0, gt=0.0, le=60.0, description="The phone is 'silent' after this long [s]."
    )
