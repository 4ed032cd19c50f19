"""Key expressions: exact layout, parse round trip, refusal of bad ids and foreign keys,
and the check that a message's body agrees with the key it arrived on."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import protocol
from protocol import KeyKind, ParsedKey, ProtocolError, examples, limits

ids = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)
robot_ids = ids.filter(lambda s: s not in protocol.RESERVED_ROBOT_IDS)
seqs = st.integers(min_value=0, max_value=limits.MAX_INT)


def test_builders_follow_the_documented_layout() -> None:
    assert protocol.keyframe_key("f1", "robot1", 42) == "pinnet/f1/robot1/keyframe/42"
    assert protocol.scan_key("f1", "robot1", 0) == "pinnet/f1/robot1/scan/0"
    assert protocol.alive_key("f1", "robot1") == "pinnet/f1/robot1/alive"
    assert protocol.ack_key("f1", "robot1") == "pinnet/f1/robot1/ack"
    assert protocol.status_key("f1", "robot1") == "pinnet/f1/robot1/status"
    assert protocol.map_update_key("f1") == "pinnet/f1/map/update"
    assert protocol.map_loops_key("f1") == "pinnet/f1/map/loops"
    assert protocol.map_status_key("f1") == "pinnet/f1/map/status"
    assert protocol.map_localize_key("f1") == "pinnet/f1/map/localize"


def test_wildcards_follow_the_documented_layout() -> None:
    assert protocol.keyframe_wildcard("f1") == "pinnet/f1/*/keyframe/*"
    assert protocol.keyframe_wildcard("f1", "robot1") == "pinnet/f1/robot1/keyframe/*"
    assert protocol.scan_wildcard("f1", "robot1") == "pinnet/f1/robot1/scan/*"
    assert protocol.scan_wildcard("f1") == "pinnet/f1/*/scan/*"
    assert protocol.alive_wildcard("f1") == "pinnet/f1/*/alive"
    assert protocol.ack_wildcard("f1") == "pinnet/f1/*/ack"
    assert protocol.status_wildcard("f1") == "pinnet/f1/*/status"
    assert protocol.robot_wildcard("f1", "robot1") == "pinnet/f1/robot1/**"
    assert protocol.map_wildcard("f1") == "pinnet/f1/map/**"
    assert protocol.fleet_wildcard("f1") == "pinnet/f1/**"


@settings(max_examples=100, deadline=None)
@given(fleet=ids, robot=robot_ids, seq=seqs)
def test_every_built_key_parses_back(fleet: str, robot: str, seq: int) -> None:
    assert protocol.parse_key(protocol.keyframe_key(fleet, robot, seq)) == (
        fleet,
        robot,
        KeyKind.KEYFRAME,
        seq,
    )
    assert protocol.parse_key(protocol.scan_key(fleet, robot, seq)) == (fleet, robot, KeyKind.SCAN, seq)
    assert protocol.parse_key(protocol.alive_key(fleet, robot)) == (fleet, robot, KeyKind.ALIVE, None)
    assert protocol.parse_key(protocol.ack_key(fleet, robot)) == (fleet, robot, KeyKind.ACK, None)
    assert protocol.parse_key(protocol.status_key(fleet, robot)) == (fleet, robot, KeyKind.STATUS, None)
    assert protocol.parse_key(protocol.map_update_key(fleet)) == (fleet, None, KeyKind.MAP_UPDATE, None)
    assert protocol.parse_key(protocol.map_loops_key(fleet)) == (fleet, None, KeyKind.MAP_LOOPS, None)
    assert protocol.parse_key(protocol.map_status_key(fleet)) == (fleet, None, KeyKind.MAP_STATUS, None)
    assert protocol.parse_key(protocol.map_localize_key(fleet)) == (fleet, None, KeyKind.MAP_LOCALIZE, None)


def test_parsed_key_has_names_and_kind_compares_as_text() -> None:
    parsed = protocol.parse_key("pinnet/f1/robot1/keyframe/7")
    assert isinstance(parsed, ParsedKey)
    assert parsed.fleet == "f1" and parsed.robot == "robot1" and parsed.seq == 7
    assert parsed.kind == "keyframe" and str(parsed.kind) == "keyframe"


def test_parse_key_accepts_a_key_expression_object() -> None:
    class KeyExpr:  # stands in for zenoh.KeyExpr, which str() turns into the key
        def __str__(self) -> str:
            return "pinnet/f1/robot1/ack"

    assert protocol.parse_key(KeyExpr()).kind is KeyKind.ACK


BAD_IDS = [
    "",
    "a/b",
    "*",
    "**",
    "$*",
    "a?b",
    "a#b",
    "robot 1",
    "röbot",
    "r" * 65,
    "abc\n",
    "a.b",
    "..",
    None,
    7,
]


@pytest.mark.parametrize("bad", BAD_IDS, ids=[repr(b)[:20] for b in BAD_IDS])
def test_builders_refuse_bad_robot_and_fleet_ids(bad: object) -> None:
    with pytest.raises(ProtocolError, match=r"^robot: "):
        protocol.keyframe_key("f1", bad, 1)  # type: ignore[arg-type]
    with pytest.raises(ProtocolError, match=r"^fleet: "):
        protocol.alive_key(bad, "robot1")  # type: ignore[arg-type]
    with pytest.raises(ProtocolError, match=r"^fleet: "):
        protocol.map_update_key(bad)  # type: ignore[arg-type]
    assert not protocol.is_valid_id(bad)


def test_map_is_a_reserved_robot_id_but_a_valid_fleet_id() -> None:
    with pytest.raises(ProtocolError, match=r"^robot: 'map' is reserved"):
        protocol.status_key("f1", "map")
    with pytest.raises(ProtocolError, match=r"reserved"):
        protocol.robot_wildcard("f1", "map")
    assert protocol.map_update_key("map") == "pinnet/map/map/update"


@pytest.mark.parametrize("seq", [-1, 1.0, "3", True, limits.MAX_INT + 1])
def test_builders_refuse_bad_seqs(seq: object) -> None:
    with pytest.raises(ProtocolError, match=r"^seq: "):
        protocol.keyframe_key("f1", "robot1", seq)  # type: ignore[arg-type]


BAD_KEYS = [
    "",
    "pinnet",
    "pinnet/f1",
    "pinnet/f1/robot1",
    "other/f1/robot1/keyframe/1",
    "Pinnet/f1/robot1/keyframe/1",
    "/pinnet/f1/robot1/keyframe/1",
    "pinnet/f1/robot1/keyframe/1/",
    "pinnet/f1/robot1/keyframe/",
    "pinnet/f1/robot1/keyframe",
    "pinnet/f1/robot1/keyframe/01",
    "pinnet/f1/robot1/keyframe/-1",
    "pinnet/f1/robot1/keyframe/+1",
    "pinnet/f1/robot1/keyframe/1.0",
    "pinnet/f1/robot1/keyframe/1e3",
    "pinnet/f1/robot1/keyframe/ 1",
    f"pinnet/f1/robot1/keyframe/{2**63}",
    "pinnet/f1/robot1/keyframe/99999999999999999999",
    "pinnet/f1/robot1/keyframe/1/extra",
    "pinnet/f1/*/keyframe/*",
    "pinnet/f1/robot1/keyframe/*",
    "pinnet/**",
    "pinnet/f1/robot1/alive/1",
    "pinnet/f1/robot1/unknown",
    "pinnet/f1/robot 1/alive",
    "pinnet/f/1/robot1/alive",
    "pinnet//robot1/alive",
    "pinnet/f1/map/update/x",
    "pinnet/f1/map/keyframe/1",
    "pinnet/f1/map/foo",
    "pinnet/f1/map",
    "pinnet/f1/robot1/status?x=1",
    "pinnet/" + "f" * 300 + "/robot1/alive",
]


@pytest.mark.parametrize("key", BAD_KEYS)
def test_parse_key_refuses_foreign_and_malformed_keys(key: str) -> None:
    with pytest.raises(ProtocolError, match=r"^key"):
        protocol.parse_key(key)


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=80))
def test_parse_key_never_raises_anything_but_protocol_error(key: str) -> None:
    try:
        parsed = protocol.parse_key(key)
    except ProtocolError:
        return
    # Whatever parses must be exactly what a builder would produce.
    assert key.startswith("pinnet/") and protocol.is_valid_id(parsed.fleet)


# ---- body vs key -------------------------------------------------------------------------


def test_a_message_on_its_own_key_is_accepted() -> None:
    kf = examples.example_keyframe(robot="robot1", seq=7)
    parsed = protocol.check_message_key(protocol.keyframe_key("f1", "robot1", 7), kf)
    assert parsed == ("f1", "robot1", KeyKind.KEYFRAME, 7)
    protocol.check_message_key(protocol.scan_key("f1", "robot1", 3), examples.example_scan_request(seq=3))
    protocol.check_message_key(protocol.scan_key("f1", "robot1", 3), examples.example_scan_reply(seq=3))
    protocol.check_message_key(protocol.ack_key("f1", "robot1"), examples.example_ack(seq=99))
    protocol.check_message_key(protocol.status_key("f1", "robot1"), examples.example_robot_status())
    protocol.check_message_key(protocol.map_update_key("f1"), examples.example_map_update())
    protocol.check_message_key(protocol.map_loops_key("f1"), examples.example_accepted_loop())


def test_a_body_naming_another_robot_than_its_key_is_refused() -> None:
    kf = examples.example_keyframe(robot="robot2", seq=7)
    with pytest.raises(ProtocolError, match=r"^Keyframe\.robot: 'robot2' does not match robot 'robot1'"):
        protocol.check_message_key("pinnet/f1/robot1/keyframe/7", kf)
    with pytest.raises(ProtocolError, match=r"^RobotStatus\.robot: 'robot2'"):
        protocol.check_message_key("pinnet/f1/robot1/status", examples.example_robot_status("robot2"))


def test_a_body_naming_another_seq_than_its_key_is_refused() -> None:
    with pytest.raises(ProtocolError, match=r"^Keyframe\.seq: 8 does not match seq 7"):
        protocol.check_message_key("pinnet/f1/robot1/keyframe/7", examples.example_keyframe(seq=8))


def test_a_message_kind_that_does_not_belong_on_the_key_is_refused() -> None:
    with pytest.raises(ProtocolError, match=r"carries Keyframe, not Ack"):
        protocol.check_message_key("pinnet/f1/robot1/keyframe/0", examples.example_ack())
    with pytest.raises(ProtocolError, match=r"carries MapUpdate, not AcceptedLoop"):
        protocol.check_message_key("pinnet/f1/map/update", examples.example_accepted_loop())
    with pytest.raises(ProtocolError, match=r"alive keys carry no message"):
        protocol.check_message_key("pinnet/f1/robot1/alive", examples.example_ack())


def test_decode_at_decodes_and_checks_against_the_key() -> None:
    kf = examples.example_keyframe(robot="robot1", seq=3)
    data = protocol.encode(kf)
    assert protocol.decode_at("pinnet/f1/robot1/keyframe/3", data).seq == 3
    with pytest.raises(ProtocolError, match=r"does not match robot"):
        protocol.decode_at("pinnet/f1/robot9/keyframe/3", data)
    with pytest.raises(ProtocolError, match=r"^message: expected Ack, got Keyframe"):
        protocol.decode_at("pinnet/f1/robot1/ack", data)
    with pytest.raises(ProtocolError, match=r"^key"):
        protocol.decode_at("pinnet/f1/robot1/keyframe/x", data)
    spoofed = protocol.encode(dataclasses.replace(kf, robot="robot2"))
    with pytest.raises(ProtocolError, match=r"does not match robot"):
        protocol.decode_at("pinnet/f1/robot1/keyframe/3", spoofed)
