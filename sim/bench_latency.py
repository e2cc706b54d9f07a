"""``rooflander bench latency``: the running application's latencies and CPU use.

One demo flight (sim/demo.py: the flight app over MAVSDK against the bundled autopilot,
the world in its own process) measures, inside the application:

* **measurement-to-setpoint**: from a measurement's arrival in the process to the first
  attitude setpoint handed to MAVSDK that was computed from an estimate including it;
* **frame-to-setpoint**: from a camera frame's exposure (the detection's ``t_s``, which
  includes the simulated detection time, 40-50 ms) to that setpoint, and
  **detection-to-setpoint** from the detection's arrival in the process;
* **CPU**: the application process's user + system time over the flight's wall time
  (the world process is measured apart).

The anchor is the synchronous floor on the same input, in the same process: every
measurement the application fused, in the same order, fused and predicted by a fresh
estimator with the guidance tick computed at once (no queue, no tickers, no MAVSDK). Its
final estimate must equal the live one (``agree``). ``ratio`` = ours p50 / anchor p50: how
much of the latency is the tasks' scheduling rather than the arithmetic.
"""

from __future__ import annotations

import asyncio
import resource
import time
from typing import Any

import numpy as np

from app.config import Settings
from app.estimator.filter import RelativeEstimator
from app.frames import GeodeticOrigin
from app.guidance.controller import GuidanceController, GuidanceMode
from app.measurements import FlightPhase, Measurement, TagDetection
from sim.demo import demo_scenario, run_demo


def _pct_ms(samples: list[float]) -> dict[str, float | int | None]:
    if not samples:
        return {"p50": None, "p95": None, "p99": None, "n": 0}
    q = np.percentile(np.asarray(samples) * 1000.0, [50.0, 95.0, 99.0])
    return {
        "p50": round(float(q[0]), 3),
        "p95": round(float(q[1]), 3),
        "p99": round(float(q[2]), 3),
        "n": len(samples),
    }


def synchronous_floor(
    settings: Settings,
    origin: GeodeticOrigin,
    measurements: list[tuple[FlightPhase, Measurement]],
) -> tuple[list[float], list[float], RelativeEstimator]:
    """Per-measurement compute time of fuse + predict + guidance tick, done inline.

    Returns (all measurements' latencies, camera frames' latencies, the estimator).
    """
    est = RelativeEstimator(settings.estimator, origin)
    guidance = GuidanceController(settings.guidance, settings.airframe)
    lat_all: list[float] = []
    lat_frame: list[float] = []
    clock = time.perf_counter
    for phase, m in measurements:
        t0 = clock()
        if phase is not est.phase:
            est.set_phase(phase)
        est.fuse(m)
        if est.initialized:
            t = m.t_arrival_s if m.t_arrival_s is not None else m.t_s
            est.predict(max(t, est.t_s or t))
            guidance.update(t, est.estimate(), GuidanceMode.TRACK, 0.0)
        dt = clock() - t0
        (lat_frame if isinstance(m, TagDetection) else lat_all).append(dt)
    return lat_all, lat_frame, est


async def _fly(
    settings: Settings, seed: int, speed_kmh: float
) -> tuple[Any, list[tuple[FlightPhase, Measurement]], dict[str, float]]:
    sc = demo_scenario("straight-50kmh", speed_kmh)
    tap: list[tuple[FlightPhase, Measurement]] = []
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    w0 = time.monotonic()
    result = await run_demo(settings, sc, seed, install_signal_handlers=False, measurement_tap=tap)
    wall = time.monotonic() - w0
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = {
        "wall_s": wall,
        "app_cpu_s": (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime),
        "world_cpu_s": (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime),
    }
    return result, tap, cpu


def run_latency_bench(settings: Settings, seed: int = 0, speed_kmh: float = 50.0) -> dict[str, Any]:
    """Fly one demo and return the benchmark's JSON fields."""
    result, tap, cpu = asyncio.run(_fly(settings, seed, speed_kmh))
    report = result.report
    assert report is not None
    origin = _origin_of(result)
    lat_all, lat_frame, est = synchronous_floor(settings, origin, tap)
    live = report.final_estimate
    agree = False
    if live is not None and est.initialized:
        est.predict(live.t_s)
        replay = est.estimate()
        scale = max(1.0, float(np.max(np.abs(live.x))))
        agree = bool(np.max(np.abs(replay.x - live.x)) <= 1e-6 * scale)
    ours_meas = _pct_ms(report.latency_measurement_s)
    ours_frame = _pct_ms(report.latency_frame_s)
    ours_det = _pct_ms(report.latency_detection_s)
    anchor_meas = _pct_ms(lat_all)
    anchor_frame = _pct_ms(lat_frame)
    ratio = None
    if ours_meas["p50"] and anchor_meas["p50"]:
        ratio = round(float(ours_meas["p50"]) / float(anchor_meas["p50"]), 2)
    wall = cpu["wall_s"]
    return {
        "bench": "latency",
        "scenario": result.scenario,
        "seed": seed,
        "outcome": result.outcome,
        "reason": result.reason,
        "measurement_to_setpoint_ms": ours_meas,
        "frame_to_setpoint_ms": ours_frame,
        "detection_to_setpoint_ms": ours_det,
        "anchor": "synchronous fuse+predict+guidance on the same measurements",
        "anchor_measurement_ms": anchor_meas,
        "anchor_frame_ms": anchor_frame,
        "ratio": ratio,
        "app_cpu_percent": round(100.0 * cpu["app_cpu_s"] / wall, 1),
        "world_cpu_percent": round(100.0 * cpu["world_cpu_s"] / wall, 1),
        "wall_s": round(wall, 1),
        "setpoints_sent": report.setpoints_sent,
        "guidance_overruns": report.guidance_overruns,
        "agree": agree,
    }


def _origin_of(result: Any) -> GeodeticOrigin:
    report = result.report
    assert report is not None and report.origin is not None
    return report.origin
