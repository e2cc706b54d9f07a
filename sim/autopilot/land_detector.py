"""Multicopter land detector with PX4's three stages (MulticopterLandDetector).

ground contact: low thrust, |v_xy| <= LNDMC_XY_VEL_MAX, |v_z| <= LNDMC_Z_VEL_MAX and, in
climb-rate-controlled modes, a commanded descent; maybe landed: ground contact plus minimum
thrust and roll/pitch rate under LNDMC_ROT_MAX; landed: maybe landed held. Each stage must
hold LNDMC_TRIG_TIME / 3 before it is true and drops at once. Velocity is the estimator's
earth-relative velocity, so a drone resting on a car at speed is never 'landed'.
Disarmed means landed. Pure: time is an argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim.autopilot.params import ParamStore

DESCENT_VZ_THRESHOLD_M_S = 0.3
"""A velocity setpoint this fast downwards counts as 'commanded descent' (PX4's constant)."""

FREEFALL_SPECIFIC_FORCE_M_S2 = 2.0
FREEFALL_TRIGGER_S = 0.3


class _Hysteresis:
    """False -> true only after the condition held ``delay_s``; true -> false at once."""

    def __init__(self) -> None:
        self.state = False
        self._since: float | None = None

    def update(self, condition: bool, t_s: float, delay_s: float) -> bool:
        if not condition:
            self.state = False
            self._since = None
            return False
        if self._since is None:
            self._since = t_s
        if not self.state and t_s - self._since >= delay_s:
            self.state = True
        return self.state

    def force(self, state: bool, t_s: float) -> None:
        self.state = state
        self._since = t_s if state else None


@dataclass(frozen=True, slots=True)
class LandDetectorInputs:
    """One sample of what PX4's land detector reads."""

    armed: bool
    v_ned_m_s: tuple[float, float, float]
    omega_body_rad_s: tuple[float, float, float]
    specific_force_norm_m_s2: float
    thrust_0_1: float
    climb_rate_controlled: bool
    vz_setpoint_m_s: float | None


@dataclass(frozen=True, slots=True)
class LandState:
    """Outputs as in PX4's vehicle_land_detected."""

    landed: bool
    maybe_landed: bool
    ground_contact: bool
    freefall: bool


class LandDetector:
    """PX4-like multicopter land detector."""

    def __init__(self, params: ParamStore) -> None:
        self._params = params
        self._ground_contact = _Hysteresis()
        self._maybe_landed = _Hysteresis()
        self._landed = _Hysteresis()
        self._freefall = _Hysteresis()
        self._landed.force(True, 0.0)
        self._maybe_landed.force(True, 0.0)
        self._ground_contact.force(True, 0.0)
        self.state = LandState(True, True, True, False)

    def update(self, t_s: float, u: LandDetectorInputs) -> LandState:
        p = self._params
        trig_s = p.get("LNDMC_TRIG_TIME") / 3.0
        if not u.armed:
            for h in (self._ground_contact, self._maybe_landed, self._landed):
                h.force(True, t_s)
            self._freefall.force(False, t_s)
            self.state = LandState(True, True, True, False)
            return self.state
        hover = p.get("MPC_THR_HOVER")
        thr_min = p.get("MPC_THR_MIN")
        freefall = self._freefall.update(
            u.specific_force_norm_m_s2 < FREEFALL_SPECIFIC_FORCE_M_S2, t_s, FREEFALL_TRIGGER_S
        )
        vx, vy, vz = u.v_ned_m_s
        vz_max = p.get("LNDMC_Z_VEL_MAX") * (2.5 if self._maybe_landed.state else 1.0)
        vertical_movement = abs(vz) > vz_max
        horizontal_movement = math.hypot(vx, vy) > p.get("LNDMC_XY_VEL_MAX")
        low_thrust = u.thrust_0_1 <= thr_min + (hover - thr_min) * 0.3
        contact = low_thrust
        if u.climb_rate_controlled:
            in_descend = u.vz_setpoint_m_s is not None and u.vz_setpoint_m_s > (
                DESCENT_VZ_THRESHOLD_M_S
            )
            if not self._maybe_landed.state and not self._landed.state:
                contact = contact and in_descend
        contact = contact and not horizontal_movement and not vertical_movement
        ground_contact = self._ground_contact.update(contact and not freefall, t_s, trig_s)

        if u.climb_rate_controlled:
            min_thrust = thr_min + (hover - thr_min) * 0.1
        else:
            min_thrust = p.get("MPC_MANTHR_MIN") + 0.01
        rot_max = math.radians(p.get("LNDMC_ROT_MAX")) * (2.5 if self._maybe_landed.state else 1.0)
        rotating = math.hypot(u.omega_body_rad_s[0], u.omega_body_rad_s[1]) > rot_max
        maybe = u.thrust_0_1 <= min_thrust and not freefall and not rotating and ground_contact
        maybe_landed = self._maybe_landed.update(maybe, t_s, trig_s)
        landed = self._landed.update(maybe_landed, t_s, trig_s)
        self.state = LandState(landed, maybe_landed, ground_contact, freefall)
        return self.state
