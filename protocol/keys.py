"""Zenoh key expressions: builders, wildcard subscriptions and a strict parser.

Layout (fleet and robot ids obey protocol.ids; seq is a canonical decimal int64)::

    pinnet/<fleet>/<robot>/keyframe/<seq>   Keyframe          robot -> server
    pinnet/<fleet>/<robot>/scan/<seq>       ScanRequest/Reply  server queries, robot replies
    pinnet/<fleet>/<robot>/alive            liveliness token  (no payload)
    pinnet/<fleet>/<robot>/status           RobotStatus       robot -> anyone
    pinnet/<fleet>/<robot>/ack              Ack               server -> robot
    pinnet/<fleet>/map/update               MapUpdate         server -> anyone
    pinnet/<fleet>/map/loops                AcceptedLoop      server -> anyone
    pinnet/<fleet>/map/status               (server status)
    pinnet/<fleet>/map/localize             (localisation queryable)

Everything a robot writes lives under ``pinnet/<fleet>/<robot>/**`` so a router ACL can
confine each robot to its own prefix; "map" is therefore a reserved robot id. Note that
``status_wildcard`` (``pinnet/<fleet>/*/status``) also matches ``pinnet/<fleet>/map/status``:
use parse_key on each sample (robot is None for map keys).
"""

from __future__ import annotations

import enum
import re
from typing import Final, NamedTuple

from . import limits
from .errors import ProtocolError
from .ids import check_fleet_id, check_robot_id, is_valid_id
from .validation import check_int

__all__ = [
    "ROOT",
    "KeyKind",
    "ParsedKey",
    "keyframe_key",
    "scan_key",
    "alive_key",
    "ack_key",
    "status_key",
    "map_update_key",
    "map_loops_key",
    "map_status_key",
    "map_localize_key",
    "keyframe_wildcard",
    "scan_wildcard",
    "alive_wildcard",
    "ack_wildcard",
    "status_wildcard",
    "robot_wildcard",
    "map_wildcard",
    "fleet_wildcard",
    "parse_key",
]

#: First chunk of every key of this protocol.
ROOT: Final[str] = "pinnet"

#: The map chunk, where a robot id would otherwise be.
_MAP: Final[str] = "map"


class KeyKind(str, enum.Enum):
    """What a key addresses. A str, so ``kind == "keyframe"`` works."""

    KEYFRAME = "keyframe"
    SCAN = "scan"
    ALIVE = "alive"
    ACK = "ack"
    STATUS = "status"
    MAP_UPDATE = "map_update"
    MAP_LOOPS = "map_loops"
    MAP_STATUS = "map_status"
    MAP_LOCALIZE = "map_localize"

    def __str__(self) -> str:
        return self.value


class ParsedKey(NamedTuple):
    """parse_key's result; unpacks as (fleet, robot, kind, seq)."""

    fleet: str
    robot: str | None  #: None for map keys
    kind: KeyKind
    seq: int | None  #: only for KEYFRAME and SCAN


_SEQ_KINDS: Final = {"keyframe": KeyKind.KEYFRAME, "scan": KeyKind.SCAN}
_ROBOT_KINDS: Final = {"alive": KeyKind.ALIVE, "ack": KeyKind.ACK, "status": KeyKind.STATUS}
_MAP_KINDS: Final = {
    "update": KeyKind.MAP_UPDATE,
    "loops": KeyKind.MAP_LOOPS,
    "status": KeyKind.MAP_STATUS,
    "localize": KeyKind.MAP_LOCALIZE,
}
# Canonical decimal only (no sign, no leading zeros), so one keyframe has one key.
_SEQ_PATTERN: Final = re.compile(r"0|[1-9][0-9]{0,18}")


# ---- builders ----------------------------------------------------------------------------


def _robot_prefix(fleet: str, robot: str) -> str:
    return f"{ROOT}/{check_fleet_id(fleet, 'fleet')}/{check_robot_id(robot, 'robot')}"


def keyframe_key(fleet: str, robot: str, seq: int) -> str:
    """``pinnet/<fleet>/<robot>/keyframe/<seq>``"""
    return f"{_robot_prefix(fleet, robot)}/keyframe/{check_int(seq, 'seq')}"


def scan_key(fleet: str, robot: str, seq: int) -> str:
    """``pinnet/<fleet>/<robot>/scan/<seq>``"""
    return f"{_robot_prefix(fleet, robot)}/scan/{check_int(seq, 'seq')}"


def alive_key(fleet: str, robot: str) -> str:
    """``pinnet/<fleet>/<robot>/alive`` (a liveliness token)"""
    return f"{_robot_prefix(fleet, robot)}/alive"


def ack_key(fleet: str, robot: str) -> str:
    """``pinnet/<fleet>/<robot>/ack``"""
    return f"{_robot_prefix(fleet, robot)}/ack"


def status_key(fleet: str, robot: str) -> str:
    """``pinnet/<fleet>/<robot>/status``"""
    return f"{_robot_prefix(fleet, robot)}/status"


def _map_key(fleet: str, suffix: str) -> str:
    return f"{ROOT}/{check_fleet_id(fleet, 'fleet')}/{_MAP}/{suffix}"


def map_update_key(fleet: str) -> str:
    """``pinnet/<fleet>/map/update``"""
    return _map_key(fleet, "update")


def map_loops_key(fleet: str) -> str:
    """``pinnet/<fleet>/map/loops``"""
    return _map_key(fleet, "loops")


def map_status_key(fleet: str) -> str:
    """``pinnet/<fleet>/map/status``"""
    return _map_key(fleet, "status")


def map_localize_key(fleet: str) -> str:
    """``pinnet/<fleet>/map/localize``"""
    return _map_key(fleet, "localize")


# ---- wildcards ---------------------------------------------------------------------------


def _robot_or_star(fleet: str, robot: str | None) -> str:
    if robot is None:
        return f"{ROOT}/{check_fleet_id(fleet, 'fleet')}/*"
    return _robot_prefix(fleet, robot)


def keyframe_wildcard(fleet: str, robot: str | None = None) -> str:
    """Keyframes of every robot (``pinnet/<fleet>/*/keyframe/*``) or of one robot."""
    return f"{_robot_or_star(fleet, robot)}/keyframe/*"


def scan_wildcard(fleet: str, robot: str | None = None) -> str:
    """Scan keys of every robot, or of one (what a robot's scan queryable declares)."""
    return f"{_robot_or_star(fleet, robot)}/scan/*"


def alive_wildcard(fleet: str) -> str:
    """``pinnet/<fleet>/*/alive``: liveliness of every robot."""
    return f"{_robot_or_star(fleet, None)}/alive"


def ack_wildcard(fleet: str) -> str:
    """``pinnet/<fleet>/*/ack``: acknowledgements to every robot."""
    return f"{_robot_or_star(fleet, None)}/ack"


def status_wildcard(fleet: str) -> str:
    """``pinnet/<fleet>/*/status``: every robot's status; also matches map/status."""
    return f"{_robot_or_star(fleet, None)}/status"


def robot_wildcard(fleet: str, robot: str) -> str:
    """``pinnet/<fleet>/<robot>/**``: everything a robot may write (its ACL rule)."""
    return f"{_robot_prefix(fleet, robot)}/**"


def map_wildcard(fleet: str) -> str:
    """``pinnet/<fleet>/map/**``: everything the server publishes about the map."""
    return f"{ROOT}/{check_fleet_id(fleet, 'fleet')}/{_MAP}/**"


def fleet_wildcard(fleet: str) -> str:
    """``pinnet/<fleet>/**``: all traffic of a fleet (what the recorder subscribes to)."""
    return f"{ROOT}/{check_fleet_id(fleet, 'fleet')}/**"


# ---- parser ------------------------------------------------------------------------------


def parse_key(key: object) -> ParsedKey:
    """Split a concrete key of this protocol; ProtocolError for anything else.

    Accepts a str or anything whose str() is the key (e.g. a zenoh.KeyExpr). Wildcards,
    foreign roots, reserved or malformed ids and non-canonical seqs are all refused.
    """
    if not isinstance(key, str):
        try:
            key = str(key)
        except Exception as exc:
            raise ProtocolError(f"key: cannot read {type(key).__name__} as a key expression") from exc
    if len(key) > limits.MAX_KEY_LEN:
        raise ProtocolError(f"key: {len(key)} characters, at most {limits.MAX_KEY_LEN}")
    chunks = key.split("/")
    shown = repr(key) if len(key) <= 100 else repr(key[:97] + "...")
    if len(chunks) < 4 or chunks[0] != ROOT:
        raise ProtocolError(f"key {shown}: not a {ROOT}/<fleet>/... key of this protocol")
    fleet, owner, kind = chunks[1], chunks[2], chunks[3]
    if not is_valid_id(fleet):
        raise ProtocolError(f"key {shown}: invalid fleet id {fleet!r}")

    if owner == _MAP:
        if len(chunks) == 4 and kind in _MAP_KINDS:
            return ParsedKey(fleet, None, _MAP_KINDS[kind], None)
        raise ProtocolError(f"key {shown}: unknown map key (known: map/{', map/'.join(_MAP_KINDS)})")

    if not is_valid_id(owner):
        raise ProtocolError(f"key {shown}: invalid robot id {owner!r}")
    if kind in _SEQ_KINDS:
        if len(chunks) != 5 or _SEQ_PATTERN.fullmatch(chunks[4]) is None:
            raise ProtocolError(f"key {shown}: {kind} keys end in /<seq>, a canonical decimal int")
        seq = int(chunks[4])
        if seq > limits.MAX_INT:
            raise ProtocolError(f"key {shown}: seq {seq} exceeds {limits.MAX_INT}")
        return ParsedKey(fleet, owner, _SEQ_KINDS[kind], seq)
    if kind in _ROBOT_KINDS and len(chunks) == 4:
        return ParsedKey(fleet, owner, _ROBOT_KINDS[kind], None)
    raise ProtocolError(f"key {shown}: unknown robot key kind {kind[:32]!r}")
