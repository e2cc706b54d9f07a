"""The guidance loop (>= 50 Hz): estimate -> attitude setpoint -> MAVSDK, fed to the watchdog.

While ``ctx.streaming`` it sends one setpoint per tick: the guidance controller's when the
mission has given a guidance mode and the filter has an estimate, else a level hover
setpoint at the current yaw (the stream PX4 needs before it accepts OFFBOARD). Each sent
setpoint feeds the setpoint watchdog and closes the latency marks of the estimate it used.
"""

from __future__ import annotations

import math

from app.frames import euler_from_R_ned_from_body, tilt_to_road_rad
from app.guidance.controller import GuidanceController
from app.logs import get_logger
from app.measurements import AttitudeSetpoint
from app.tasks.context import FlightContext, ticker
from app.vehicle.interface import VehicleError

log = get_logger("guidance")


def hover_setpoint(t_s: float, yaw_rad: float, hover_thrust: float) -> AttitudeSetpoint:
    """Level attitude at ``yaw_rad`` with the hover thrust."""
    return AttitudeSetpoint(t_s, 0.0, 0.0, yaw_rad, hover_thrust)


def vehicle_tilt_rad(ctx: FlightContext, t_s: float) -> float | None:
    """The vehicle's reported tilt now against the pad's roof (its grade from the pad's
    estimated velocity), or None when no attitude has arrived yet."""
    R = ctx.vehicle.attitude_at(t_s)
    if R is None:
        return None
    est = ctx.estimate
    return tilt_to_road_rad(R, None if est is None else est.v_a_ned_m_s)


def vehicle_yaw_rad(ctx: FlightContext, t_s: float) -> float:
    """The vehicle's yaw now (0 when no attitude has arrived yet)."""
    R = ctx.vehicle.attitude_at(t_s)
    if R is None:
        return 0.0
    return euler_from_R_ned_from_body(R)[2]


async def guidance_task(ctx: FlightContext, controller: GuidanceController) -> None:
    """Run until cancelled."""
    rate = ctx.settings.vehicle.tasks.guidance_rate_hz
    send_errors = 0
    async for now, overran in ticker(rate, ctx.clock):
        if overran:
            ctx.guidance_overruns += 1
        if not ctx.streaming:
            continue
        est, version, mode = ctx.estimate, ctx.estimate_version, ctx.guidance_mode
        if mode is not None and est is not None:
            out = controller.update(
                now,
                est,
                mode,
                ctx.tag_age_s(now),
                yaw_rad=vehicle_yaw_rad(ctx, now),
                measured_tilt_rad=vehicle_tilt_rad(ctx, now),
            )
            ctx.last_guidance = out
            sp = out.setpoint
        else:
            sp = hover_setpoint(now, vehicle_yaw_rad(ctx, now), controller.hover_thrust)
        if not all(math.isfinite(x) for x in (sp.roll_rad, sp.pitch_rad, sp.yaw_rad, sp.thrust)):
            log.error("guidance produced a non-finite setpoint; not sent", setpoint=str(sp))
            continue
        try:
            await ctx.vehicle.set_attitude(sp)
        except VehicleError as exc:
            send_errors += 1
            if send_errors in (1, 10, 100) or send_errors % 1000 == 0:
                log.error("setpoint not sent", reason=str(exc), count=send_errors)
            continue
        t_sent = ctx.clock()
        ctx.watchdog.feed(t_sent)
        R_now = ctx.vehicle.attitude_at(t_sent)
        if R_now is not None:
            roll, pitch, yaw = euler_from_R_ned_from_body(R_now)
            ctx.recorder.write(
                "vehicle/attitude", t_sent, {"roll_rad": roll, "pitch_rad": pitch, "yaw_rad": yaw}
            )
        ctx.setpoints_sent += 1
        ctx.latency.setpoint(version, t_sent)
        ctx.recorder.write(
            "setpoint",
            sp.t_s,
            {
                "roll_rad": sp.roll_rad,
                "pitch_rad": sp.pitch_rad,
                "yaw_rad": sp.yaw_rad,
                "thrust": sp.thrust,
                "mode": None if mode is None else str(mode),
                "law": None if ctx.last_guidance is None else str(ctx.last_guidance.law),
            },
            t_sent,
        )
