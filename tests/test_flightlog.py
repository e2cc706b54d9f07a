"""Flight log: round trip, crash safety under SIGKILL, rotation and the disk guard."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from app.flightlog import FlightLogWriter, read_flight_log
from app.flightlog.config import FlightLogSettings


def test_round_trip_preserves_values_and_times(tmp_path: Path) -> None:
    w = FlightLogWriter(tmp_path, FlightLogSettings(), "flight")
    for i in range(500):
        w.write(
            "estimate", i * 0.01, {"x": np.arange(3) * i, "phase": "approach"}, i * 0.01 + 0.002
        )
    w.write("event", 5.0, {"what": "touchdown", "nan": float("nan")})
    w.close()
    recs = list(read_flight_log(w.path, truncated_ok=False))
    assert len(recs) == 501
    est = [r for r in recs if r.topic == "estimate"]
    assert est[10].t_s == pytest.approx(0.10)
    assert est[10].t_arrival_s == pytest.approx(0.102)
    assert est[10].payload["x"] == [0, 10, 20]
    ev = [r for r in recs if r.topic == "event"][0]
    assert ev.payload == {"what": "touchdown", "nan": None}


def test_sigkill_loses_at_most_the_last_flush_interval(tmp_path: Path) -> None:
    """A writer killed mid-flight leaves a readable log missing at most ~1 s of records."""
    script = textwrap.dedent(
        f"""
        import sys, time
        from pathlib import Path
        from app.flightlog import FlightLogWriter
        from app.flightlog.config import FlightLogSettings
        w = FlightLogWriter(Path({str(tmp_path)!r}), FlightLogSettings(flush_interval_s=0.2), "k")
        i = 0
        while True:
            w.write("tick", i * 0.01, {{"i": i}})
            if i % 100 == 0:
                print(i, flush=True)
            i += 1
            time.sleep(0.01)
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, cwd=os.getcwd()
    )
    assert proc.stdout is not None
    last_reported = 0
    for line in proc.stdout:
        last_reported = int(line)
        if last_reported >= 300:
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    recs = list(read_flight_log(tmp_path / "k.mcap"))
    got = [r.payload["i"] for r in recs]
    assert got == list(range(len(got))), "records are in order, none missing in between"
    # Records written at 100 Hz; at most ~1 s (100 records) lost after the last report.
    assert len(got) >= last_reported - 100


def test_rotation_and_keep_files(tmp_path: Path) -> None:
    settings = FlightLogSettings(max_file_mb=0.2, flush_interval_s=0.05, keep_files=3)
    w = FlightLogWriter(tmp_path, settings, "big")
    rng = np.random.default_rng(7)
    for i in range(400):
        w.write("blob", float(i), {"i": i, "blob": rng.bytes(1000).hex()})
        time.sleep(0.002)  # spread over several flush intervals
    w.close()
    assert len(w.stats.files) >= 2
    assert [r.payload["i"] for r in read_flight_log(w.path)] == list(range(400))
    for n in range(5):
        FlightLogWriter(tmp_path, settings, f"old{n}").close()
    assert len(list(tmp_path.glob("*.mcap"))) <= 3


def test_disk_guard_stops_logging_without_raising(tmp_path: Path) -> None:
    problems: list[str] = []
    w = FlightLogWriter(tmp_path, FlightLogSettings(min_free_mb=1e12), "full", problems.append)
    w.write("tick", 0.0, {"i": 0})
    w.close()
    assert w.stats.stopped_reason is not None
    assert "min_free_mb" in problems[0]
    assert not (tmp_path / "full.mcap").exists()


def test_bad_times_never_stop_the_log(tmp_path: Path) -> None:
    """NaN, inf, negative and huge times are kept in the body and do not kill the writer."""
    w = FlightLogWriter(tmp_path, FlightLogSettings(), "times")
    bad = [float("nan"), float("inf"), -float("inf"), -5.0, 1e30]
    for t in bad:
        w.write("odd", t, {"ok": True})
    w.write("tick", 1.0, {"i": 1})
    w.close()
    assert w.stats.stopped_reason is None
    recs = list(read_flight_log(w.path, truncated_ok=False))
    assert len(recs) == len(bad) + 1
    assert recs[-1].payload == {"i": 1}
    assert recs[3].t_s == -5.0 and recs[4].t_s == 1e30
