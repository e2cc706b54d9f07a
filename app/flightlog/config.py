"""Flight-log settings."""

from __future__ import annotations

from pydantic import Field

from app.settings_base import Section


class FlightLogSettings(Section):
    """Where and how the flight log is written."""

    enabled: bool = Field(True, description="Write a flight log for every run.")
    flush_interval_s: float = Field(
        0.5,
        gt=0.0,
        le=1.0,
        description="Buffered records reach the disk at least this often [s]; a crash loses "
        "at most this much.",
    )
    max_file_mb: float = Field(
        200.0, gt=0.1, le=100_000.0, description="Start a new part file beyond this size [MB]."
    )
    keep_files: int = Field(
        50, ge=1, le=100_000, description="Keep at most this many log files; oldest deleted."
    )
    min_free_mb: float = Field(
        200.0,
        ge=0.0,
        description="Stop logging (with a warning, never stopping the flight) when the disk "
        "has less free space than this [MB].",
    )
