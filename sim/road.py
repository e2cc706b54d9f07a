"""A car on a road: geometry (straights, arcs, elevation) and a jerk-limited speed profile.

Pure and deterministic: the car is stepped with a fixed ``dt``; everything it reports is
ground truth in the world's NED frame (origin at the road's start, on the road surface).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from app.frames import FloatArray

G_M_S2 = 9.80665


@dataclass(frozen=True, slots=True)
class RoadSegment:
    """A straight (``curvature_1_m == 0``) or a circular arc of horizontal length ``length_m``.

    Positive curvature turns right (heading grows clockwise, as NED yaw does).
    """

    length_m: float
    curvature_1_m: float = 0.0


@dataclass(frozen=True, slots=True)
class ElevationWave:
    """One sinusoid of the road's height above the origin: A sin(2 pi s / wavelength + phase)."""

    amplitude_m: float
    wavelength_m: float
    phase_rad: float = 0.0


@dataclass(frozen=True)
class Road:
    """Road centreline as a function of horizontal arc length s [m]."""

    segments: tuple[RoadSegment, ...] = (RoadSegment(5000.0),)
    heading0_rad: float = 0.0
    grade: float = 0.0
    waves: tuple[ElevationWave, ...] = ()
    _starts: list[tuple[float, float, float, float]] = field(
        default_factory=list, init=False, repr=False, compare=False
    )
    _wave_terms: list[tuple[float, float, float]] = field(
        default_factory=list, init=False, repr=False, compare=False
    )
    """(amplitude, 2 pi / wavelength, phase) of each wave, for :meth:`height` (called every
    physics step)."""

    def __post_init__(self) -> None:
        s, n, e, psi = 0.0, 0.0, 0.0, self.heading0_rad
        for seg in self.segments:
            if seg.length_m <= 0:
                raise ValueError(f"road segment length must be > 0, got {seg.length_m}")
            self._starts.append((s, n, e, psi))
            n, e, psi = self._advance(n, e, psi, seg, seg.length_m)
            s += seg.length_m
        self._starts.append((s, n, e, psi))
        for w in self.waves:
            self._wave_terms.append((w.amplitude_m, 2 * math.pi / w.wavelength_m, w.phase_rad))

    @property
    def length_m(self) -> float:
        return self._starts[-1][0]

    @staticmethod
    def _advance(
        n: float, e: float, psi: float, seg: RoadSegment, ds: float
    ) -> tuple[float, float, float]:
        k = seg.curvature_1_m
        if abs(k) < 1e-12:
            return n + ds * math.cos(psi), e + ds * math.sin(psi), psi
        psi1 = psi + k * ds
        return (
            n + (math.sin(psi1) - math.sin(psi)) / k,
            e - (math.cos(psi1) - math.cos(psi)) / k,
            psi1,
        )

    def _locate(self, s_m: float) -> tuple[RoadSegment, float, float, float, float]:
        s_m = max(0.0, s_m)
        for i, seg in enumerate(self.segments):
            s0, n0, e0, psi0 = self._starts[i]
            if s_m <= s0 + seg.length_m or i == len(self.segments) - 1:
                return seg, s_m - s0, n0, e0, psi0
        raise AssertionError("unreachable")

    def horizontal(self, s_m: float) -> tuple[float, float, float, float]:
        """(north_m, east_m, heading_rad, curvature_1_m) at arc length s; straight past the end."""
        seg, ds, n0, e0, psi0 = self._locate(s_m)
        if ds > seg.length_m:  # past the last segment: continue straight
            n1, e1, psi1 = self._advance(n0, e0, psi0, seg, seg.length_m)
            extra = ds - seg.length_m
            return n1 + extra * math.cos(psi1), e1 + extra * math.sin(psi1), psi1, 0.0
        n, e, psi = self._advance(n0, e0, psi0, seg, ds)
        return n, e, psi, seg.curvature_1_m

    def height(self, s_m: float) -> tuple[float, float, float]:
        """Road height above the origin h(s) and its derivatives h'(s), h''(s)."""
        h, dh, ddh = self.grade * s_m, self.grade, 0.0
        for a, k, phase in self._wave_terms:
            arg = k * s_m + phase
            sin_arg = math.sin(arg)
            h += a * sin_arg
            dh += a * k * math.cos(arg)
            ddh -= a * k * k * sin_arg
        return h, dh, ddh


@dataclass(frozen=True, slots=True)
class SpeedProfile:
    """Wait, accelerate to ``target_speed_m_s``, hold, and optionally brake at ``brake_at_s``."""

    target_speed_m_s: float = 13.89
    start_at_s: float = 0.0
    accel_m_s2: float = 2.0
    decel_m_s2: float = 3.0
    jerk_m_s3: float = 2.0
    brake_at_s: float | None = None

    def __post_init__(self) -> None:
        if self.target_speed_m_s < 0 or self.accel_m_s2 <= 0 or self.decel_m_s2 <= 0:
            raise ValueError("speed profile needs target >= 0 and positive accel/decel")
        if self.jerk_m_s3 <= 0:
            raise ValueError("speed profile needs a positive jerk limit")


@dataclass(frozen=True, slots=True)
class CarState:
    """Ground truth of the pad on the car's roof, NED [m, m/s, m/s^2], heading [rad]."""

    t_s: float
    s_m: float
    speed_m_s: float
    p_ned_m: FloatArray
    v_ned_m_s: FloatArray
    a_ned_m_s2: FloatArray
    heading_rad: float
    grade: float = 0.0
    """Slope of the road under the car, dh/ds [-]."""


class Car:
    """A car following ``road`` with ``profile``; the pad sits ``roof_height_m`` above the road."""

    def __init__(
        self,
        road: Road,
        profile: SpeedProfile,
        roof_height_m: float = 1.5,
        s0_m: float = 0.0,
    ) -> None:
        self.road = road
        self.profile = profile
        self.roof_height_m = roof_height_m
        self.t_s = 0.0
        self.s_m = s0_m
        self.speed_m_s = 0.0
        self.accel_m_s2 = 0.0

    def _target_accel(self) -> float:
        p = self.profile
        if self.t_s < p.start_at_s:
            return 0.0
        if p.brake_at_s is not None and self.t_s >= p.brake_at_s:
            return -p.decel_m_s2 if self.speed_m_s > 0.05 else 0.0
        err = p.target_speed_m_s - self.speed_m_s
        # Jerk-limited approach: start easing off early enough to meet the target speed.
        ease = math.sqrt(2.0 * p.jerk_m_s3 * abs(err))
        a = math.copysign(min(p.accel_m_s2, ease), err)
        return min(p.accel_m_s2, max(-p.decel_m_s2, a))

    def step(self, dt_s: float) -> CarState:
        """Advance by ``dt_s`` and return the new state."""
        a_target = self._target_accel()
        max_da = self.profile.jerk_m_s3 * dt_s
        self.accel_m_s2 += min(max_da, max(-max_da, a_target - self.accel_m_s2))
        v_new = self.speed_m_s + self.accel_m_s2 * dt_s
        if v_new < 0.0:
            v_new, self.accel_m_s2 = 0.0, 0.0
        self.s_m += 0.5 * (self.speed_m_s + v_new) * dt_s
        self.speed_m_s = v_new
        self.t_s += dt_s
        return self.state()

    def state(self) -> CarState:
        """Ground truth now: pad position, velocity, acceleration (NED) and heading."""
        n, e, psi, k = self.road.horizontal(self.s_m)
        h, dh, ddh = self.road.height(self.s_m)
        sd, sdd = self.speed_m_s, self.accel_m_s2
        c, s = math.cos(psi), math.sin(psi)
        p = np.array([n, e, -(h + self.roof_height_m)])
        v = np.array([sd * c, sd * s, -sd * dh])
        sd2 = sd * sd
        a = np.array([sdd * c - sd2 * s * k, sdd * s + sd2 * c * k, -sdd * dh - sd2 * ddh])
        return CarState(self.t_s, self.s_m, sd, p, v, a, psi, dh)
