"""Hostile input at a live map server: malformed, truncated, oversized, NaN, wrong-key
messages are each counted as rejected (by reason, in map/status), and the server keeps
serving valid keyframes after 10 000 of them."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

import protocol
from mapserver.recorder import REJECTED_TOPIC, LogReader
from protocol.examples import example_ack, example_keyframe

from conftest import FakeRobot, query_map_status, wait_for_server

pytestmark = pytest.mark.timeout(120)

FLEET = "f1"


def keyframe(robot="r1", seq=0, dim=33):
    return example_keyframe(robot, seq, num_keypoints=16, descriptor_dim=dim, seed=seq)


def tampered(kf, **changes) -> bytes:
    """The wire body of kf with fields replaced (bypassing the encoder's validation)."""
    body = msgpack.unpackb(protocol.encode(kf), raw=False)
    body.update(changes)
    return msgpack.packb(body, use_bin_type=True)


def nan_keypoints(kf) -> bytes:
    points = np.array(kf.keypoints)
    points[3, 1] = np.nan
    return tampered(kf, keypoints=protocol.encode_array(points, "keypoints"))


def hostile_samples(rng: np.random.Generator) -> list[tuple[str, bytes, str]]:
    """(key, payload, expected reason) x 10 000, categories shuffled together."""
    kkey = lambda robot, seq: f"pinnet/{FLEET}/{robot}/keyframe/{seq}"  # noqa: E731
    valid = protocol.encode(keyframe())
    out: list[tuple[str, bytes, str]] = []
    for _ in range(1800):
        out.append((kkey("r1", 0), rng.bytes(int(rng.integers(1, 200))), "any"))
    for _ in range(200):
        out.append((f"pinnet/{FLEET}/r1/status", rng.bytes(int(rng.integers(1, 64))), "any"))
    for _ in range(2000):
        out.append((kkey("r1", 0), valid[: int(rng.integers(1, len(valid) - 1))], "malformed"))
    nan = nan_keypoints(keyframe())
    out += [(kkey("r1", 0), nan, "non_finite")] * 1500
    out += [(kkey("r2", 0), valid, "robot_mismatch")] * 1500          # r1's body on r2's key
    out += [(kkey("r1", 4), valid, "seq_mismatch")] * 1000
    out += [(kkey("map", 0), valid, "bad_key")] * 250                  # reserved robot id
    out += [(f"pinnet/{FLEET}/r1/keyframe/00", valid, "bad_key")] * 250  # non-canonical seq
    out += [(kkey("r1", 0), protocol.encode(example_ack("r1", 0)), "wrong_kind")] * 500
    out += [(kkey("r1", 0), tampered(keyframe(), v=99), "unsupported_version")] * 500
    out += [(kkey("r1", 0), protocol.encode(keyframe(dim=32)), "descriptor_dim")] * 249
    stranger = example_keyframe("r1", 0, num_keypoints=16, descriptor_dtype="compact")  # codes of no codec it holds
    out += [(kkey("r1", 0), protocol.encode(stranger), "unknown_codec")] * 250
    order = rng.permutation(len(out))
    # First (while the inbox is empty), one payload larger than the protocol allows (32 MiB).
    out = [(kkey("r1", 0), b"\x00" * (protocol.limits.MAX_MESSAGE_BYTES + 1), "oversized")] + [out[i] for i in order]
    assert len(out) == 10_000
    return out


def wait_status(session, predicate, timeout=60.0):
    deadline = time.monotonic() + timeout
    status = None
    while time.monotonic() < deadline:
        status = query_map_status(session, FLEET, timeout=2.0)
        if status is not None and predicate(status):
            return status
        time.sleep(0.1)
    return status


def test_ten_thousand_hostile_messages_are_all_counted_and_the_server_keeps_serving(mapserver_factory):
    server = mapserver_factory(FLEET)
    robot = FakeRobot(FLEET, "r1", connect=[server.endpoint])
    try:
        wait_for_server(robot.session, FLEET)
        samples = hostile_samples(np.random.default_rng(7))
        for key, data, _ in samples:
            robot.put(key, data)
        status = wait_status(robot.session, lambda s: sum(s["rejected_messages"].values()) >= 10_000)
        rejected = status["rejected_messages"]
        assert sum(rejected.values()) == 10_000, rejected
        # Every category shows up under its own reason; what arrived while the inbox was full
        # is counted as queue_overflow (the categories are shuffled, so each still shows up).
        for reason in ("malformed", "non_finite", "robot_mismatch", "seq_mismatch", "bad_key", "wrong_kind",
                       "unsupported_version", "descriptor_dim", "unknown_codec", "oversized"):
            assert rejected.get(reason, 0) > 0, (reason, rejected)
        if "queue_overflow" not in rejected:
            assert rejected["robot_mismatch"] == 1500 and rejected["non_finite"] == 1500
        # Nothing hostile got into the graph; a valid keyframe still does.
        assert status["robots"].get("r1", {}).get("keyframes", 0) == 0
        kf = keyframe("r1", 0)
        assert robot.send_until_acked(kf)
        assert server.wait_idle(20)
        assert server.status()["robots"]["r1"]["keyframes"] == 1
        assert server.graph.keyframe_poses()["r1"][0].tolist() == [0]
    finally:
        robot.close()
    # The refusals are in the log, with their key, reason and a bounded head of the payload.
    envelopes = [msgpack.unpackb(m.data, raw=False) for m in LogReader(server.config.record)
                 if m.topic == REJECTED_TOPIC]
    assert len(envelopes) == 10_000 - rejected.get("queue_overflow", 0)
    assert max(len(e["head"]) for e in envelopes) <= server.config.recorder.rejected_head_bytes
    assert any(e["reason"] == "oversized" and e["size"] > protocol.limits.MAX_MESSAGE_BYTES for e in envelopes)


@pytest.mark.parametrize("make, reason", [
    (lambda: (f"pinnet/{FLEET}/r2/keyframe/0", protocol.encode(keyframe("r1", 0))), "robot_mismatch"),
    (lambda: (f"pinnet/{FLEET}/r1/keyframe/0", nan_keypoints(keyframe())), "non_finite"),
    (lambda: (f"pinnet/{FLEET}/r1/keyframe/0", protocol.encode(keyframe())[:-7]), "malformed"),
    (lambda: (f"pinnet/{FLEET}/r1/keyframe/0", tampered(keyframe(), odom_pose=protocol.encode_array(
        2.0 * np.eye(4), "p"))), "invalid"),
], ids=["r1-body-on-r2-key", "nan-keypoint", "truncated", "non-rigid-pose"])
def test_each_bad_keyframe_is_rejected_for_its_reason_and_not_acknowledged(mapserver_factory, make, reason):
    server = mapserver_factory(FLEET)
    r1 = FakeRobot(FLEET, "r1", connect=[server.endpoint])
    try:
        wait_for_server(r1.session, FLEET)
        key, data = make()
        r1.put(key, data)
        status = wait_status(r1.session, lambda s: s["rejected_messages"].get(reason, 0) >= 1, timeout=10)
        assert status["rejected_messages"] == {reason: 1}
        assert not r1.acks
        assert all(r["keyframes"] == 0 and r["acked"] == 0 for r in status["robots"].values())
    finally:
        r1.close()


@pytest.mark.parametrize("smallest", [-1e-9, 0.0, 1e-30])
def test_a_degenerate_odometry_covariance_does_not_stall_the_robot_or_the_graph(mapserver_factory, smallest):
    # Slightly indefinite (-1e-7 of the largest: inside the protocol's PSD tolerance), singular,
    # or valid but near-singular: each would make the graph's linear systems indeterminate.
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    cov = q @ np.diag([1e-2] * 5 + [smallest]) @ q.T
    cov = 0.5 * (cov + cov.T)
    kfs = [keyframe("r1", s) for s in range(3)]
    kfs[1] = protocol.Keyframe(**{**{f: getattr(kfs[1], f) for f in kfs[1].__dataclass_fields__}, "odom_cov": cov})
    server = mapserver_factory(FLEET)
    robot = FakeRobot(FLEET, "r1", connect=[server.endpoint])
    try:
        wait_for_server(robot.session, FLEET)
        for kf in kfs:
            assert robot.send_until_acked(kf)
        assert server.wait_idle(20)
        status = server.status()
        assert status["robots"]["r1"]["keyframes"] == 3
        assert status["errors"].get("odom_cov_conditioned") == 1
        assert "optimize" not in status["errors"]
        seqs, poses = server.graph.keyframe_poses()["r1"]
        assert seqs.tolist() == [0, 1, 2] and np.all(np.isfinite(poses))
    finally:
        robot.close()
