"""Vehicle link settings (MAVSDK connection to PX4)."""

from __future__ import annotations

from pydantic import Field

from app.settings_base import Section


class VehicleSettings(Section):
    """How to reach the flight controller."""

    connection_url: str = Field(
        "udpin://127.0.0.1:14540",
        description="MAVSDK connection URL: udpin://HOST:PORT, serial:///dev/ttyACM0:921600 ...",
    )
    connect_timeout_s: float = Field(
        15.0, gt=0.0, le=300.0, description="Give up connecting after this long [s]."
    )
