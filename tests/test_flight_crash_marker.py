"""A restarted daemon never re-enters a mission by itself (the crash marker in `fly`)."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.crash_marker import EXIT_REFUSED, CrashMarker
from app.flight import FlightError
from app.mission import MissionState
from tests.test_flight_tasks import Rig, _run_with, fly, rig


async def test_a_clean_landing_writes_then_clears_the_marker(tmp_path: Path) -> None:
    r = rig()
    marker = CrashMarker(tmp_path)
    r.app.crash_marker = marker
    seen: list[bool] = []

    async def script(r: Rig) -> None:
        await r.until_state(MissionState.APPROACH, 15.0)
        seen.append(marker.read() is not None)

    report = await _run_with(r, script)
    assert report.outcome.state is MissionState.LANDED, r.states()
    assert seen == [True], "the marker exists while the mission flies"
    assert marker.read() is None, "a landing on the pad removes it"


async def test_a_flight_that_ends_in_a_failsafe_leaves_the_marker(tmp_path: Path) -> None:
    r = rig()
    marker = CrashMarker(tmp_path)
    r.app.crash_marker = marker

    async def script(r: Rig) -> None:
        await r.until_state(MissionState.LANDING, 15.0)
        r.estimator.reject_all = True

    report = await _run_with(r, script)
    assert report.outcome.state is MissionState.HOLD
    assert marker.read() is not None
    assert any("crash marker" in e.message for e in r.events)


async def test_a_start_after_an_unfinished_flight_is_refused(tmp_path: Path) -> None:
    marker = CrashMarker(tmp_path)
    marker.begin("flight-before", now_unix_s=1.0, pid=1, log_path=None)
    r = rig()
    r.app.crash_marker = marker
    with pytest.raises(FlightError) as exc:
        await fly(r, 20.0)
    assert exc.value.exit_code == EXIT_REFUSED
    assert "crash marker" in str(exc.value)
    assert "arm" not in r.vehicle.names(), "a refused start never arms"
    assert marker.read() is not None, "the operator, not the app, removes the marker"
