"""``rooflander sitl``: the vehicle and the scenario's car alone, reachable on its ports."""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim.autopilot import custom_mode
from sim.autopilot.modes import NavState
from tests.autopilot_harness import free_udp_port

pytestmark = pytest.mark.timeout(60)


def _rooflander(*args: str) -> subprocess.CompletedProcess[str]:
    """The command line in its own process (its logging setup stays out of this one)."""
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args],
        capture_output=True,
        text=True,
        timeout=45,
        check=False,
    )


def test_sitl_command_serves_a_gcs_and_reports_the_car() -> None:
    api, gcs = free_udp_port(), free_udp_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as listener:
        listener.bind(("127.0.0.1", gcs))
        listener.setblocking(False)
        result = _rooflander(
            "sitl",
            "--scenario",
            "straight-30kmh",
            "--speed-kmh",
            "40",
            "--duration",
            "1.5",
            "--api-port",
            str(api),
            "--gcs-port",
            str(gcs),
            "--api-local-port",
            "0",
            "--gcs-local-port",
            "0",
        )
        assert result.returncode == 0, result.stdout + result.stderr
        assert "car to 40 km/h" in result.stdout
        assert f"sends to 127.0.0.1:{gcs}" in result.stdout
        mav = mavlink.MAVLink(None)
        heartbeats = []
        while True:
            try:
                data = listener.recv(65535)
            except BlockingIOError:
                break
            heartbeats += [m for m in mav.parse_buffer(data) or [] if m.get_type() == "HEARTBEAT"]
    assert heartbeats, "the GCS link sent no heartbeat"
    assert heartbeats[0].custom_mode == custom_mode(NavState.AUTO_LOITER)


def test_sitl_command_refuses_an_unknown_scenario() -> None:
    result = _rooflander("sitl", "--scenario", "no-such-scenario", "--no-gcs")
    assert result.returncode == 2
    assert "unknown scenario" in result.stderr
