"""The sender's side of the wire protocol, sans-IO: for native senders, the simulator's
phone and the tests (the browser page, ``static/phone.js``, implements the same thing).

A session: ``hello`` -> the drone's ``welcome`` (session id) -> ``ping`` -> ``pong`` ->
``sync`` (the drone now knows the clock offset) -> ``gps`` / ``imu`` messages, with a
ping every ``ping_period_s``. :meth:`PhoneClient.receive` reads a drone frame and returns
the frames to send in answer (the sync after a pong, a new hello after 'unknown session').
"""

from __future__ import annotations

import json
import secrets
from collections.abc import Callable, Iterable
from typing import Any

from pydantic import ValidationError

from app.phone_link.auth import Keys, mac_hex
from app.phone_link.reasons import Reason
from app.phone_link.schema import (
    ENVELOPE,
    PROTOCOL_VERSION,
    SERVER_MESSAGE,
    Pong,
    Reject,
    Status,
    Welcome,
)


def encode_frame(message: dict[str, Any] | str, key: Keys | bytes) -> str:
    """An envelope for ``message`` (a dict, or already JSON text) signed phone-to-drone.

    ``key`` is the pairing's :class:`Keys`, or a raw phone-to-drone key.
    """
    text = message if isinstance(message, str) else json.dumps(message, separators=(",", ":"))
    data = text.encode("utf-8")
    mac = key.sign_c2s(data) if isinstance(key, Keys) else mac_hex(key, data)
    return json.dumps({"m": text, "mac": mac}, separators=(",", ":"))


class PhoneClient:
    """One sender's protocol state: session id, sequence numbers, pings, what came back.

    ``mono_s`` is the sender's monotonic clock [s]; ``epoch_s`` its wall clock [s since
    1970] (used only for ``sent_epoch_ms``; may be None).
    """

    def __init__(
        self,
        token: str,
        mono_s: Callable[[], float],
        epoch_s: Callable[[], float] | None = None,
        agent: str = "python",
    ) -> None:
        self.keys = Keys.from_token(token)
        self.mono_s = mono_s
        self.epoch_s = epoch_s
        self.agent = agent
        self.sid: str | None = None
        self.seq = 0
        self.welcome: Welcome | None = None
        self.status: Status | None = None
        self.rejects: list[Reject] = []
        self.synced = False
        self.unverified = 0
        self._nonce: str | None = None
        self._ping_id = 0
        self._pings: dict[int, float] = {}
        self.last_ping_s: float | None = None
        self.last_rtt_s: float | None = None

    @property
    def ready(self) -> bool:
        """Has a session whose clock offset the drone knows: measurements will be used."""
        return self.sid is not None and self.synced

    def _now_fields(self) -> dict[str, Any]:
        out: dict[str, Any] = {"sent_mono_ms": self.mono_s() * 1000.0}
        if self.epoch_s is not None:
            out["sent_epoch_ms"] = self.epoch_s() * 1000.0
        return out

    def sign(self, message: dict[str, Any] | str) -> str:
        """Sign any message, a dict or JSON text (tests use it to build hostile ones)."""
        return encode_frame(message, self.keys)

    def hello(self) -> str:
        """Open (or reopen) a session."""
        self._nonce = secrets.token_urlsafe(16)
        self.sid = None
        self.synced = False
        self._pings.clear()
        msg: dict[str, Any] = {
            "v": PROTOCOL_VERSION,
            "type": "hello",
            "nonce": self._nonce,
            "agent": self.agent,
            **self._now_fields(),
        }
        return self.sign(msg)

    def _session_msg(self, type_: str, **fields: Any) -> str:
        if self.sid is None:
            raise RuntimeError("no session: send hello() and wait for the welcome")
        self.seq += 1
        msg: dict[str, Any] = {
            "v": PROTOCOL_VERSION,
            "type": type_,
            "sid": self.sid,
            "seq": self.seq,
            **self._now_fields(),
            **fields,
        }
        return self.sign(msg)

    def ping(self) -> str:
        self._ping_id += 1
        self._pings[self._ping_id] = self.mono_s()
        if len(self._pings) > 16:
            self._pings.pop(min(self._pings))
        self.last_ping_s = self.mono_s()
        return self._session_msg("ping", ping_id=self._ping_id)

    def ping_due(self) -> bool:
        if self.sid is None or self.welcome is None:
            return False
        if self.last_ping_s is None:
            return True
        return self.mono_s() - self.last_ping_s >= self.welcome.ping_period_s

    def gps(
        self,
        lat_deg: float,
        lon_deg: float,
        h_accuracy_m: float,
        *,
        alt_m: float | None = None,
        v_accuracy_m: float | None = None,
        speed_m_s: float | None = None,
        heading_deg: float | None = None,
        t_mono_s: float | None = None,
        fix_epoch_s: float | None = None,
    ) -> str:
        """A GPS fix, timed on the monotonic clock (``t_mono_s``) or the wall clock."""
        fields: dict[str, Any] = {
            "lat_deg": lat_deg,
            "lon_deg": lon_deg,
            "alt_m": alt_m,
            "h_accuracy_m": h_accuracy_m,
            "v_accuracy_m": v_accuracy_m,
            "speed_m_s": speed_m_s,
            "heading_deg": heading_deg,
        }
        if t_mono_s is not None:
            fields["t_mono_ms"] = t_mono_s * 1000.0
        if fix_epoch_s is not None:
            fields["fix_epoch_ms"] = fix_epoch_s * 1000.0
        return self._session_msg("gps", **fields)

    def imu(self, t_mono_s: float, a_ned_m_s2: Iterable[float]) -> str:
        a = [float(x) for x in a_ned_m_s2]
        return self._session_msg("imu", t_mono_ms=t_mono_s * 1000.0, a_ned_m_s2=a)

    def receive(self, frame: str | bytes) -> list[str]:
        """Read a drone frame; returns the frames to send in answer."""
        try:
            env = ENVELOPE.validate_json(frame)
            if not self.keys.verify_s2c(env.m.encode("utf-8"), env.mac):
                self.unverified += 1
                return []
            msg = SERVER_MESSAGE.validate_json(env.m)
        except (ValidationError, UnicodeEncodeError):
            self.unverified += 1
            return []
        if isinstance(msg, Welcome):
            if msg.nonce != self._nonce:
                self.unverified += 1  # an old or someone else's welcome
                return []
            self.welcome = msg
            self.sid = msg.sid
            self.seq = 0
            self.last_ping_s = None
            return [self.ping()]
        if isinstance(msg, Pong):
            t1 = self._pings.pop(msg.ping_id, None)
            if t1 is None or msg.sid != self.sid:
                return []
            t4 = self.mono_s()
            self.last_rtt_s = t4 - t1
            out = self._session_msg("sync", ping_id=msg.ping_id, pong_rx_mono_ms=t4 * 1000.0)
            self.synced = True
            return [out]
        if isinstance(msg, Status):
            self.status = msg
            return []
        self.rejects.append(msg)
        if msg.reason in (Reason.UNKNOWN_SESSION, Reason.NO_CLOCK_SYNC) and self.sid is not None:
            if msg.reason == Reason.UNKNOWN_SESSION:
                return [self.hello()]
            if self.ping_due() or self.last_ping_s is None:
                return [self.ping()]
        return []
