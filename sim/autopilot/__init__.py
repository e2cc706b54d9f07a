"""A PX4-like autopilot over MAVLink (pymavlink) so that the real MAVSDK flies the world.

Start one with :class:`SitlRunner` (a background thread, wall-clock paced) or the
``rooflander sitl`` command; docs/autopilot.md says how to connect MAVSDK or
QGroundControl and how to use real PX4 SITL instead.
"""

from sim.autopilot.config import AutopilotSettings, LinkSettings, StreamRates
from sim.autopilot.gimbal import GimbalAttitude
from sim.autopilot.hooks import (
    Environment,
    FlatGround,
    GpsReading,
    NavModel,
    NavSolution,
    TruthNavModel,
    VehicleTruth,
    WorldPart,
)
from sim.autopilot.mavlink_vehicle import SitlVehicle, VehicleSnapshot
from sim.autopilot.modes import NavState, custom_mode
from sim.autopilot.runner import RunnerStats, SitlRunner

__all__ = [
    "AutopilotSettings",
    "Environment",
    "FlatGround",
    "GimbalAttitude",
    "GpsReading",
    "LinkSettings",
    "NavModel",
    "NavSolution",
    "NavState",
    "RunnerStats",
    "SitlRunner",
    "SitlVehicle",
    "StreamRates",
    "TruthNavModel",
    "VehicleSnapshot",
    "VehicleTruth",
    "WorldPart",
    "custom_mode",
]
