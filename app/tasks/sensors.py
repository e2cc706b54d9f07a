"""Sensor tasks: vehicle telemetry, the phone link and the cameras, each into the filter.

Each task owns one source and turns what it delivers into typed measurements on the
filter's queue (FlightContext.push), and keeps the freshness fields the mission and the
preflight checks read. Sources are small protocols so tests can feed made-up data.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from app.logs import get_logger
from app.measurements import (
    CameraId,
    InsMeasurement,
    Measurement,
    PhoneGpsFix,
    TagDetection,
)
from app.tasks.context import FlightContext

log = get_logger("sensors")


class DetectionSource(Protocol):
    """Delivers tag detections and reports every processed frame (with or without a tag)."""

    async def run(
        self,
        on_detection: Callable[[TagDetection], None],
        on_frame: Callable[[CameraId, float], None] | None = None,
    ) -> None: ...


class PhoneSource(Protocol):
    """Delivers the car phone's GPS fixes and IMU samples, on the vehicle clock."""

    async def run(self, on_measurement: Callable[[Measurement], None]) -> None: ...


async def vehicle_telemetry_task(ctx: FlightContext) -> None:
    """INS from PX4 into the filter; the vehicle status is kept by the link itself."""

    def on_ins(m: InsMeasurement) -> None:
        ctx.last_ins = m
        ctx.push(m)
        ctx.recorder.write(
            "ins",
            m.t_s,
            {"p_ned_m": m.p_ned_m, "v_ned_m_s": m.v_ned_m_s, "a_ned_m_s2": m.a_ned_m_s2},
            m.t_arrival_s,
        )

    await ctx.vehicle.run_telemetry(on_ins)


async def phone_task(ctx: FlightContext, source: PhoneSource) -> None:
    """Phone fixes and IMU samples into the filter; keeps the phone's freshness."""

    def on_measurement(m: Measurement) -> None:
        ctx.last_phone_t_s = ctx.clock()
        if isinstance(m, PhoneGpsFix):
            ctx.last_gps_fix = m
            ctx.recorder.write(
                "phone_gps",
                m.t_s,
                {
                    "lat_deg": m.lat_deg,
                    "lon_deg": m.lon_deg,
                    "alt_m": m.alt_m,
                    "h_accuracy_m": m.h_accuracy_m,
                    "speed_m_s": m.speed_m_s,
                    "heading_rad": m.heading_rad,
                },
                m.t_arrival_s,
            )
        ctx.push(m)

    await source.run(on_measurement)


async def camera_task(ctx: FlightContext, source: DetectionSource) -> None:
    """Tag detections into the filter; frame times per camera for the preflight check.

    Image work (capture, detection) belongs to the source and runs in its own thread or
    executor; this task only forwards typed results.
    """

    def on_frame(camera: CameraId, t_s: float) -> None:
        ctx.last_frame_t_s[camera] = ctx.clock()

    def on_detection(det: TagDetection) -> None:
        ctx.push(det)
        ctx.recorder.write(
            "tag",
            det.t_s,
            {"camera": det.camera.value, "p_tag_cam_m": det.p_tag_cam_m, "sigma_m": det.sigma_m},
            det.t_arrival_s,
        )

    await source.run(on_detection, on_frame)
