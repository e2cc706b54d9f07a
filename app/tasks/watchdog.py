"""Our own setpoint watchdog (MAVSDK re-sends the last setpoint for ever, so PX4 never
sees our stalls).

:class:`SetpointWatchdog` is the pure decision: fed by the guidance loop at each setpoint,
checked with the time as an argument. :class:`WatchdogThread` runs it on its own thread
with its own event loop, so that it still commands Hold when the main event loop itself
is blocked, not only when the guidance task stalls.

What it guards against is the stall PX4 cannot see: our loop silent while MAVSDK's own
thread keeps re-sending the last setpoint. It therefore counts the silence it *observed*
while it was itself running: if the whole process was frozen (the watchdog's own checks
late too, e.g. the OS did not schedule us), MAVSDK's re-sending was frozen as well and
PX4's offboard-loss failsafe (COM_OF_LOSS_T) sees that gap; only ``max_check_gap_s`` of
each late check counts.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from app.logs import get_logger

log = get_logger("watchdog")


@dataclass(frozen=True, slots=True)
class StallReport:
    """Why the watchdog tripped."""

    t_s: float
    silent_s: float
    limit_s: float


class SetpointWatchdog:
    """Trips once when no setpoint was sent for longer than ``stall_s`` while armed.

    Thread-safe for one feeder and one checker: the fields are plain floats and bools
    written atomically by CPython, and the trip is decided under a lock.
    """

    def __init__(self, stall_s: float, max_check_gap_s: float | None = None) -> None:
        self.stall_s = stall_s
        self.max_check_gap_s = stall_s / 2.0 if max_check_gap_s is None else max_check_gap_s
        self._armed = False
        self._last_feed_t_s = 0.0
        self._last_check_t_s: float | None = None
        self._observed_s = 0.0
        self._lock = threading.Lock()
        self.report: StallReport | None = None
        self.late_checks = 0

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def tripped(self) -> bool:
        return self.report is not None

    def arm(self, t_s: float) -> None:
        """Start supervising (we are in control of the vehicle from ``t_s``)."""
        with self._lock:
            self._last_feed_t_s = t_s
            self._last_check_t_s = t_s
            self._observed_s = 0.0
            self._armed = True

    def disarm(self) -> None:
        """Stop supervising (we handed control to PX4 or cut the motors)."""
        with self._lock:
            self._armed = False

    def feed(self, t_s: float) -> None:
        """A setpoint was sent at ``t_s``."""
        self._last_feed_t_s = t_s

    def check(self, t_s: float) -> StallReport | None:
        """The report when this check trips the watchdog (once), else None.

        The observed silence grows by the time since the previous check (at most
        ``max_check_gap_s``: a late check means we were frozen too) and restarts at each
        setpoint.
        """
        with self._lock:
            if not self._armed or self.report is not None:
                return None
            prev = self._last_check_t_s if self._last_check_t_s is not None else t_s
            self._last_check_t_s = t_s
            step = t_s - prev
            if step > self.max_check_gap_s:
                self.late_checks += 1
                step = self.max_check_gap_s
            if self._last_feed_t_s > prev:
                # Fed since the previous check: the silence started at that setpoint.
                self._observed_s = min(t_s - self._last_feed_t_s, step)
            else:
                self._observed_s += step
            if self._observed_s <= self.stall_s:
                return None
            silent = t_s - self._last_feed_t_s
            self.report = StallReport(t_s=t_s, silent_s=silent, limit_s=self.stall_s)
            self._armed = False
            return self.report

    def reset(self) -> None:
        """Forget a trip (a new supervised period starts with :meth:`arm`)."""
        with self._lock:
            self.report = None


class WatchdogThread:
    """Checks a :class:`SetpointWatchdog` every ``period_s`` on a thread of its own.

    On a trip it runs ``on_trip`` (a coroutine function, e.g. the vehicle's Hold) in the
    thread's own event loop, so a blocked main loop cannot stop it.
    """

    def __init__(
        self,
        watchdog: SetpointWatchdog,
        clock: Callable[[], float],
        on_trip: Callable[[StallReport], Awaitable[None]],
        period_s: float | None = None,
        action_timeout_s: float = 5.0,
    ) -> None:
        self.watchdog = watchdog
        self.clock = clock
        self.on_trip = on_trip
        self.period_s = period_s if period_s is not None else watchdog.stall_s / 4.0
        self.action_timeout_s = action_timeout_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="setpoint-watchdog", daemon=True)
        self.action_error: str | None = None
        self.action_done = threading.Event()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=self.action_timeout_s + 1.0)

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            report = self.watchdog.check(self.clock())
            if report is None:
                continue
            log.error(
                "guidance stalled: commanding Hold",
                silent_ms=round(report.silent_s * 1000),
                limit_ms=round(report.limit_s * 1000),
            )
            try:
                asyncio.run(asyncio.wait_for(self.on_trip(report), self.action_timeout_s))
            except Exception as exc:  # report and keep watching; never kill the thread
                self.action_error = f"{type(exc).__name__}: {exc}"
                log.error("watchdog Hold failed", reason=self.action_error)
            self.action_done.set()
