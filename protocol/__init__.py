"""PinNet Fleet wire protocol: message types, msgpack codec, validation, Zenoh keys.

Depends on numpy and msgpack only (no torch, gtsam, open3d or Zenoh session), so every
process, tool and test can speak the protocol. Importing it has no side effects.

    data = protocol.encode(keyframe)                     # validates, then packs
    msg = protocol.decode(data, expected_kind="Keyframe") # validated or ProtocolError
    msg = protocol.decode_at(str(sample.key_expr), data)  # + kind/robot/seq agree with key
"""

from __future__ import annotations

from . import limits
from .arrays import ALLOWED_DTYPES, decode_array, encode_array
from .codec import decode, encode
from .errors import ProtocolError
from .ids import RESERVED_ROBOT_IDS, check_fleet_id, check_robot_id, is_valid_id
from .keys import (
    ROOT,
    KeyKind,
    ParsedKey,
    ack_key,
    ack_wildcard,
    alive_key,
    alive_wildcard,
    fleet_wildcard,
    keyframe_key,
    keyframe_wildcard,
    map_localize_key,
    map_loops_key,
    map_status_key,
    map_update_key,
    map_wildcard,
    parse_key,
    robot_wildcard,
    scan_key,
    scan_wildcard,
    status_key,
    status_wildcard,
)
from .messages import (
    DESCRIPTOR_DTYPES,
    KEYPOINT_DTYPES,
    SCORE_DTYPES,
    MESSAGE_TYPES,
    AcceptedLoop,
    Ack,
    Keyframe,
    KeyframePoses,
    MapUpdate,
    Message,
    RobotStatus,
    ScanReply,
    LocalizeRequest,
    ScanRequest,
)
from .routing import KEY_MESSAGE_KINDS, check_message_key, decode_at
from .version import SCHEMA_VERSION, SUPPORTED_SCHEMA_VERSIONS

__all__ = [
    # errors / version / limits
    "ProtocolError",
    "SCHEMA_VERSION",
    "SUPPORTED_SCHEMA_VERSIONS",
    "limits",
    # messages
    "Message",
    "Keyframe",
    "ScanRequest",
    "ScanReply",
    "LocalizeRequest",
    "MapUpdate",
    "KeyframePoses",
    "AcceptedLoop",
    "RobotStatus",
    "Ack",
    "MESSAGE_TYPES",
    "DESCRIPTOR_DTYPES",
    "KEYPOINT_DTYPES",
    "SCORE_DTYPES",
    # codec
    "encode",
    "decode",
    "encode_array",
    "decode_array",
    "ALLOWED_DTYPES",
    # ids and keys
    "RESERVED_ROBOT_IDS",
    "is_valid_id",
    "check_fleet_id",
    "check_robot_id",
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
    # routing
    "KEY_MESSAGE_KINDS",
    "check_message_key",
    "decode_at",
]
