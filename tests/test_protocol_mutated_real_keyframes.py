"""Mutations of a real keyframe (a simulated 16-beam scan described by FPFH, as an agent
sends it: 1000 keypoints, 33-d float16, ~95 KB) decode to a valid message or raise
ProtocolError; sent to a live server, each is either admitted or counted as rejected, and the
server keeps serving."""

from __future__ import annotations

import functools
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import protocol
from conftest import FakeRobot, decode_or_protocol_error, wait_for_server

FUZZ = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@functools.lru_cache(maxsize=1)
def real_keyframe() -> bytes:
    from agents.describer import DescriberConfig, KeyframeBuilder
    from pinnet.simulator import SimulationConfig, World, plan_fleet, sensor_profile
    from pinnet.simulator.lidar import LidarSimulator

    world = World(7, "town")
    drive = next(iter(plan_fleet(world, SimulationConfig(world_seed=7, robots=1, frames=2, sensor="vlp16")).values()))
    scan = LidarSimulator(world, sensor_profile("vlp16")).scan(drive[0], 0.0, 0, np.random.default_rng(0))
    kf, _ = KeyframeBuilder(DescriberConfig("fpfh")).build("r1", 0, 0, 0.0, scan, np.eye(4), np.eye(6) * 1e-3)
    return protocol.encode(kf)


def _mutate(blob: bytes, rng: np.random.Generator) -> bytes:
    data = bytearray(blob)
    kind = rng.integers(4)
    if kind == 0:                                     # bit flips anywhere
        for bit in rng.integers(0, len(data) * 8, rng.integers(1, 9)):
            data[bit // 8] ^= 1 << (bit % 8)
    elif kind == 1:                                   # bit flips in the msgpack structure (first 400 bytes)
        for bit in rng.integers(0, 400 * 8, rng.integers(1, 4)):
            data[bit // 8] ^= 1 << (bit % 8)
    elif kind == 2:                                   # a run of junk bytes
        at = int(rng.integers(len(data)))
        junk = rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
        data[at:at + len(junk)] = junk
    else:                                             # truncated
        del data[int(rng.integers(len(data))):]
    return bytes(data)


@FUZZ
@given(st.integers(min_value=0, max_value=2**32 - 1))
def test_mutated_real_keyframes_decode_or_raise_protocol_error(seed: int) -> None:
    decode_or_protocol_error(_mutate(real_keyframe(), np.random.default_rng(seed)))


@pytest.mark.timeout(120)
def test_a_live_server_admits_or_counts_every_mutated_real_keyframe(mapserver_factory) -> None:
    server = mapserver_factory("f1")
    robot = FakeRobot("f1", "r1", connect=[server.endpoint])
    try:
        wait_for_server(robot.session, "f1")
        blob, rng = real_keyframe(), np.random.default_rng(11)
        mutated = [_mutate(blob, rng) for _ in range(200)]
        valid = sum(decode_or_protocol_error(m) is not None for m in mutated)
        for m in mutated:
            robot.put(protocol.keyframe_key("f1", "r1", 0), m)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            s = server.status()
            r1 = s["robots"].get("r1", {})
            seen = sum(s["rejected_messages"].values()) + r1.get("keyframes", 0) + r1.get("duplicates", 0)
            if seen >= 200:
                break
            time.sleep(0.2)
        assert sum(s["rejected_messages"].values()) == 200 - valid, s["rejected_messages"]
        assert robot.wait_acked([0], 10) == (valid > 0)
        # ... and the server still serves: the intact keyframe is (re-)acknowledged
        robot.acks.clear()
        assert robot.send_until_acked(protocol.decode(blob))
    finally:
        robot.close()
