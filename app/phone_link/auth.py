"""Pairing and authentication: the per-flight token, message MACs, replay and rate guards.

The token is a random string shown at start (text and QR). Both ends derive two keys from
it, one per direction, so that a drone message can never be replayed as a phone message:

    key_c2s = HMAC-SHA256(token, "rooflander phone-link v1 phone-to-drone")
    key_s2c = HMAC-SHA256(token, "rooflander phone-link v1 drone-to-phone")
    mac     = hex(HMAC-SHA256(key, utf8(message text)))

Time arguments are seconds on the vehicle's monotonic clock; nothing here reads a clock.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections import OrderedDict
from dataclasses import dataclass, field

LABEL_C2S = b"rooflander phone-link v1 phone-to-drone"
LABEL_S2C = b"rooflander phone-link v1 drone-to-phone"


def derive_key(token: str, label: bytes) -> bytes:
    """One direction's HMAC key from the pairing token."""
    return hmac.new(token.encode("utf-8"), label, hashlib.sha256).digest()


def mac_hex(key: bytes, message: bytes) -> str:
    """HMAC-SHA256 of ``message`` as lowercase hex."""
    return hmac.new(key, message, hashlib.sha256).hexdigest()


def new_token(n_bytes: int) -> str:
    """A fresh URL-safe random token of ``n_bytes`` of entropy.

    Never starts with '-' or '_', so it can be typed as a command-line argument.
    """
    while True:
        token = secrets.token_urlsafe(n_bytes)
        if token[0] not in "-_":
            return token


@dataclass(frozen=True, slots=True)
class Keys:
    """Both directions' keys of one token."""

    token: str
    c2s: bytes
    s2c: bytes

    @classmethod
    def from_token(cls, token: str) -> Keys:
        return cls(token, derive_key(token, LABEL_C2S), derive_key(token, LABEL_S2C))

    def sign_s2c(self, message: bytes) -> str:
        return mac_hex(self.s2c, message)

    def sign_c2s(self, message: bytes) -> str:
        return mac_hex(self.c2s, message)

    def verify_c2s(self, message: bytes, mac: str) -> bool:
        return hmac.compare_digest(mac_hex(self.c2s, message), mac)

    def verify_s2c(self, message: bytes, mac: str) -> bool:
        return hmac.compare_digest(mac_hex(self.s2c, message), mac)


@dataclass
class Pairing:
    """The current token, when it expires, and the tokens it replaced (to say 'expired')."""

    keys: Keys
    issued_s: float
    lifetime_s: float
    retired: list[Keys] = field(default_factory=list)

    @property
    def token(self) -> str:
        return self.keys.token

    @property
    def expires_s(self) -> float:
        return self.issued_s + self.lifetime_s

    def expired(self, now_s: float) -> bool:
        return now_s >= self.expires_s

    def rotate(self, token: str, now_s: float, keep_retired: int = 8) -> None:
        """Replace the token; messages signed with the old one are refused as expired."""
        self.retired = [self.keys, *self.retired][:keep_retired]
        self.keys = Keys.from_token(token)
        self.issued_s = now_s


class ReplayWindow:
    """Sliding anti-replay window over sequence numbers (as IPsec/DTLS do).

    Accepts each sequence number once: anything above the highest seen, or within
    ``size`` below it and not seen yet (UDP may reorder). Older or repeated ones are replays.
    """

    __slots__ = ("_bits", "highest", "size")

    def __init__(self, size: int) -> None:
        self.size = size
        self.highest = 0
        self._bits = 0  # bit i set: highest - i was seen

    def check_and_mark(self, seq: int) -> bool:
        """True (and remembered) if ``seq`` is new; False for a replay or a too-old number."""
        if seq > self.highest:
            shift = seq - self.highest
            if shift >= self.size:  # never shift by a sender-chosen huge amount
                self._bits = 1
            else:
                self._bits = ((self._bits << shift) | 1) & ((1 << self.size) - 1)
            self.highest = seq
            return True
        offset = self.highest - seq
        if offset >= self.size:
            return False
        mask = 1 << offset
        if self._bits & mask:
            return False
        self._bits |= mask
        return True


class NonceCache:
    """Hello nonces already used (bounded; the oldest are forgotten first)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._seen: OrderedDict[str, None] = OrderedDict()

    def add_if_new(self, nonce: str) -> bool:
        if nonce in self._seen:
            return False
        self._seen[nonce] = None
        if len(self._seen) > self.capacity:
            self._seen.popitem(last=False)
        return True

    def clear(self) -> None:
        self._seen.clear()


class TokenBucket:
    """Rate limit: ``rate_hz`` tokens per second, at most ``burst`` saved up."""

    __slots__ = ("burst", "level", "rate_hz", "t_s")

    def __init__(self, rate_hz: float, burst: float, now_s: float) -> None:
        self.rate_hz = rate_hz
        self.burst = burst
        self.level = burst
        self.t_s = now_s

    def allow(self, now_s: float, cost: float = 1.0) -> bool:
        dt = now_s - self.t_s
        if dt > 0.0:
            self.level = min(self.burst, self.level + dt * self.rate_hz)
            self.t_s = now_s
        if self.level >= cost:
            self.level -= cost
            return True
        return False


class BucketTable:
    """Token buckets per key (a sender's address), least recently used ones dropped."""

    def __init__(self, rate_hz: float, burst: float, capacity: int) -> None:
        self.rate_hz = rate_hz
        self.burst = burst
        self.capacity = capacity
        self._buckets: OrderedDict[str, TokenBucket] = OrderedDict()

    def allow(self, key: str, now_s: float) -> bool:
        bucket = self._buckets.get(key)
        if bucket is None:
            bucket = TokenBucket(self.rate_hz, self.burst, now_s)
            self._buckets[key] = bucket
            if len(self._buckets) > self.capacity:
                self._buckets.popitem(last=False)
        else:
            self._buckets.move_to_end(key)
        return bucket.allow(now_s)
