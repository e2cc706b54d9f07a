"""The real-time loop: the world stepped at a fixed physics rate, paced by the wall clock.

Each pass reads the MAVLink links, advances the vehicle (and every :class:`WorldPart`) by
as many fixed steps as the wall clock asks for, and sends the telemetry that is due. If
the machine cannot keep up by more than ``max_lag_s``, simulated time is dropped (the
world slows down) rather than raced through in a burst. Between steps the loop sleeps in
``select`` on the link sockets, so commands are answered as they arrive.
"""

from __future__ import annotations

import selectors
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from types import TracebackType

from app.airframe import AirframeSettings
from sim.autopilot.config import AutopilotSettings
from sim.autopilot.gimbal import GimbalAttitude
from sim.autopilot.hooks import Environment, NavModel, WorldPart
from sim.autopilot.mavlink_vehicle import SitlVehicle, VehicleSnapshot, log_event

MAX_STEPS_PER_PASS = 50


@dataclass(frozen=True, slots=True)
class RunnerStats:
    """How the loop kept up: steps run, passes, simulated time dropped, worst lag."""

    steps: int
    passes: int
    dropped_s: float
    max_lag_s: float
    sim_t_s: float
    wall_s: float


class SitlRunner:
    """Runs a :class:`SitlVehicle` and world parts in real time, in a background thread.

    Use as a context manager (``with SitlRunner(...) as sitl:``) or call :meth:`start` and
    :meth:`stop`. Read the world from other threads with :meth:`snapshot`,
    :meth:`gimbal_attitude` or inside ``with sitl.lock:``.
    """

    def __init__(
        self,
        settings: AutopilotSettings,
        airframe: AirframeSettings,
        *,
        parts: Iterable[WorldPart] = (),
        environment: Environment | None = None,
        nav_model: NavModel | None = None,
    ) -> None:
        self.settings = settings
        self.vehicle = SitlVehicle(
            settings,
            airframe,
            environment=environment,
            nav_model=nav_model,
            unix_at_boot_s=time.time(),
        )
        self.parts: list[WorldPart] = list(parts)
        self.lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._steps = 0
        self._passes = 0
        self._dropped_s = 0.0
        self._max_lag_s = 0.0
        self._wall0 = 0.0

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> SitlRunner:
        """Open the links and start the loop thread."""
        if self._thread is not None:
            return self
        self.vehicle.open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sitl-world", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop and close the links (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.vehicle.close()
        if self._error is not None:
            err, self._error = self._error, None
            raise RuntimeError("the SITL loop failed") from err

    def __enter__(self) -> SitlRunner:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- reading the world -----------------------------------------------------------------
    def snapshot(self) -> VehicleSnapshot:
        with self.lock:
            return self.vehicle.snapshot()

    def gimbal_attitude(self) -> GimbalAttitude:
        """The simulated gimbal's orientation now (for the camera renderer)."""
        with self.lock:
            return self.vehicle.gimbal.attitude()

    def stats(self) -> RunnerStats:
        with self.lock:
            return RunnerStats(
                self._steps,
                self._passes,
                self._dropped_s,
                self._max_lag_s,
                self.vehicle.t_s,
                time.monotonic() - self._wall0 if self._wall0 else 0.0,
            )

    # -- the loop --------------------------------------------------------------------------
    def step_once(self, dt_s: float) -> None:
        """One physics step of the vehicle and every world part (call with the lock held)."""
        v = self.vehicle
        v.step(dt_s)
        if self.parts:
            truth = v.truth()
            for part in self.parts:
                part.step(v.t_s, dt_s, truth)
        self._steps += 1

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # surfaced by stop(); the thread must not die silently
            log_event("error", "sitl loop crashed", error=repr(exc))
            self._error = exc

    def _loop(self) -> None:
        s = self.settings
        v = self.vehicle
        dt = 1.0 / s.physics_rate_hz
        rtf = s.realtime_factor
        sel = selectors.DefaultSelector()
        for link in v.links:
            sel.register(link.sock, selectors.EVENT_READ)
        self._wall0 = time.monotonic()
        sim0 = v.t_s
        try:
            while not self._stop.is_set():
                with self.lock:
                    self._passes += 1
                    v.receive()
                    target = sim0 + (time.monotonic() - self._wall0) * rtf - self._dropped_s
                    n = 0
                    while v.t_s + dt <= target + 1e-9 and n < MAX_STEPS_PER_PASS:
                        self.step_once(dt)
                        n += 1
                    lag = target - v.t_s
                    self._max_lag_s = max(self._max_lag_s, lag)
                    if lag > s.max_lag_s:
                        self._dropped_s += lag - dt
                    v.send_telemetry()
                    next_wall = self._wall0 + (v.t_s + dt - sim0 + self._dropped_s) / rtf
                if v.links:
                    sel.select(max(0.0, next_wall - time.monotonic()))
                else:
                    self._stop.wait(max(0.0, next_wall - time.monotonic()))
        finally:
            sel.close()
