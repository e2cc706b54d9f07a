"""sd_notify and the watchdog: pings stop while the event loop is stalled."""

from __future__ import annotations

import asyncio
import os
import socket
import threading
import time
from pathlib import Path

from app.systemd import SdNotifier, run_watchdog, watchdog_interval_s


def _listener(path: Path) -> tuple[socket.socket, list[tuple[float, str]], threading.Event]:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.05)
    got: list[tuple[float, str]] = []
    stop = threading.Event()

    def run() -> None:
        while not stop.is_set():
            try:
                data = sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            got.append((time.monotonic(), data.decode()))

    threading.Thread(target=run, daemon=True).start()
    return sock, got, stop


def test_notify_ready_reaches_socket(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    sock, got, stop = _listener(path)
    n = SdNotifier(str(path))
    assert n.notify("READY=1")
    assert n.notify("STATUS=approach")
    deadline = time.monotonic() + 5
    while len(got) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    stop.set()
    sock.close()
    assert [m for _, m in got] == ["READY=1", "STATUS=approach"]


def test_without_systemd_everything_is_a_no_op(monkeypatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = SdNotifier()
    assert not n.enabled
    assert not n.notify("READY=1")
    assert watchdog_interval_s({}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": str(os.getpid())}) == 2
    for bad in ("abc", "-5", "0", "1.5"):
        assert watchdog_interval_s({"WATCHDOG_USEC": bad}) is None


async def test_watchdog_pings_stop_while_loop_is_stalled(tmp_path: Path) -> None:
    path = tmp_path / "wd.sock"
    sock, got, stop = _listener(path)
    n = SdNotifier(str(path))
    task = asyncio.create_task(run_watchdog(n, 0.02))
    await asyncio.sleep(0.5)
    before = len(got)
    stall_start = time.monotonic()
    time.sleep(1.0)  # noqa: ASYNC251 - deliberately block the loop: the watchdog cannot run
    stall_end = time.monotonic()
    await asyncio.sleep(0.5)
    task.cancel()
    stop.set()
    sock.close()
    assert before >= 3, "the watchdog pings while the loop runs"
    during = [t for t, m in got if stall_start + 0.1 < t < stall_end and m == "WATCHDOG=1"]
    assert during == [], "no ping while the loop is stalled"
    after = [t for t, _ in got if t > stall_end]
    assert len(after) >= 3, "pings resume when the loop runs again"


async def test_unhealthy_app_withholds_pings(tmp_path: Path) -> None:
    path = tmp_path / "wd2.sock"
    sock, got, stop = _listener(path)
    n = SdNotifier(str(path))
    task = asyncio.create_task(run_watchdog(n, 0.02, healthy=lambda: False))
    await asyncio.sleep(0.3)
    task.cancel()
    stop.set()
    sock.close()
    assert got == []
