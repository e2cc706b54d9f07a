"""Wind: a mean vector plus gusts, each axis a first-order Gauss-Markov process.

Discretised exactly: g_{k+1} = phi g_k + sigma sqrt(1 - phi^2) n_k with phi = exp(-dt/tau),
so the gusts' stationary 1-sigma is ``sigma`` and their autocorrelation at lag tau is 1/e
at any step size. Normal draws come in blocks to keep per-step overhead low.
"""

from __future__ import annotations

import math

import numpy as np

from app.frames import FloatArray
from sim.scenario import WindSpec

_BLOCK = 4096


def wind_mean_ned_m_s(speed_m_s: float, from_deg: float) -> FloatArray:
    """Mean wind velocity in NED (where the air moves to) from the direction it comes from."""
    to_rad = math.radians(from_deg + 180.0)
    return np.array([speed_m_s * math.cos(to_rad), speed_m_s * math.sin(to_rad), 0.0])


class Wind:
    """Seeded wind field, uniform in space, stepped with a fixed ``dt_s``."""

    def __init__(self, spec: WindSpec, dt_s: float, rng: np.random.Generator) -> None:
        self.spec = spec
        self.dt_s = dt_s
        self._rng = rng
        self.mean_ned_m_s = wind_mean_ned_m_s(spec.mean_speed_m_s, spec.from_deg)
        self._phi = math.exp(-dt_s / spec.gust_tau_s)
        drive = math.sqrt(1.0 - self._phi * self._phi)
        self._sigma = np.array(
            [spec.gust_sigma_m_s, spec.gust_sigma_m_s, spec.vertical_gust_sigma_m_s]
        )
        self._drive = self._sigma * drive
        # Start in the stationary distribution, not at zero.
        self.gust_ned_m_s = self._sigma * rng.standard_normal(3)
        self._block = np.empty((0, 3))
        self._i = 0
        self.wind_ned_m_s = self.mean_ned_m_s + self.gust_ned_m_s

    def step(self) -> FloatArray:
        """Advance by ``dt_s``; returns the wind velocity in NED [m/s] (a view, do not keep)."""
        if self._i >= len(self._block):
            self._block = self._rng.standard_normal((_BLOCK, 3)) * self._drive
            self._i = 0
        g = self.gust_ned_m_s
        g *= self._phi
        g += self._block[self._i]
        self._i += 1
        w = self.wind_ned_m_s
        np.add(self.mean_ned_m_s, g, out=w)
        return w
