"""Which message may travel on which key, and does its body agree with its key.

The router ACL only proves who wrote to a key; the body could still name another robot or
seq. A receiver therefore checks that Keyframe robot1/7 really arrived on
``pinnet/<fleet>/robot1/keyframe/7`` before trusting it.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Final

from .codec import decode
from .errors import ProtocolError
from .keys import KeyKind, ParsedKey, parse_key
from .messages import Message

__all__ = ["KEY_MESSAGE_KINDS", "check_message_key", "decode_at"]

#: Message kinds allowed on each key kind. An empty set: the key carries no payload
#: (liveliness tokens). None: this schema version does not fix the payload yet.
KEY_MESSAGE_KINDS: Final[Mapping[KeyKind, frozenset[str] | None]] = MappingProxyType(
    {
        KeyKind.KEYFRAME: frozenset({"Keyframe"}),
        KeyKind.SCAN: frozenset({"ScanRequest", "ScanReply"}),
        KeyKind.ALIVE: frozenset(),
        KeyKind.ACK: frozenset({"Ack"}),
        KeyKind.STATUS: frozenset({"RobotStatus"}),
        KeyKind.MAP_UPDATE: frozenset({"MapUpdate"}),
        KeyKind.MAP_LOOPS: frozenset({"AcceptedLoop"}),
        KeyKind.MAP_STATUS: None,
        KeyKind.MAP_LOCALIZE: frozenset({"LocalizeRequest"}),   # the reply is JSON
    }
)


def _allowed(parsed: ParsedKey, key: object) -> frozenset[str] | None:
    allowed = KEY_MESSAGE_KINDS[parsed.kind]
    if allowed is not None and not allowed:
        raise ProtocolError(f"key {str(key)[:100]!r}: {parsed.kind} keys carry no message")
    return allowed


def check_message_key(key: object, msg: Message) -> ParsedKey:
    """Parse `key` and check that `msg` may travel on it: the right kind, and for robot
    keys the same robot (and, for keyframe/scan keys, the same seq). Returns the parsed key."""
    parsed = parse_key(key)
    allowed = _allowed(parsed, key)
    if allowed is not None and msg.kind not in allowed:
        raise ProtocolError(f"key {str(key)!r}: carries {' or '.join(sorted(allowed))}, not {msg.kind}")
    if parsed.robot is not None:
        robot = getattr(msg, "robot", None)
        if robot != parsed.robot:
            raise ProtocolError(
                f"{msg.kind}.robot: {robot!r} does not match robot {parsed.robot!r} of key {str(key)!r}"
            )
    if parsed.seq is not None:
        seq = getattr(msg, "seq", None)
        if seq != parsed.seq:
            raise ProtocolError(
                f"{msg.kind}.seq: {seq!r} does not match seq {parsed.seq} of key {str(key)!r}"
            )
    return parsed


def decode_at(key: object, data: bytes | bytearray | memoryview) -> Message:
    """decode() a sample received on `key`, refusing kinds that do not belong there and
    bodies that disagree with the key (check_message_key). Only ProtocolError escapes."""
    parsed = parse_key(key)
    msg = decode(data, expected_kind=_allowed(parsed, key))
    check_message_key(key, msg)
    return msg
