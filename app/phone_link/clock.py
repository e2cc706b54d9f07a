"""Phone-to-vehicle clock mapping from ping/pong exchanges (NTP's clock filter, simplified).

A ping leaves the phone at t1 (phone clock), reaches the drone at t2 (vehicle clock), and
the pong is back on the phone at t4. With a symmetric path the offset is

    offset = t2 - (t1 + t4) / 2,   vehicle time = phone time + offset,

wrong by at most half the round trip t4 - t1. Of the recent samples, the one with the
shortest round trip, counting its age against it (clocks drift), is the best; its offset
is used and its half round trip is the bound. Pure: no clock is read here.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class ClockSample:
    """One finished ping: round trip [s] and offset vehicle minus phone [s]."""

    rtt_s: float
    offset_s: float
    t_vehicle_s: float


class ClockSync:
    """Offset and latency between one sender's monotonic clock and the vehicle's."""

    def __init__(self, window: int, max_rtt_s: float, drift_allowance: float = 1e-4) -> None:
        self.max_rtt_s = max_rtt_s
        self.drift_allowance = drift_allowance
        self._samples: deque[ClockSample] = deque(maxlen=window)
        self._best: ClockSample | None = None

    def add(self, t1_phone_s: float, t2_vehicle_s: float, t4_phone_s: float) -> bool:
        """Add a finished ping; False (ignored) if the round trip is negative or too long."""
        rtt = t4_phone_s - t1_phone_s
        if not 0.0 <= rtt <= self.max_rtt_s:
            return False
        sample = ClockSample(rtt, t2_vehicle_s - 0.5 * (t1_phone_s + t4_phone_s), t2_vehicle_s)
        self._samples.append(sample)
        # an old sample's offset has drifted: charge 2 x drift x age to its round trip
        k = 2.0 * self.drift_allowance
        self._best = min(self._samples, key=lambda s: s.rtt_s + k * (t2_vehicle_s - s.t_vehicle_s))
        return True

    @property
    def synced(self) -> bool:
        return self._best is not None

    @property
    def offset_s(self) -> float | None:
        """Vehicle clock minus phone clock [s], from the shortest recent round trip."""
        return None if self._best is None else self._best.offset_s

    @property
    def uncertainty_s(self) -> float:
        """Bound on the offset's error: half the best round trip [s] (0 before any sample)."""
        return 0.0 if self._best is None else 0.5 * self._best.rtt_s

    @property
    def rtt_s(self) -> float | None:
        """Shortest recent round trip [s]."""
        return None if self._best is None else self._best.rtt_s

    @property
    def last_rtt_s(self) -> float | None:
        return self._samples[-1].rtt_s if self._samples else None

    def to_vehicle(self, t_phone_s: float) -> float:
        """Phone monotonic time [s] to vehicle monotonic time [s]; needs a sample first."""
        if self._best is None:
            raise RuntimeError("clock not synchronised yet")
        return t_phone_s + self._best.offset_s
