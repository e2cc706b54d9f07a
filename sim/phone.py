"""The simulator's car phone: the car's truth plus noise, in the phone link's exact wire format.

:class:`SimPhone` is stepped with the car's ground truth and returns the frames a phone on
the pad would send at that instant (hello, pings and syncs, GPS fixes delivered late, IMU
samples), signed with the pairing token through :class:`app.phone_link.protocol.PhoneClient`.
It has no clock and no socket of its own, so it runs

* in a lockstep simulation: :func:`exchange` hands the frames straight to a
  :class:`~app.phone_link.core.PhoneLinkCore` and the replies back;
* in an asyncio task over real sockets: :func:`run_udp` and :func:`run_websocket`;
* as a process: ``python -m sim.phone --token T --udp 127.0.0.1:14600 --duration 60``
  prints one JSON line of what it sent (the load test and ``rooflander phone-link`` use it).

The phone's clocks are not the simulation's: its monotonic clock has an offset and a
drift, its wall clock another offset, and GPS fixes are stamped with either, like a
browser (``time_base="epoch"``) or a native app (``"mono"``).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import ssl
import sys
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, cast

import numpy as np

from app.frames import FloatArray, GeodeticOrigin, ned_to_geodetic
from app.phone_link.core import FrameResult, PhoneLinkCore, Transport
from app.phone_link.protocol import PhoneClient
from sim.road import Car, CarState, Road, SpeedProfile

DEFAULT_ORIGIN = GeodeticOrigin(45.5017, -73.5673, 30.0, datum="ellipsoid")


@dataclass(frozen=True, slots=True)
class SimPhoneConfig:
    """How the simulated phone measures and sends (noise as 1-sigma)."""

    gps_rate_hz: float = 1.0
    imu_rate_hz: float = 25.0
    gps_white_sigma_m: float = 1.0
    gps_bias_sigma_m: float = 2.0
    gps_bias_tau_s: float = 30.0
    gps_alt_sigma_m: float = 4.0
    gps_reported_accuracy_m: float = 4.0
    gps_reported_v_accuracy_m: float = 8.0
    gps_latency_s: tuple[float, float] = (0.3, 1.5)
    speed_sigma_m_s: float = 0.2
    heading_sigma_rad: float = math.radians(2.0)
    imu_sigma_m_s2: float = 0.6
    clock_offset_s: float = 1234.5
    clock_drift_ppm: float = 20.0
    epoch_offset_s: float = 1.8e9
    time_base: Literal["epoch", "mono"] = "epoch"
    hello_retry_s: float = 1.0
    with_noise: bool = True


@dataclass
class SimPhoneCounts:
    """What the phone sent, and what it could not send yet (no session or clock sync)."""

    sent_gps: int = 0
    sent_imu: int = 0
    sent_other: int = 0
    unready_gps: int = 0
    unready_imu: int = 0
    rejects: Counter[str] = field(default_factory=Counter)


class SimPhone:
    """A phone lying on the car's pad, stepped with the car's truth at simulation time."""

    def __init__(
        self,
        token: str,
        origin: GeodeticOrigin = DEFAULT_ORIGIN,
        config: SimPhoneConfig | None = None,
        rng: np.random.Generator | None = None,
        agent: str = "sim/phone",
    ) -> None:
        self.config = config or SimPhoneConfig()
        self.origin = origin
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.t_s = 0.0
        self.time_source: Callable[[], float] | None = None
        """Real-time runs: simulation time now (so pongs are timed between steps)."""
        self.client = PhoneClient(token, self.mono_s, self.epoch_s, agent=agent)
        self.counts = SimPhoneCounts()
        self._next_gps_s: float | None = None
        self._next_imu_s: float | None = None
        self._hello_s: float | None = None
        self._bias_ne_m = np.zeros(2)
        self._bias_t_s: float | None = None
        self._pending_fixes: deque[tuple[float, dict[str, float | None]]] = deque()

    # --- the phone's clocks -----------------------------------------------------------------

    def _now(self) -> float:
        return self.t_s if self.time_source is None else self.time_source()

    def mono_s(self, t_sim_s: float | None = None) -> float:
        """Phone monotonic clock [s] at simulation time ``t_sim_s`` (default: now)."""
        t = self._now() if t_sim_s is None else t_sim_s
        c = self.config
        return c.clock_offset_s + t * (1.0 + c.clock_drift_ppm * 1e-6)

    def epoch_s(self, t_sim_s: float | None = None) -> float:
        """Phone wall clock [s since 1970] at simulation time ``t_sim_s`` (default: now)."""
        t = self._now() if t_sim_s is None else t_sim_s
        return self.config.epoch_offset_s + t

    # --- measurements -------------------------------------------------------------------------

    def _gps_fix(self, car: CarState) -> dict[str, float | None]:
        c = self.config
        noise = c.with_noise
        p = np.array(car.p_ned_m, dtype=float)
        if noise:
            dt = 0.0 if self._bias_t_s is None else car.t_s - self._bias_t_s
            phi = math.exp(-dt / c.gps_bias_tau_s) if dt > 0 else 1.0
            if self._bias_t_s is None:
                self._bias_ne_m = self.rng.normal(0.0, c.gps_bias_sigma_m, 2)
            else:
                self._bias_ne_m = phi * self._bias_ne_m + self.rng.normal(
                    0.0, c.gps_bias_sigma_m * math.sqrt(max(0.0, 1.0 - phi * phi)), 2
                )
            self._bias_t_s = car.t_s
            p[:2] += self._bias_ne_m + self.rng.normal(0.0, c.gps_white_sigma_m, 2)
            p[2] += self.rng.normal(0.0, c.gps_alt_sigma_m)
        lat, lon, alt = ned_to_geodetic(p, self.origin)
        v_ne = np.asarray(car.v_ned_m_s, dtype=float)[:2]
        speed = float(np.hypot(v_ne[0], v_ne[1]))
        heading = car.heading_rad
        if noise:
            speed = max(0.0, speed + float(self.rng.normal(0.0, c.speed_sigma_m_s)))
            heading = heading + float(self.rng.normal(0.0, c.heading_sigma_rad))
        heading_deg: float | None = math.degrees(heading) % 360.0
        if speed < 0.1:
            heading_deg = None  # phones give no course when standing still
        return {
            "lat_deg": lat,
            "lon_deg": lon,
            "alt_m": alt,
            "h_accuracy_m": c.gps_reported_accuracy_m,
            "v_accuracy_m": c.gps_reported_v_accuracy_m,
            "speed_m_s": speed,
            "heading_deg": heading_deg,
            "t_true_s": car.t_s,
        }

    def _imu(self, car: CarState) -> FloatArray:
        a = np.array(car.a_ned_m_s2, dtype=float)
        if self.config.with_noise:
            a = a + self.rng.normal(0.0, self.config.imu_sigma_m_s2, 3)
        return a

    # --- stepping -----------------------------------------------------------------------------

    def step(self, car: CarState) -> list[str]:
        """Frames the phone sends at simulation time ``car.t_s``."""
        c = self.config
        self.t_s = car.t_s
        out: list[str] = []
        client = self.client
        if client.sid is None and (
            self._hello_s is None or car.t_s - self._hello_s >= c.hello_retry_s
        ):
            self._hello_s = car.t_s
            out.append(client.hello())
        if client.sid is not None and client.ping_due():
            out.append(client.ping())
        self.counts.sent_other += len(out)
        # GPS: measured at its rate, delivered after the receiver's latency
        if self._next_gps_s is None:
            self._next_gps_s = car.t_s
        while car.t_s >= self._next_gps_s:
            fix = self._gps_fix(car)
            lo, hi = c.gps_latency_s
            delay = float(self.rng.uniform(lo, hi)) if c.with_noise else lo
            self._pending_fixes.append((car.t_s + delay, fix))
            self._next_gps_s += 1.0 / c.gps_rate_hz
        while self._pending_fixes and self._pending_fixes[0][0] <= car.t_s:
            _, fix = self._pending_fixes.popleft()
            if not client.ready:
                self.counts.unready_gps += 1
                continue
            out.append(self._gps_frame(fix))
            self.counts.sent_gps += 1
        # IMU: sampled and sent at its rate
        if self._next_imu_s is None:
            self._next_imu_s = car.t_s
        while car.t_s >= self._next_imu_s:
            self._next_imu_s += 1.0 / c.imu_rate_hz
            if not client.ready:
                self.counts.unready_imu += 1
                continue
            out.append(client.imu(self.mono_s(car.t_s), self._imu(car)))
            self.counts.sent_imu += 1
        return out

    def _gps_frame(self, fix: dict[str, float | None]) -> str:
        t_true = fix["t_true_s"]
        assert t_true is not None
        lat, lon, acc = fix["lat_deg"], fix["lon_deg"], fix["h_accuracy_m"]
        assert lat is not None and lon is not None and acc is not None
        kwargs: dict[str, float | None] = {
            "alt_m": fix["alt_m"],
            "v_accuracy_m": fix["v_accuracy_m"],
            "speed_m_s": fix["speed_m_s"],
            "heading_deg": fix["heading_deg"],
        }
        if self.config.time_base == "mono":
            return self.client.gps(lat, lon, acc, t_mono_s=self.mono_s(t_true), **kwargs)
        return self.client.gps(lat, lon, acc, fix_epoch_s=self.epoch_s(t_true), **kwargs)

    def receive(self, frame: str | bytes) -> list[str]:
        """Read a drone frame; returns the frames to send in answer."""
        before = len(self.client.rejects)
        out = self.client.receive(frame)
        for reject in self.client.rejects[before:]:
            self.counts.rejects[reject.reason] += 1
        if len(self.client.rejects) > 1000:
            del self.client.rejects[:-100]
        self.counts.sent_other += len(out)
        return out


def exchange(
    phone: SimPhone, core: PhoneLinkCore, car: CarState, peer: str = "sim"
) -> list[FrameResult]:
    """Lockstep: step the phone and pass its frames (and its answers to replies) to ``core``."""
    results: list[FrameResult] = []
    pending = deque(phone.step(car))
    while pending:
        result = core.handle_frame(pending.popleft(), Transport.LOCAL, peer)
        results.append(result)
        for reply in result.replies:
            pending.extend(phone.receive(reply))
    return results


# --- real sockets -------------------------------------------------------------------------------


async def _drive(
    phone: SimPhone,
    car: Car,
    send: Callable[[str], None],
    duration_s: float,
    tick_hz: float,
    clock: Callable[[], float],
) -> None:
    """Step ``car`` and ``phone`` in real time for ``duration_s`` and send what is due."""
    t0 = clock() - car.t_s  # simulation time = car time, advancing with the real clock
    phone.time_source = lambda: clock() - t0
    t_stop = clock() + duration_s
    next_t = clock()
    period = 1.0 / tick_hz
    while (now := clock()) < t_stop:
        dt = (now - t0) - car.t_s
        state = car.step(dt) if dt > 0 else car.state()
        for frame in phone.step(state):
            send(frame)
        next_t += period
        if next_t < now - period:  # fell behind (a busy machine): do not burst to catch up
            next_t = now
        await asyncio.sleep(max(0.0, next_t - clock()))


class _UdpSender(asyncio.DatagramProtocol):
    def __init__(self, phone: SimPhone) -> None:
        self.phone = phone
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str | int, ...]) -> None:
        for frame in self.phone.receive(data):
            self.send(frame)

    def send(self, frame: str) -> None:
        if self.transport is not None:
            self.transport.sendto(frame.encode("utf-8"))


async def run_udp(
    phone: SimPhone,
    car: Car,
    host: str,
    port: int,
    duration_s: float,
    tick_hz: float = 200.0,
    clock: Callable[[], float] = time.monotonic,
) -> SimPhoneCounts:
    """Send to the endpoint's UDP port for ``duration_s`` of real time."""
    loop = asyncio.get_running_loop()
    transport, proto = await loop.create_datagram_endpoint(
        lambda: _UdpSender(phone), remote_addr=(host, port)
    )
    try:
        await _drive(phone, car, proto.send, duration_s, tick_hz, clock)
        await asyncio.sleep(0.2)  # let the last replies arrive
    finally:
        transport.close()
    return phone.counts


async def run_websocket(
    phone: SimPhone,
    car: Car,
    url: str,
    duration_s: float,
    tick_hz: float = 200.0,
    clock: Callable[[], float] = time.monotonic,
    verify_tls: bool = False,
) -> SimPhoneCounts:
    """Stream over the endpoint's WebSocket (``wss://host:port/ws``) for ``duration_s``."""
    import aiohttp

    ssl_ctx: ssl.SSLContext | bool = verify_tls
    outbox: asyncio.Queue[str] = asyncio.Queue()
    async with (
        aiohttp.ClientSession() as http,
        http.ws_connect(url, ssl=ssl_ctx, max_msg_size=1 << 20) as ws,
    ):

        async def writer() -> None:
            while True:
                frame = await outbox.get()
                try:
                    await ws.send_str(frame)
                finally:
                    outbox.task_done()

        async def reader() -> None:
            async for msg in ws:
                if msg.type is aiohttp.WSMsgType.TEXT:
                    for frame in phone.receive(msg.data):
                        outbox.put_nowait(frame)

        tasks = [asyncio.create_task(writer()), asyncio.create_task(reader())]
        try:
            await _drive(phone, car, outbox.put_nowait, duration_s, tick_hz, clock)
            await asyncio.wait_for(outbox.join(), timeout=5.0)
            await asyncio.sleep(0.2)  # let the last replies arrive
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
    return phone.counts


def main(argv: list[str] | None = None) -> int:
    """``python -m sim.phone``: a simulated phone on a car, streaming to an endpoint."""
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--token", required=True, help="pairing token the endpoint shows")
    ap.add_argument("--udp", help="HOST:PORT of the endpoint's UDP port")
    ap.add_argument("--ws", help="WebSocket URL, e.g. wss://127.0.0.1:8443/ws")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds to stream")
    ap.add_argument("--gps-hz", type=float, default=1.0)
    ap.add_argument("--imu-hz", type=float, default=25.0)
    ap.add_argument("--speed-kmh", type=float, default=50.0, help="the car's cruise speed")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-base", choices=["epoch", "mono"], default="epoch")
    ap.add_argument("--agent", default="sim/phone", help="name the endpoint shows")
    args = ap.parse_args(argv)
    if (args.udp is None) == (args.ws is None):
        ap.error("give exactly one of --udp and --ws")
    config = SimPhoneConfig(
        gps_rate_hz=args.gps_hz, imu_rate_hz=args.imu_hz, time_base=args.time_base
    )
    phone = SimPhone(
        args.token, config=config, rng=np.random.default_rng(args.seed), agent=args.agent
    )
    car = Car(Road(), SpeedProfile(target_speed_m_s=args.speed_kmh / 3.6))
    tick = max(50.0, 2.0 * args.imu_hz)
    if args.udp is not None:
        host, _, port = args.udp.rpartition(":")
        counts = asyncio.run(run_udp(phone, car, host, int(port), args.duration, tick))
    else:
        counts = asyncio.run(run_websocket(phone, car, args.ws, args.duration, tick))
    summary = {
        "sent_gps": counts.sent_gps,
        "sent_imu": counts.sent_imu,
        "sent_other": counts.sent_other,
        "unready_gps": counts.unready_gps,
        "unready_imu": counts.unready_imu,
        "rejects": dict(counts.rejects),
        "rtt_ms": None if phone.client.last_rtt_s is None else phone.client.last_rtt_s * 1e3,
    }
    sys.stdout.write(json.dumps(summary) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
