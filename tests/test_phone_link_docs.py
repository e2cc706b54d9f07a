"""docs/phone-link.md: its examples are valid frames and messages, and it names every reason."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from app.phone_link.auth import Keys
from app.phone_link.reasons import Reason
from app.phone_link.schema import CLIENT_MESSAGE, ENVELOPE, SERVER_MESSAGE

DOC = Path(__file__).resolve().parent.parent / "docs" / "phone-link.md"
EXAMPLE_TOKEN = "ExampleToken_0123456789"


def _json_blocks() -> list[str]:
    return re.findall(r"```json\n(.*?)```", DOC.read_text(), re.S)


def test_every_example_validates_and_every_mac_verifies() -> None:
    keys = Keys.from_token(EXAMPLE_TOKEN)
    blocks = _json_blocks()
    seen: set[str] = set()
    for block in blocks:
        obj = json.loads(block)
        msg: Any
        if "mac" in obj:
            env = ENVELOPE.validate_python(obj)
            data = env.m.encode()
            if keys.verify_c2s(data, env.mac):
                msg = CLIENT_MESSAGE.validate_json(env.m)
            else:
                assert keys.verify_s2c(data, env.mac), f"MAC of {block[:60]} does not verify"
                msg = SERVER_MESSAGE.validate_json(env.m)
            seen.add("envelope")
        elif obj["type"] in ("hello", "gps", "imu", "ping", "sync"):
            msg = CLIENT_MESSAGE.validate_json(block)
        else:
            msg = SERVER_MESSAGE.validate_python(obj)
        seen.add(str(msg.type))
    assert seen == {"envelope", "hello", "gps", "imu", "ping", "sync"} | {
        "welcome",
        "pong",
        "reject",
        "status",
    }


def test_every_refusal_reason_is_documented() -> None:
    text = DOC.read_text()
    for reason in Reason:
        assert f"`{reason}`" in text, f"{reason} missing from docs/phone-link.md"
