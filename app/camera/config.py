"""Camera settings."""

from __future__ import annotations

from pydantic import Field

from app.settings_base import Section


class CameraSettings(Section):
    """Gimbal and bottom camera sources and the landing pad's tag layout."""

    tag_family: str = Field("tag36h11", description="AprilTag family on the pad.")
    tag_size_m: float = Field(0.30, gt=0.01, le=5.0, description="Tag edge length [m].")
