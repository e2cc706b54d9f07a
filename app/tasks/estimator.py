"""The filter ticker (100 Hz): fuse what arrived, predict to now, publish the estimate.

The estimator is pure core code (app/estimator); this task is its only caller in flight.
Each fusion status feeds the consistency monitor (persistent innovation-test failures
abort the mission) and the latency marks (measurement-to-setpoint, frame-to-setpoint).
"""

from __future__ import annotations

import asyncio
from typing import Protocol

from app.estimator.state import Estimate
from app.estimator.status import FusionStatus, Reason
from app.logs import get_logger
from app.measurements import FlightPhase, Measurement, TagDetection
from app.tasks.context import FlightContext, ticker
from app.tasks.failsafe import ConsistencyMonitor

log = get_logger("estimator")


class EstimatorLike(Protocol):
    """What the ticker needs from app.estimator's RelativeEstimator."""

    @property
    def initialized(self) -> bool: ...

    def predict(self, t_s: float) -> None: ...

    def fuse(self, m: Measurement) -> FusionStatus: ...

    def set_phase(self, phase: FlightPhase) -> None: ...

    def estimate(self) -> Estimate: ...


INCONSISTENT_REASONS = frozenset({Reason.INNOVATION_GATE, Reason.NUMERICAL, Reason.RESET})
"""Fusion outcomes that mean the filter and a sensor disagree: refused by the innovation
gate, numerically refused, or fused only after the filter forgot its states (a reset)."""


def inconsistent(status: FusionStatus) -> bool:
    """True when this status counts against the filter's consistency."""
    return status.reason in INCONSISTENT_REASONS


async def estimator_task(
    ctx: FlightContext, estimator: EstimatorLike, consistency: ConsistencyMonitor
) -> None:
    """Run until cancelled."""
    s = ctx.settings
    phase = ctx.flight_phase
    estimator.set_phase(phase)
    queue: asyncio.Queue[Measurement] = ctx.measurements
    slow_s = ctx.settings.vehicle.tasks.slow_fusion_warn_s
    async for now, _ in ticker(s.estimator.rate_hz, ctx.clock):
        if ctx.flight_phase is not phase:
            phase = ctx.flight_phase
            estimator.set_phase(phase)
        version = ctx.estimate_version + 1
        while not queue.empty():
            m = queue.get_nowait()
            if ctx.measurement_tap is not None:
                ctx.measurement_tap.append((phase, m))
            t_fuse = ctx.clock()
            status = estimator.fuse(m)
            took_s = ctx.clock() - t_fuse
            kind = status.kind.value
            if took_s > slow_s:
                ctx.slow_fusions += 1
                log.warning(
                    "slow fusion blocked the event loop",
                    kind=kind,
                    reason=status.reason.value,
                    lag_s=round(status.lag_s, 3),
                    took_ms=round(took_s * 1000.0, 1),
                )
            counts = ctx.fusion_counts.setdefault(kind, [0, 0])
            counts[0 if status.fused else 1] += 1
            if estimator.initialized:
                consistency.record(now, kind, inconsistent(status))
            # The tag counts as seen only when the filter accepted the detection.
            last_tag = ctx.last_tag_t_s
            if (
                status.fused
                and isinstance(m, TagDetection)
                and (last_tag is None or m.t_s > last_tag)
            ):
                ctx.last_tag_t_s = m.t_s
            if status.fused and ctx.streaming:
                t_arrival = m.t_arrival_s if m.t_arrival_s is not None else m.t_s
                ctx.latency.fused(version, isinstance(m, TagDetection), m.t_s, t_arrival)
        if not estimator.initialized:
            continue
        estimator.predict(now)
        est = estimator.estimate()
        ctx.estimate = est
        ctx.estimate_version = version
        if not ctx.estimator_initialized:
            ctx.estimator_initialized = True
            ctx.event("estimator", "estimator initialised")
