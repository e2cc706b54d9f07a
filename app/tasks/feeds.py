"""Loopback UDP JSON feeds from the simulator: tag detections and plain phone samples.

These are the documented channels through which the bundled simulator delivers what the
camera (issue #6) and phone-link (issue #7) adapters deliver on a real vehicle; the tasks
see the same typed measurements either way. One JSON object per datagram, times on the
vehicle's monotonic clock (the simulator runs on the same machine, so ``time.monotonic``
is shared):

Camera feed (``[vehicle.feeds] camera_udp_port``), one datagram per processed frame::

    {"type": "frame", "camera": "gimbal" | "bottom", "t_s": 1234.567,
     "detections": [{"p_tag_cam_m": [x, y, z], "R_ned_from_cam": [[...], [...], [...]],
                     "sigma_m": 0.05, "tag_id": 0, "decision_margin": 60.0,
                     "lever_arm_body_m": [0, 0, 0.1], "R_ned_from_body": [[...], ...]}]}

A frame with an empty ``detections`` list still counts as a delivered frame.

Phone feed (``[vehicle.feeds] phone_udp_port``)::

    {"type": "gps", "t_s": ..., "lat_deg": ..., "lon_deg": ..., "alt_m": ...,
     "h_accuracy_m": 3.0, "v_accuracy_m": 6.0, "speed_m_s": 13.9, "heading_rad": 0.0}
    {"type": "imu", "t_s": ..., "a_ned_m_s2": [an, ae, ad]}

Anything malformed is counted and dropped; it never reaches the filter.
"""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.frames import FloatArray
from app.measurements import CameraId, Measurement, PhoneGpsFix, PhoneImuSample, TagDetection

MAX_DATAGRAM_BYTES = 65_000


@dataclass(slots=True)
class FeedStats:
    """What a feed has received."""

    datagrams: int = 0
    frames: int = 0
    detections: int = 0
    gps: int = 0
    imu: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    last_frame_t_s: dict[str, float] = field(default_factory=dict)
    last_t_s: float | None = None

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1


class FeedError(ValueError):
    """A datagram was refused; the message is the counted reason."""


def _vec3(v: Any, name: str) -> FloatArray:
    a = np.asarray(v, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise FeedError(f"bad {name}")
    return a


def _mat3(v: Any, name: str) -> FloatArray:
    a = np.asarray(v, dtype=float)
    if a.shape != (3, 3) or not np.all(np.isfinite(a)):
        raise FeedError(f"bad {name}")
    if abs(float(np.linalg.det(a)) - 1.0) > 1e-3:
        raise FeedError(f"{name} is not a rotation")
    return a


def _num(d: dict[str, Any], key: str, optional: bool = False) -> float | None:
    v = d.get(key)
    if v is None:
        if optional:
            return None
        raise FeedError(f"missing {key}")
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
        raise FeedError(f"bad {key}")
    return float(v)


def parse_camera_datagram(
    data: bytes, t_arrival_s: float
) -> tuple[CameraId, float, list[TagDetection]]:
    """(camera, frame time, detections) of one camera-feed datagram; raises FeedError."""
    d = _load(data)
    if d.get("type") != "frame":
        raise FeedError("not a frame")
    try:
        camera = CameraId(str(d.get("camera")))
    except ValueError:
        raise FeedError("bad camera") from None
    t_s = _num(d, "t_s")
    assert t_s is not None
    raw = d.get("detections", [])
    if not isinstance(raw, list):
        raise FeedError("bad detections")
    out = []
    for det in raw:
        if not isinstance(det, dict):
            raise FeedError("bad detection")
        lever = det.get("lever_arm_body_m")
        R_body = det.get("R_ned_from_body")
        tag_id = det.get("tag_id", 0)
        if not isinstance(tag_id, int) or isinstance(tag_id, bool):
            raise FeedError("bad tag_id")
        out.append(
            TagDetection(
                t_s=t_s,
                camera=camera,
                p_tag_cam_m=_vec3(det.get("p_tag_cam_m"), "p_tag_cam_m"),
                R_ned_from_cam=_mat3(det.get("R_ned_from_cam"), "R_ned_from_cam"),
                sigma_m=_num(det, "sigma_m", optional=True),
                tag_id=tag_id,
                decision_margin=_num(det, "decision_margin", optional=True) or 0.0,
                t_arrival_s=t_arrival_s,
                R_ned_from_body=None if R_body is None else _mat3(R_body, "R_ned_from_body"),
                lever_arm_body_m=None if lever is None else _vec3(lever, "lever_arm_body_m"),
            )
        )
    return camera, t_s, out


def parse_phone_datagram(data: bytes, t_arrival_s: float) -> PhoneGpsFix | PhoneImuSample:
    """One phone-feed datagram as a typed measurement; raises FeedError."""
    d = _load(data)
    kind = d.get("type")
    t_s = _num(d, "t_s")
    assert t_s is not None
    if kind == "imu":
        return PhoneImuSample(
            t_s=t_s, a_ned_m_s2=_vec3(d.get("a_ned_m_s2"), "a_ned_m_s2"), t_arrival_s=t_arrival_s
        )
    if kind != "gps":
        raise FeedError("unknown type")
    lat, lon, alt = _num(d, "lat_deg"), _num(d, "lon_deg"), _num(d, "alt_m")
    h_acc, v_acc = _num(d, "h_accuracy_m"), _num(d, "v_accuracy_m")
    assert lat is not None and lon is not None and alt is not None
    assert h_acc is not None and v_acc is not None
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise FeedError("lat/lon out of range")
    if h_acc <= 0.0 or v_acc <= 0.0:
        raise FeedError("accuracy not positive")
    return PhoneGpsFix(
        t_s=t_s,
        lat_deg=lat,
        lon_deg=lon,
        alt_m=alt,
        h_accuracy_m=h_acc,
        v_accuracy_m=v_acc,
        speed_m_s=_num(d, "speed_m_s", optional=True),
        heading_rad=_num(d, "heading_rad", optional=True),
        t_arrival_s=t_arrival_s,
    )


def _load(data: bytes) -> dict[str, Any]:
    if len(data) > MAX_DATAGRAM_BYTES:
        raise FeedError("too large")
    try:
        d = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise FeedError("not JSON") from None
    if not isinstance(d, dict):
        raise FeedError("not an object")
    return d


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, handle: Callable[[bytes], None]) -> None:
        self.handle = handle

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self.handle(data)


class UdpCameraFeed:
    """Receives the simulator's tag detections; counts frames per camera."""

    def __init__(self, host: str, port: int, clock: Callable[[], float]) -> None:
        self.host, self.port, self.clock = host, port, clock
        self.stats = FeedStats()

    async def run(
        self,
        on_detection: Callable[[TagDetection], None],
        on_frame: Callable[[CameraId, float], None] | None = None,
    ) -> None:
        """Listen until cancelled."""

        def handle(data: bytes) -> None:
            now = self.clock()
            self.stats.datagrams += 1
            try:
                camera, t_s, dets = parse_camera_datagram(data, now)
            except FeedError as exc:
                self.stats.reject(str(exc))
                return
            self.stats.frames += 1
            self.stats.last_frame_t_s[camera.value] = t_s
            self.stats.last_t_s = now
            if on_frame is not None:
                on_frame(camera, t_s)
            for det in dets:
                self.stats.detections += 1
                on_detection(det)

        await _serve(self.host, self.port, handle)


class UdpPhoneFeed:
    """Receives the simulator's plain phone feed (GPS fixes and IMU samples)."""

    def __init__(self, host: str, port: int, clock: Callable[[], float]) -> None:
        self.host, self.port, self.clock = host, port, clock
        self.stats = FeedStats()

    async def run(self, on_measurement: Callable[[Measurement], None]) -> None:
        def handle(data: bytes) -> None:
            now = self.clock()
            self.stats.datagrams += 1
            try:
                m = parse_phone_datagram(data, now)
            except FeedError as exc:
                self.stats.reject(str(exc))
                return
            if isinstance(m, PhoneGpsFix):
                self.stats.gps += 1
            else:
                self.stats.imu += 1
            self.stats.last_t_s = now
            on_measurement(m)

        await _serve(self.host, self.port, handle)


async def _serve(host: str, port: int, handle: Callable[[bytes], None]) -> None:
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(
        lambda: _Protocol(handle), local_addr=(host, port)
    )
    try:
        await asyncio.Event().wait()  # until cancelled
    finally:
        transport.close()
