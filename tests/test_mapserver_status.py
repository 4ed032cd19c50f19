"""What the map server reports over Zenoh during a two-robot run with real FPFH keyframes:
the map/status JSON (contract keys, counters), liveliness, MapUpdate (r2 merged into r1's
map frame at its first inter-robot loop) and AcceptedLoop, and the report written at exit."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from conftest import FakeRobot, drive_fleet, wait_for_server

pytestmark = pytest.mark.timeout(180)


def inv(T):
    return np.linalg.inv(T)


def rotation_deg(R):
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def test_status_json_has_the_contract_keys_and_counts_the_run(fleet_run):
    status = fleet_run.status
    assert set(status) >= {"robots", "rejected_messages", "queue", "loops"}
    assert set(status["robots"]) == {"r1", "r2"}
    for name, r in status["robots"].items():
        assert set(r) >= {"keyframes", "acked", "candidates", "verified", "rejected", "merged", "last_seen"}
        assert r["keyframes"] == r["acked"] == 6
        assert r["candidates"] >= r["verified"] + r["rejected"]
        assert r["verified"] >= 1 and r["merged"] is True
        assert r["connected"] is True
        assert abs(r["last_seen"] - time.time()) < 300
    assert status["rejected_messages"] == {}
    assert status["queue"] == 0
    # Every candidate in this run joins two keyframes at most a few metres apart: all verify.
    assert status["loops"] == len(fleet_run.loop_pairs) >= 5
    assert status["loops"] == status["robots"]["r2"]["verified"]


def test_liveliness_shows_a_robot_leaving(fleet_run):
    after = fleet_run.status_after_leave["robots"]
    assert after["r2"]["connected"] is False
    assert after["r1"]["connected"] is True
    assert after["r2"]["last_seen"] >= fleet_run.status["robots"]["r2"]["last_seen"]


def test_the_second_robot_is_merged_into_the_first_robots_frame(fleet_run):
    data = fleet_run.data
    assert fleet_run.updates, "no MapUpdate was published"
    last = fleet_run.updates[-1]
    assert set(last.robots) == {"r1", "r2"} and dict(last.merged) == {"r1": True, "r2": True}
    # r2's odometry frame is 30 deg / ~6 m off r1's: map_from_odom must undo exactly that.
    truth = inv(data["odom_offset"]["r1"]) @ data["odom_offset"]["r2"]
    est = last.map_from_odom["r2"]
    assert np.linalg.norm(est[:3, 3] - truth[:3, 3]) < 0.05
    assert rotation_deg(est[:3, :3].T @ truth[:3, :3]) < 0.5
    # r1's odometry frame is the map frame (its latest keyframe is only corrected by the loops).
    np.testing.assert_allclose(last.map_from_odom["r1"], np.eye(4), atol=0.02)
    np.testing.assert_allclose(last.keyframe_poses["r1"].poses[0], data["keyframes"]["r1"][0].odom_pose, atol=1e-6)
    # Keyframe poses: map-from-keyframe in r1's odometry frame, close to the truth.
    for robot in ("r1", "r2"):
        poses = last.keyframe_poses[robot]
        assert poses.seqs.tolist() == list(range(6))
        truth = inv(data["odom_offset"]["r1"]) @ data["gt"][robot]
        assert np.abs(poses.poses[:, :3, 3] - truth[:, :3, 3]).max() < 0.05


def test_accepted_loops_are_published_with_a_from_b_transforms(fleet_run):
    data = fleet_run.data
    loops = fleet_run.loops
    assert [(lp.robot_a, lp.seq_a, lp.robot_b, lp.seq_b) for lp in loops] == fleet_run.loop_pairs
    assert any(lp.robot_a != lp.robot_b for lp in loops)
    for lp in loops:
        truth = inv(data["gt"][lp.robot_a][lp.seq_a]) @ data["gt"][lp.robot_b][lp.seq_b]
        assert np.linalg.norm(lp.T[:3, 3] - truth[:3, 3]) < 0.1
        assert rotation_deg(lp.T[:3, :3].T @ truth[:3, :3]) < 1.0
        assert 0.46 <= lp.inlier_ratio <= 1.0
        assert np.all(np.linalg.eigvalsh(lp.information) > 0)


def test_dense_scans_are_fetched_only_for_candidates_and_once_each(fleet_run):
    for robot, seqs in fleet_run.scan_queries.items():
        assert len(seqs) == len(set(seqs)) > 0
        involved = {s for a, sa, b, sb in fleet_run.loop_pairs for r, s in ((a, sa), (b, sb)) if r == robot}
        assert set(seqs) >= involved


def test_exports_and_report_are_written_at_shutdown(fleet_run):
    out = fleet_run.out
    for robot in ("r1", "r2"):
        lines = (out / "poses" / f"{robot}_keyframes.txt").read_text().splitlines()
        assert len(lines) == 6
        first = np.array(lines[-1].split(), dtype=float).reshape(3, 4)
        np.testing.assert_allclose(first, fleet_run.poses[robot][-1][:3], atol=1e-9)
    loops = [json.loads(line) for line in (out / "loops.jsonl").read_text().splitlines()]
    assert [(lp["robot_a"], lp["seq_a"], lp["robot_b"], lp["seq_b"]) for lp in loops] == fleet_run.loop_pairs
    assert (out / "map.ply").stat().st_size > 1000
    assert (out / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = json.loads((out / "report.json").read_text())
    assert report["status"]["robots"]["r2"]["merged"] is True
    assert report["status"]["loops"] == len(fleet_run.loop_pairs)


def test_a_scan_the_robot_cannot_serve_yet_is_counted_and_retried(fleet_keyframes, mapserver_factory):
    data = fleet_keyframes
    server = mapserver_factory(scan_timeout_s=0.5, scan_retry_s=0.2)
    r1 = FakeRobot("f1", "r1", connect=[server.endpoint], scans=data["scans"]["r1"])
    r2 = FakeRobot("f1", "r2", connect=[server.endpoint])          # its scans are not ready yet
    try:
        wait_for_server(r2.session, "f1")
        drive_fleet({"r1": r1, "r2": r2}, [data["keyframes"]["r1"][0], data["keyframes"]["r2"][0]])
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and server.status()["robots"]["r2"]["scan_failures"] < 1:
            time.sleep(0.05)
        status = server.status()["robots"]["r2"]
        assert status["scan_failures"] >= 1 and status["verified"] == 0 and status["merged"] is False
        assert server.status()["pending_candidates"] == 1
        r2.scans.update(data["scans"]["r2"])                        # the robot catches up
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not server.status()["robots"]["r2"]["merged"]:
            time.sleep(0.05)
        status = server.status()
        assert status["robots"]["r2"]["verified"] == 1 and status["robots"]["r2"]["merged"] is True
        assert status["pending_candidates"] == 0 and status["loops"] == 1
    finally:
        r1.close()
        r2.close()
