"""``rooflander fly``: a clear refusal without a vehicle, and never a simulator import."""

from __future__ import annotations

import os
import subprocess
import sys

from tests.autopilot_harness import free_udp_port

PROBE = """
import sys
from app.cli import cli
try:
    # Without standalone mode click returns the exit code of typer.Exit.
    code = cli(["fly", "--connect", sys.argv[1]], standalone_mode=False)
except SystemExit as exc:
    code = exc.code
sim = sorted(m for m in sys.modules if m == "sim" or m.startswith("sim."))
print("EXIT", code)
print("SIM", ",".join(sim))
"""


def test_fly_without_a_vehicle_says_where_it_listened_and_never_loads_sim(tmp_path) -> None:
    port = free_udp_port()
    env = dict(os.environ, ROOFLANDER_VEHICLE__CONNECT_TIMEOUT_S="1")
    proc = subprocess.run(
        [sys.executable, "-c", PROBE, f"udpin://127.0.0.1:{port}"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        cwd=tmp_path,  # the flight log directory is relative to it
    )
    out = proc.stdout
    assert "EXIT 1" in out, (out, proc.stderr[-2000:])
    assert "SIM \n" in out or out.rstrip().endswith("SIM"), out  # no sim module loaded
    assert f"no autopilot heard on udpin://127.0.0.1:{port}" in proc.stderr


def test_fly_help_lists_connect_and_dry_run() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "fly", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0
    assert "--connect" in proc.stdout and "--dry-run" in proc.stdout
