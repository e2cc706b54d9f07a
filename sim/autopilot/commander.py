"""PX4's commander, reduced to what a companion-computer app meets over MAVLink.

Arming (health checks always run for MAVLink requests; failure TEMPORARILY_REJECTED),
disarming (refused unless landed or maybe landed; param2 = 21196 forces it: kill),
auto-disarm (COM_DISARM_PRFLT after arming without takeoff, COM_DISARM_LAND after
landing), the user's intended mode (any change accepted while disarmed, else only if the
mode can run) and the failsafe that picks the mode actually flown: offboard signal lost ->
COM_OBL_RC_ACT with PX4's fallback chain, cleared when the signal returns. No RC exists in
this simulator. Pure: time is an argument, nothing here touches sockets or clocks.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Literal

from sim.autopilot.modes import (
    MANUAL_CONTROL_MODES,
    PREVENT_ARMING_MODES,
    ModeInputs,
    NavState,
    can_run,
    mode_name,
)
from sim.autopilot.params import ParamStore

FORCE_MAGIC = 21196
"""COMPONENT_ARM_DISARM param2 that forces the action (kill in the air)."""


class CommandResult(IntEnum):
    """MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


@dataclass(slots=True)
class SensorHealth:
    """Health of what PX4's pre-arm checks look at; tests may mark a sensor failed."""

    gyro: bool = True
    accel: bool = True
    mag: bool = True
    baro: bool = True
    gps: bool = True

    def all_ok(self) -> bool:
        return self.gyro and self.accel and self.mag and self.baro and self.gps


@dataclass(frozen=True, slots=True)
class CommanderEvent:
    """Something the commander did, with the simulated time it happened."""

    t_s: float
    kind: str
    detail: str


_OBL_ACTIONS: dict[int, NavState | str] = {
    0: NavState.POSCTL,
    1: NavState.ALTCTL,
    2: NavState.STAB,
    3: NavState.AUTO_RTL,
    4: NavState.AUTO_LAND,
    5: NavState.AUTO_LOITER,
    6: NavState.TERMINATION,
    7: "disarm",
}
_RCL_ACTIONS: dict[int, NavState | str] = {
    0: NavState.AUTO_LOITER,
    1: NavState.AUTO_LOITER,
    2: NavState.AUTO_RTL,
    3: NavState.AUTO_LAND,
    5: NavState.TERMINATION,
    6: "disarm",
}
_FALLBACK_CHAIN = (
    NavState.POSCTL,
    NavState.ALTCTL,
    NavState.STAB,
    NavState.AUTO_LOITER,
    NavState.AUTO_RTL,
    NavState.AUTO_LAND,
    NavState.DESCEND,
    NavState.TERMINATION,
)


@dataclass(slots=True)
class Commander:
    """Arming state, intended and actual navigation state, failsafe."""

    params: ParamStore
    offboard_loss_without_rc: Literal["position", "rc_loss_action"] = "position"
    armed: bool = False
    armed_t_s: float = 0.0
    user_intended: NavState = NavState.AUTO_LOITER
    nav_state: NavState = NavState.AUTO_LOITER
    nav_state_after_disarm: NavState = NavState.AUTO_LOITER
    failsafe: bool = False
    failsafe_reason: str = ""
    health: SensorHealth = field(default_factory=SensorHealth)
    manual_control: bool = False
    taken_off_since_arming: bool = False
    landed_since_t_s: float | None = None
    events: deque[CommanderEvent] = field(default_factory=lambda: deque(maxlen=500))
    event_count: int = 0
    status_changed: bool = False

    # -- helpers -------------------------------------------------------------------------
    def _event(self, t_s: float, kind: str, detail: str = "", *, status: bool = True) -> None:
        """Record an event; ``status`` marks a change the next heartbeat must show at once."""
        self.events.append(CommanderEvent(t_s, kind, detail))
        self.event_count += 1
        if status:
            self.status_changed = True

    def can_arm(self, inputs: ModeInputs) -> tuple[bool, str]:
        """PX4's canArm in the current mode: sensors, and a mode that allows arming."""
        if not self.health.all_ok():
            return False, "Arming denied: Resolve system health failures first"
        if self.user_intended in PREVENT_ARMING_MODES:
            return False, f"Arming denied: not allowed in {mode_name(self.user_intended)} mode"
        if not can_run(self.user_intended, inputs):
            return False, "Arming denied: Resolve system health failures first"
        return True, ""

    # -- arming ----------------------------------------------------------------------------
    def arm(self, t_s: float, inputs: ModeInputs) -> CommandResult:
        if self.armed:
            return CommandResult.ACCEPTED
        ok, reason = self.can_arm(inputs)
        if not ok:
            self._event(t_s, "arm_denied", reason, status=False)
            return CommandResult.TEMPORARILY_REJECTED
        self.armed = True
        self.armed_t_s = t_s
        self.taken_off_since_arming = False
        self.landed_since_t_s = t_s
        self._event(t_s, "armed", "Armed by external command")
        return CommandResult.ACCEPTED

    def disarm(self, t_s: float, *, forced: bool, landed: bool, reason: str) -> CommandResult:
        if not self.armed:
            return CommandResult.ACCEPTED
        if not forced and not landed:
            self._event(t_s, "disarm_denied", "Disarming denied: not landed", status=False)
            return CommandResult.TEMPORARILY_REJECTED
        self.armed = False
        self.taken_off_since_arming = False
        self.landed_since_t_s = None
        if self.user_intended != NavState.TERMINATION:
            self.user_intended = self.nav_state_after_disarm
        self.failsafe = False
        self.failsafe_reason = ""
        self._event(t_s, "disarmed", reason)
        return CommandResult.ACCEPTED

    # -- modes -----------------------------------------------------------------------------
    def request_mode(self, t_s: float, nav_state: NavState, inputs: ModeInputs) -> CommandResult:
        """PX4 UserModeIntention.change: always allowed while disarmed, else if it can run."""
        if self.nav_state == NavState.TERMINATION:
            return CommandResult.TEMPORARILY_REJECTED
        if self.armed and not can_run(nav_state, inputs):
            reason = f"Switching to {mode_name(nav_state)} is currently not possible"
            self._event(t_s, "mode_rejected", reason, status=False)
            return CommandResult.TEMPORARILY_REJECTED
        if nav_state != self.user_intended:
            self._event(t_s, "mode_intended", mode_name(nav_state), status=False)
        self.user_intended = nav_state
        if nav_state not in PREVENT_ARMING_MODES or nav_state == NavState.TERMINATION:
            self.nav_state_after_disarm = nav_state
        return CommandResult.ACCEPTED

    def terminate(self, t_s: float) -> CommandResult:
        """DO_FLIGHTTERMINATION: a termination state that never clears (until reboot)."""
        if not self.armed:
            return CommandResult.DENIED
        self.user_intended = NavState.TERMINATION
        self.nav_state_after_disarm = NavState.TERMINATION
        self._event(t_s, "terminated", "Flight termination")
        return CommandResult.ACCEPTED

    def _offboard_loss_mode(self) -> NavState | str:
        action = _OBL_ACTIONS.get(self.params.get_int("COM_OBL_RC_ACT"), NavState.POSCTL)
        if (
            isinstance(action, NavState)
            and action in MANUAL_CONTROL_MODES
            and not self.manual_control
            and self.offboard_loss_without_rc == "rc_loss_action"
        ):
            return _RCL_ACTIONS.get(self.params.get_int("NAV_RCL_ACT"), NavState.AUTO_RTL)
        return action

    def _fallback(self, wanted: NavState, inputs: ModeInputs) -> NavState:
        """PX4's failsafe fallback: the first mode of the chain from ``wanted`` that can run
        (failsafe modes do not need RC: PX4 handles manual control loss separately)."""
        relaxed = ModeInputs(
            manual_control=True,
            local_position_valid=inputs.local_position_valid,
            global_position_valid=inputs.global_position_valid,
            home_valid=inputs.home_valid,
            offboard_signal=inputs.offboard_signal,
            attitude_valid=inputs.attitude_valid,
        )
        if wanted not in _FALLBACK_CHAIN:
            return wanted if can_run(wanted, relaxed) else NavState.AUTO_LOITER
        for mode in _FALLBACK_CHAIN[_FALLBACK_CHAIN.index(wanted) :]:
            if can_run(mode, relaxed):
                return mode
        return NavState.TERMINATION

    # -- periodic --------------------------------------------------------------------------
    def update(self, t_s: float, inputs: ModeInputs, landed: bool) -> None:
        """Failsafe selection, takeoff bookkeeping and auto-disarm; sets ``nav_state``."""
        before = (self.armed, self.nav_state, self.failsafe)
        if self.armed:
            if not landed:
                self.taken_off_since_arming = True
                self.landed_since_t_s = None
            elif self.landed_since_t_s is None:
                self.landed_since_t_s = t_s
        wanted = self.user_intended
        failsafe, reason = False, ""
        if self.armed and wanted == NavState.OFFBOARD and not inputs.offboard_signal:
            action = self._offboard_loss_mode()
            failsafe, reason = True, "No offboard signal"
            if action == "disarm":
                self.disarm(t_s, forced=True, landed=landed, reason="Disarmed by failsafe")
                wanted = self.user_intended
                failsafe = False
            elif isinstance(action, NavState):
                wanted = self._fallback(action, inputs)
        elif self.armed and wanted != NavState.TERMINATION and not can_run(wanted, inputs):
            relaxed_ok = wanted in MANUAL_CONTROL_MODES
            if not relaxed_ok:
                failsafe, reason = True, f"{mode_name(wanted)} cannot run"
                wanted = self._fallback(NavState.AUTO_LOITER, inputs)
        if wanted == NavState.TERMINATION and self.user_intended != NavState.TERMINATION:
            # Termination never clears (PX4: ClearCondition::Never).
            self.user_intended = self.nav_state_after_disarm = NavState.TERMINATION
            self._event(t_s, "terminated", f"Flight termination ({reason or 'failsafe'})")
        if failsafe and not self.failsafe:
            self._event(t_s, "failsafe", f"{reason}: {mode_name(wanted)}")
        elif self.failsafe and not failsafe:
            self._event(t_s, "failsafe_cleared", mode_name(wanted))
        self.failsafe, self.failsafe_reason = failsafe, reason
        if wanted != self.nav_state:
            self._event(t_s, "nav_state", mode_name(wanted))
        self.nav_state = wanted
        # Auto-disarm (PX4 Commander: COM_DISARM_PRFLT, COM_DISARM_LAND).
        if self.armed and landed and self.landed_since_t_s is not None:
            idle_s = t_s - self.landed_since_t_s
            if self.taken_off_since_arming:
                limit = self.params.get("COM_DISARM_LAND")
                if limit > 0 and idle_s > limit:
                    self.disarm(t_s, forced=True, landed=True, reason="Disarmed by landing")
            else:
                limit = self.params.get("COM_DISARM_PRFLT")
                if limit > 0 and t_s - self.armed_t_s > limit:
                    self.disarm(t_s, forced=True, landed=True, reason="Disarmed by auto preflight")
        if not self.armed and self.nav_state != self.user_intended:
            self.nav_state = self.user_intended
        if (self.armed, self.nav_state, self.failsafe) != before:
            self.status_changed = True
