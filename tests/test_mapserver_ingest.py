"""Keyframes reach the map server over real Zenoh: logged to MCAP, then acknowledged;
duplicates are re-acknowledged but not added twice; out-of-order ones wait for the gap."""

from __future__ import annotations

import time

import numpy as np
import pytest

import protocol
from mapserver.recorder import LogReader
from protocol.examples import example_keyframe

from conftest import FakeRobot, wait_for_server

pytestmark = pytest.mark.timeout(60)


def synthetic(robot: str, seq: int):
    """A valid FPFH-sized keyframe (geometry irrelevant here)."""
    return example_keyframe(robot, seq, num_keypoints=24, descriptor_dim=33, seed=seq)


def logged_keyframes(path):
    return [(m.metadata["robot"], protocol.decode(m.data).seq, m.data) for m in LogReader(path)
            if m.topic.endswith("/keyframe")]


def wait_until(predicate, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def test_valid_keyframes_are_in_the_log_when_acknowledged(mapserver_factory):
    server = mapserver_factory()
    robot = FakeRobot("f1", "r1", connect=[server.endpoint])
    try:
        wait_for_server(robot.session, "f1")
        sent = [synthetic("r1", s) for s in range(3)]
        for kf in sent:
            assert robot.send_until_acked(kf)
        # Every acknowledged keyframe is already readable from the (still open) log, byte for byte.
        logged = logged_keyframes(server.config.record)
        assert [(r, s) for r, s, _ in logged] == [("r1", 0), ("r1", 1), ("r1", 2)]
        assert [d for _, _, d in logged] == [protocol.encode(kf) for kf in sent]
        assert server.wait_idle(10)
        st = server.status()["robots"]["r1"]
        assert (st["keyframes"], st["acked"]) == (3, 3)
        seqs, poses = server.graph.keyframe_poses()["r1"]
        assert seqs.tolist() == [0, 1, 2]
        # The first robot defines the map frame: its keyframe poses are its odometry poses.
        np.testing.assert_allclose(poses, np.stack([kf.odom_pose for kf in sent]), atol=1e-6)
    finally:
        robot.close()


def test_duplicate_keyframes_are_reacknowledged_not_added_twice(mapserver_factory):
    server = mapserver_factory()
    robot = FakeRobot("f1", "r1", connect=[server.endpoint])
    try:
        wait_for_server(robot.session, "f1")
        kf0, kf1 = synthetic("r1", 0), synthetic("r1", 1)
        assert robot.send_until_acked(kf0)
        robot.send(kf0)             # a resend after a lost ack
        robot.send(kf0)
        assert robot.send_until_acked(kf1)
        assert wait_until(lambda: robot.acks.count(0) >= 3)
        assert server.wait_idle(10)
        st = server.status()["robots"]["r1"]
        assert st["keyframes"] == 2 and st["acked"] == 2 and st["duplicates"] >= 2
        assert [s for _, s, _ in logged_keyframes(server.config.record)] == [0, 1]
        assert server.graph.keyframe_poses()["r1"][0].tolist() == [0, 1]
    finally:
        robot.close()


def test_out_of_order_keyframes_are_held_until_the_gap_fills(mapserver_factory):
    server = mapserver_factory()
    robot = FakeRobot("f1", "r1", connect=[server.endpoint])
    try:
        wait_for_server(robot.session, "f1")
        kfs = [synthetic("r1", s) for s in range(3)]
        assert robot.send_until_acked(kfs[2])   # logged and acked, but not processed yet
        assert robot.send_until_acked(kfs[1])
        assert server.wait_idle(10)
        st = server.status()["robots"]["r1"]
        assert (st["keyframes"], st["acked"], st["held"]) == (0, 2, 2)
        assert robot.send_until_acked(kfs[0])
        assert server.wait_idle(10)
        st = server.status()["robots"]["r1"]
        assert (st["keyframes"], st["acked"], st["held"]) == (3, 3, 0)
        np.testing.assert_allclose(server.graph.keyframe_poses()["r1"][1],
                                   np.stack([kf.odom_pose for kf in kfs]), atol=1e-6)
    finally:
        robot.close()


def test_a_second_robot_stays_unmerged_without_a_loop(mapserver_factory):
    server = mapserver_factory()
    r1 = FakeRobot("f1", "r1", connect=[server.endpoint])
    r2 = FakeRobot("f1", "r2", connect=[server.endpoint])
    try:
        wait_for_server(r2.session, "f1")
        assert r1.send_until_acked(synthetic("r1", 0))
        kf = example_keyframe("r2", 0, num_keypoints=24, descriptor_dim=33, seed=99)
        assert r2.send_until_acked(kf)
        assert server.wait_idle(10)
        robots = server.status()["robots"]
        assert robots["r1"]["merged"] is True and robots["r2"]["merged"] is False
        # Unmerged: reported in its own odometry frame, map_from_odom = identity.
        np.testing.assert_allclose(server.graph.keyframe_poses()["r2"][1][0], kf.odom_pose, atol=1e-6)
        np.testing.assert_allclose(server.graph.map_from_odom()["r2"], np.eye(4))
    finally:
        r1.close()
        r2.close()
