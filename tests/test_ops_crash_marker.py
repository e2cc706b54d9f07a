"""The crash marker: a restarted daemon never re-enters a mission after a crash in flight."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from app.crash_marker import (
    MARKER_FILE,
    CrashMarker,
    FlightMarker,
    may_clear,
    start_refusal,
    state_directory,
)


def test_begin_read_clear(tmp_path: Path) -> None:
    cm = CrashMarker(tmp_path / "state")
    assert cm.read() is None
    m = cm.begin("flight-1", now_unix_s=1.7e9, pid=1234, log_path=Path("/logs/flight-1.mcap"))
    assert cm.path.name == MARKER_FILE
    assert cm.read() == m == FlightMarker("flight-1", 1.7e9, 1234, "/logs/flight-1.mcap")
    assert [p.name for p in cm.directory.iterdir()] == [MARKER_FILE], "no temporary left"
    assert cm.clear() and cm.read() is None and not cm.clear()


def test_an_unreadable_marker_still_refuses(tmp_path: Path) -> None:
    cm = CrashMarker(tmp_path)
    cm.path.write_text('{"name": "x", "started_un')  # torn by a power cut
    m = cm.read()
    assert m is not None and m.damaged
    refusal = start_refusal(m, armed=False, in_air=False)
    assert refusal is not None and "unreadable" in refusal


def test_start_refusal() -> None:
    m = FlightMarker("flight-7", 1.0, 9, "/var/lib/rooflander/flightlogs/flight-7.mcap")
    r = start_refusal(m, armed=False, in_air=False)
    assert r is not None and "flight-7" in r and "flight-7.mcap" in r
    assert "in the air" in (start_refusal(None, armed=True, in_air=True) or "")
    assert "armed" in (start_refusal(None, armed=True, in_air=False) or "")
    assert start_refusal(None, armed=False, in_air=False) is None


@pytest.mark.parametrize(
    ("outcome", "ever_armed", "armed", "in_air", "clear"),
    [
        ("landed", True, False, False, True),  # on the pad, motors off
        ("preflight", False, False, False, True),  # never armed: a dry run, a refusal
        ("hold", True, False, False, False),  # aborted: PX4 finished it, someone looks
        ("failsafe_rtl", True, False, False, False),
        ("landed", True, True, False, False),  # still armed: not over
        ("hold", True, True, True, False),  # in the air
    ],
)
def test_may_clear(outcome: str, ever_armed: bool, armed: bool, in_air: bool, clear: bool) -> None:
    assert may_clear(outcome, ever_armed=ever_armed, armed=armed, in_air=in_air) is clear


def test_state_directory_is_systemds() -> None:
    fallback = Path("flightlogs")
    assert state_directory({"STATE_DIRECTORY": "/var/lib/rooflander"}, fallback) == Path(
        "/var/lib/rooflander"
    )
    assert state_directory({"STATE_DIRECTORY": "/a:/b"}, fallback) == Path("/a")
    assert state_directory({}, fallback) == fallback


def test_a_daemon_killed_in_flight_leaves_the_marker_and_the_next_start_refuses(
    tmp_path: Path,
) -> None:
    script = textwrap.dedent(
        f"""
        import os, time
        from pathlib import Path
        from app.crash_marker import CrashMarker
        CrashMarker(Path({str(tmp_path)!r})).begin(
            "flight-9", now_unix_s=time.time(), pid=os.getpid())
        print("armed", flush=True)
        time.sleep(60)
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, cwd=os.getcwd()
    )
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "armed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    marker = CrashMarker(tmp_path).read()
    assert marker is not None and marker.name == "flight-9" and marker.pid == proc.pid
    assert start_refusal(marker, armed=False, in_air=False) is not None
