"""The application's failsafe monitors: pure decisions on plain inputs, time as an argument.

They turn raw signals into the mission machine's inputs (app/mission.py decides what to
do; docs/flight.md, "Failsafes", lists every failsafe with its settings):

* :class:`ConsistencyMonitor` - a source's innovation tests failing persistently
  -> ``estimator_healthy = False`` -> the machine aborts (climb away, then hold).
* :class:`LinkMonitor` - no telemetry for ``link_lost_s`` or MAVSDK's disconnect
  -> ``link_ok = False`` -> the machine stops commanding and PX4's failsafe acts.

The setpoint watchdog is app/tasks/watchdog.py; phone silence and tag loss are judged by
the machine itself from the ages the mission task gives it.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from enum import StrEnum

from app.vehicle.config import FailsafeSettings


class Failsafe(StrEnum):
    """What a failsafe reports."""

    INCONSISTENT = "estimator_inconsistent"
    LINK_LOST = "link_lost"
    LINK_BACK = "link_back"


@dataclass(frozen=True, slots=True)
class FailsafeEvent:
    """One failsafe decision, with a plain-language reason for the operator."""

    t_s: float
    kind: Failsafe
    reason: str


class ConsistencyMonitor:
    """Counts each source's fused and rejected updates over a sliding window."""

    def __init__(self, s: FailsafeSettings) -> None:
        self.s = s
        self._hist: dict[str, deque[tuple[float, bool]]] = {}
        # Rejected updates now in each source's window: a running count (kept as updates
        # enter and leave the window) instead of a sum over the window on every check.
        self._rejected: dict[str, int] = {}
        self.tripped = False

    def record(self, t_s: float, source: str, rejected: bool) -> None:
        q = self._hist.get(source)
        if q is None:
            q = self._hist[source] = deque()
            self._rejected[source] = 0
        rejected = bool(rejected)
        q.append((t_s, rejected))
        if rejected:
            self._rejected[source] += 1

    def fraction_rejected(self, t_s: float, source: str) -> tuple[int, float]:
        """(updates in the window, fraction of them rejected) for ``source``."""
        q = self._hist.get(source)
        if not q:
            return 0, 0.0
        start = t_s - self.s.inconsistency_window_s
        dropped = 0
        while q and q[0][0] < start:
            dropped += q.popleft()[1]
        rejected = self._rejected[source] - dropped
        self._rejected[source] = rejected
        n = len(q)
        return n, (rejected / n if n else 0.0)

    def update(self, t_s: float) -> FailsafeEvent | None:
        if self.tripped:
            return None
        for source in list(self._hist):
            n, frac = self.fraction_rejected(t_s, source)
            if (
                n >= self.s.inconsistency_min_updates
                and frac >= self.s.inconsistency_reject_fraction
            ):
                self.tripped = True
                return FailsafeEvent(
                    t_s,
                    Failsafe.INCONSISTENT,
                    f"estimator inconsistent: {frac:.0%} of {n} {source} updates rejected in "
                    f"{self.s.inconsistency_window_s:g} s",
                )
        return None


class LinkMonitor:
    """Link lost when no telemetry for ``link_lost_s`` or MAVSDK reports a disconnect."""

    def __init__(self, s: FailsafeSettings) -> None:
        self.s = s
        self.lost = False

    def update(
        self, t_s: float, last_telemetry_t_s: float | None, connected: bool
    ) -> FailsafeEvent | None:
        silent = float("inf") if last_telemetry_t_s is None else t_s - last_telemetry_t_s
        lost = (not connected) or silent > self.s.link_lost_s
        if lost and not self.lost:
            self.lost = True
            why = (
                "MAVSDK reports the vehicle disconnected"
                if not connected
                else (f"no telemetry for {silent:.1f} s")
            )
            return FailsafeEvent(
                t_s, Failsafe.LINK_LOST, f"MAVLink link lost ({why}): PX4's failsafe takes over"
            )
        if not lost and self.lost:
            self.lost = False
            return FailsafeEvent(t_s, Failsafe.LINK_BACK, "MAVLink link back")
        return None
