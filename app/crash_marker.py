"""A marker of a flight in progress, so that a restarted daemon never re-enters a mission.

systemd restarts ``rooflander fly`` when it fails (``Restart=on-failure``): useful on the
ground (PX4 not up yet, a link error), dangerous in the air. So the flight writes this
marker (atomically, fsynced) in its state directory before it arms, and removes it only
when the flight ended on the ground and in order: landed on the pad, or never armed.
After anything else (the process killed in flight, the watchdog, a power cut, an abort
that PX4 finished with Hold, Return or Land) the marker stays, and the next start refuses
to begin a mission while it exists; it also refuses whenever the vehicle is already armed
or in the air. The refusal exits with :data:`EXIT_REFUSED`, which the unit lists in
``RestartPreventExitStatus=`` so that systemd does not try again. The operator reads the
flight log the marker names, then removes the marker (:meth:`CrashMarker.clear`, or
delete the file).

The decisions (:func:`start_refusal`, :func:`may_clear`) are pure; :class:`CrashMarker`
only reads and writes the file. Time is an argument.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

MARKER_FILE = "flight-in-progress.json"
EXIT_REFUSED = 3
"""Exit status of a refused start (the unit's ``RestartPreventExitStatus=``)."""
STATE_DIRECTORY_ENV = "STATE_DIRECTORY"
"""Set by systemd from the unit's ``StateDirectory=`` (here /var/lib/rooflander)."""
CLEAN_OUTCOMES = frozenset({"landed"})
"""Mission outcomes after which the vehicle is on the pad and the marker may go."""


@dataclass(frozen=True, slots=True)
class FlightMarker:
    """A flight that started and has not been seen to end on the ground."""

    name: str
    started_unix_s: float
    pid: int
    log_path: str | None = None
    damaged: bool = False
    """The file exists but could not be read: it counts as a flight in progress."""


def state_directory(environ: Mapping[str, str] | None, fallback: Path) -> Path:
    """systemd's ``$STATE_DIRECTORY`` (its first entry), else ``fallback``."""
    env = os.environ if environ is None else environ
    value = env.get(STATE_DIRECTORY_ENV, "")
    first = value.split(":", 1)[0]
    return Path(first) if first else Path(fallback)


def start_refusal(marker: FlightMarker | None, *, armed: bool, in_air: bool) -> str | None:
    """Why a mission must not start now, or None when it may."""
    if marker is not None:
        where = f"; its flight log: {marker.log_path}" if marker.log_path else ""
        what = "an unreadable marker" if marker.damaged else f"flight {marker.name!r}"
        return (
            f"refusing to start a mission: {what} did not end on the ground in order "
            f"(crash marker present{where}). Check the vehicle and the log, then remove "
            "the marker to fly again."
        )
    if in_air:
        return "refusing to start a mission: the vehicle is already in the air"
    if armed:
        return "refusing to start a mission: the vehicle is already armed"
    return None


def may_clear(outcome_state: str, *, ever_armed: bool, armed: bool, in_air: bool) -> bool:
    """True when the flight ended on the ground in order: landed, or never armed."""
    if armed or in_air:
        return False
    return (not ever_armed) or outcome_state in CLEAN_OUTCOMES


class CrashMarker:
    """The marker file in ``directory`` (the service's state directory)."""

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)

    @property
    def path(self) -> Path:
        return self.directory / MARKER_FILE

    def read(self) -> FlightMarker | None:
        """The marker, None when there is none; an unreadable one is ``damaged``."""
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return None
        except OSError:
            return FlightMarker("unknown", 0.0, 0, None, damaged=True)
        try:
            data = json.loads(text)
            return FlightMarker(
                name=str(data["name"]),
                started_unix_s=float(data["started_unix_s"]),
                pid=int(data["pid"]),
                log_path=None if data.get("log_path") is None else str(data["log_path"]),
            )
        except (ValueError, KeyError, TypeError):
            return FlightMarker("unknown", 0.0, 0, None, damaged=True)

    def begin(
        self, name: str, *, now_unix_s: float, pid: int, log_path: Path | None = None
    ) -> FlightMarker:
        """Write the marker (before arming): atomically, on disk when this returns."""
        marker = FlightMarker(name, now_unix_s, pid, None if log_path is None else str(log_path))
        self.directory.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        data = json.dumps(asdict(marker) | {"damaged": False}, indent=1).encode()
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o640)
        try:
            os.write(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, self.path)
        self._sync_dir()
        return marker

    def clear(self) -> bool:
        """Remove the marker; True if there was one."""
        try:
            self.path.unlink()
        except FileNotFoundError:
            return False
        self._sync_dir()
        return True

    def _sync_dir(self) -> None:
        with contextlib.suppress(OSError):
            fd = os.open(self.directory, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


__all__ = [
    "CLEAN_OUTCOMES",
    "EXIT_REFUSED",
    "MARKER_FILE",
    "CrashMarker",
    "FlightMarker",
    "may_clear",
    "start_refusal",
    "state_directory",
]
