"""systemd integration: sd_notify READY/STATUS/STOPPING and a watchdog fed by the event loop.

The watchdog is pinged from an asyncio task, so a stalled event loop stops the pings and
systemd (``WatchdogSec=``) notices. Outside systemd (no ``NOTIFY_SOCKET``) all of this does
nothing.
"""

from __future__ import annotations

import asyncio
import os
import socket
from collections.abc import Callable

from app.logs import get_logger

log = get_logger(__name__)


class SdNotifier:
    """Sends sd_notify datagrams to ``$NOTIFY_SOCKET`` (path or abstract ``@name``)."""

    def __init__(self, address: str | None = None) -> None:
        self.address = address if address is not None else os.environ.get("NOTIFY_SOCKET")
        self._sock: socket.socket | None = None
        if self.address:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, state: str) -> bool:
        """Send one state line (e.g. ``READY=1``); False when not under systemd or on error."""
        if self._sock is None or not self.address:
            return False
        addr = self.address
        if addr.startswith("@"):
            addr = "\0" + addr[1:]
        try:
            self._sock.sendto(state.encode(), addr)
        except OSError as exc:
            log.warning("sd_notify failed", state=state, error=str(exc))
            return False
        return True

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def watchdog_interval_s(environ: dict[str, str] | None = None) -> float | None:
    """Half of ``$WATCHDOG_USEC`` in seconds (systemd's advice), or None when not set."""
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC")
    if not usec or not usec.isdigit() or int(usec) == 0:
        return None  # unset, or not a positive integer: no watchdog (never a crash)
    pid = env.get("WATCHDOG_PID")
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None
    return int(usec) / 2e6


async def run_watchdog(
    notifier: SdNotifier,
    interval_s: float,
    healthy: Callable[[], bool] = lambda: True,
) -> None:
    """Ping ``WATCHDOG=1`` every ``interval_s`` while ``healthy()``; runs until cancelled.

    Being a coroutine on the flight process's event loop, it stops pinging when the loop
    stalls; ``healthy`` lets the app also withhold pings when its own loops are stuck.
    """
    while True:
        if healthy():
            notifier.notify("WATCHDOG=1")
        await asyncio.sleep(interval_s)
