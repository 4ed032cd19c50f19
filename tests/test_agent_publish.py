"""A running agent publishes valid keyframes seq 0..n-1, answers scan queries from its
outbox, holds a liveliness token, reports status and applies map updates."""

from __future__ import annotations

import numpy as np
import pytest

import protocol
from conftest import FakeMapServer, RunningAgent, agent_free_endpoint, agent_wait_for
from pinnet.datasets import open_sequence


@pytest.fixture(scope="module")
def published(small_fleet, tmp_path_factory):
    """One agent run against a fake server, inspected by every test below (runs once)."""
    from agents.agent import AgentConfig
    from agents.describer import DescriberConfig
    from agents.keyframes import KeyframeConfig
    from agents.outbox import OutboxConfig
    from agents.zenoh_session import ZenohConfig

    root, _, _ = small_fleet
    tmp = tmp_path_factory.mktemp("publish")
    endpoint = agent_free_endpoint()
    server = FakeMapServer(endpoint)
    config = AgentConfig(fleet="f1", robot="robot0", source=f"kitti:{root / 'robot0'}",
                         zenoh=ZenohConfig(connect=(endpoint,)), odometry_file=root / "robot0" / "poses.txt",
                         describer=DescriberConfig("fpfh"), rate=None, outbox=tmp / "outbox", progress=False,
                         keyframes=KeyframeConfig(min_distance=0.0), outbox_limits=OutboxConfig(fsync=False),
                         trajectory_out=tmp / "traj", status_period=0.2)
    running = RunningAgent(config)
    try:
        agent_wait_for(lambda: running.agent.service.state == "idle", 60, "every keyframe acknowledged")
        yield server, running, root / "robot0", tmp
    finally:  # an open Zenoh session would keep the test process from exiting
        running.stop()
        server.close()


@pytest.mark.timeout(120)
def test_keyframes_arrive_once_each_with_seqs_0_to_n_minus_1(published):
    server, running, seq_dir, _ = published
    seqs = server.seqs("robot0")
    assert sorted(seqs) == list(range(8))          # every frame is a keyframe in this config
    assert running.agent.outbox.pending() == []    # all acknowledged, so all deleted
    assert running.result is None or running.result.all_acked


def test_keyframe_contents_are_consistent_with_the_source(published):
    server, _, seq_dir, _ = published
    sequence = open_sequence(seq_dir)
    by_seq = {kf.seq: kf for kf in server.keyframes()}
    for seq, kf in by_seq.items():
        assert kf.robot == "robot0" and kf.frame_index == seq
        assert kf.stamp == pytest.approx(float(sequence.times[kf.frame_index]))
        np.testing.assert_allclose(kf.odom_pose, sequence.poses[kf.frame_index], atol=1e-12)
        assert kf.descriptors.dtype == np.float16 and kf.descriptors.shape == (kf.num_keypoints, 33)
        assert 100 < kf.num_keypoints <= 1000
        assert kf.keypoints.shape == (kf.num_keypoints, 3) and kf.scores.shape == (kf.num_keypoints,)
        norms = np.linalg.norm(kf.float_descriptors(), axis=1)
        np.testing.assert_allclose(norms, 1.0, atol=5e-3)   # L2-normalised, float16 rounding
        # keypoints are points of the scan's voxel grid: each lies near a scan point
        scan = sequence[kf.frame_index][:, :3]
        from scipy.spatial import cKDTree

        d, _ = cKDTree(scan).query(kf.keypoints)
        assert np.median(d) < 0.5
        assert np.all(np.linalg.eigvalsh(kf.odom_cov) > 0)


def test_relative_motion_covariance_grows_with_distance(published):
    server, _, _, _ = published
    by_seq = {kf.seq: kf for kf in server.keyframes()}
    steps = [(np.linalg.norm((np.linalg.inv(by_seq[s - 1].odom_pose) @ by_seq[s].odom_pose)[:3, 3]),
              by_seq[s].odom_cov[3, 3]) for s in range(1, 8)]
    steps.sort()
    assert steps[-1][1] > steps[0][1]     # the longest step has the largest translation variance


def test_scan_query_is_answered_with_the_voxelised_scan(published):
    server, _, seq_dir, _ = published
    reply = server.get_scan("robot0", 3)
    assert isinstance(reply, protocol.ScanReply), reply
    assert (reply.robot, reply.seq, reply.voxel_size) == ("robot0", 3, 0.4)
    assert reply.points.dtype == np.float32 and 1000 < reply.num_points
    raw = open_sequence(seq_dir)[3][:, :3]
    assert reply.num_points < len(raw) / 2            # compact: voxelised
    from scipy.spatial import cKDTree

    d, _ = cKDTree(raw).query(reply.points)
    assert np.percentile(d, 95) < 0.4                 # voxel centroids lie on the scan


def test_scan_query_errors_are_replies_not_crashes(published):
    server, running, _, _ = published
    assert "no keyframe 99" in server.get_scan("robot0", 99)
    mismatched = protocol.encode(protocol.ScanRequest(robot="robot0", seq=5))
    assert "bad scan request" in server.get_scan("robot0", 4, payload=mismatched)
    assert "bad scan request" in server.get_scan("robot0", 2, payload=b"\x93garbage")
    # ... and the agent still serves
    assert isinstance(server.get_scan("robot0", 0), protocol.ScanReply)
    assert running.agent.service.rejected["scan_request"] >= 2


def test_liveliness_and_status_report_the_agent(published):
    server, running, _, _ = published
    assert "robot0" in server.alive
    agent_wait_for(lambda: any(s.state == "idle" for s in server.status), 5, "an idle status")
    last = server.status[-1]
    assert last.robot == "robot0" and last.outbox_len == 0 and last.keyframes_sent == 8
    assert {"running", "idle"} <= {s.state for s in server.status}


def test_map_update_moves_the_reported_pose_into_the_map_frame(published):
    server, running, _, _ = published
    agent = running.agent
    odom_now = agent.odom_pose.copy()
    np.testing.assert_allclose(agent.map_pose(), odom_now)          # unmerged: own odometry frame
    map_from_odom = np.eye(4)
    map_from_odom[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    map_from_odom[:3, 3] = [10.0, -5.0, 0.5]
    update = protocol.MapUpdate(stamp=1.0, map_from_odom={"robot0": map_from_odom, "robot9": np.eye(4)},
                                keyframe_poses={}, merged={"robot0": True, "robot9": False})
    server.put(protocol.map_update_key("f1"), protocol.encode(update))
    agent_wait_for(lambda: agent.map_frame.merged, 5, "the map update to be applied")
    np.testing.assert_allclose(agent.map_pose(), map_from_odom @ odom_now, atol=1e-9)
    # optimised keyframe poses win over map_from_odom: the newest one, carried by odometry
    last = agent.outbox.last_record()
    corrected = map_from_odom.copy()
    corrected[:3, 3] += [0.3, 0.0, 0.0]
    kp = protocol.KeyframePoses(np.array([last.seq], np.int64), (corrected @ last.odom_pose)[None])
    update = protocol.MapUpdate(stamp=2.0, map_from_odom={"robot0": map_from_odom}, keyframe_poses={"robot0": kp},
                                merged={"robot0": True})
    server.put(protocol.map_update_key("f1"), protocol.encode(update))
    agent_wait_for(lambda: agent.map_frame.updates >= 2, 5, "the second map update")
    np.testing.assert_allclose(agent.map_pose(), corrected @ odom_now, atol=1e-9)
    # a garbage map update is counted and ignored
    server.put(protocol.map_update_key("f1"), b"\x00not msgpack")
    agent_wait_for(lambda: agent.service.rejected["map_update"] >= 1, 5, "the bad update to be rejected")
    np.testing.assert_allclose(agent.map_pose(), corrected @ odom_now, atol=1e-9)


def test_trajectory_out_lists_every_frame_and_keyframe(published):
    _, running, seq_dir, tmp = published
    folder = tmp / "traj" / "robot0"
    from pinnet.datasets import read_kitti_poses

    agent_wait_for(lambda: (folder / "keyframes.txt").is_file(), 5, "trajectory files")
    odometry = read_kitti_poses(folder / "odometry.txt")
    np.testing.assert_allclose(odometry, open_sequence(seq_dir).poses, atol=1e-12)
    lines = (folder / "keyframes.txt").read_text().split("\n")
    assert [tuple(map(int, ln.split())) for ln in lines if ln] == [(s, s) for s in range(8)]
    frames = [int(ln.split()[0]) for ln in (folder / "frames.txt").read_text().splitlines()]
    assert frames == list(range(8))


@pytest.mark.timeout(120)
def test_an_unusable_scan_is_skipped_and_the_run_goes_on(small_fleet, tmp_path, agent_config, agent_harness):
    root, _, _ = small_fleet
    folder = tmp_path / "scans"
    folder.mkdir()
    for i, path in enumerate(sorted((root / "robot0" / "velodyne").glob("*.bin"))):
        data = np.fromfile(path, np.float32).reshape(-1, 4)
        (data[:10] if i == 3 else data).tofile(folder / path.name)   # frame 3: a nearly empty return
    endpoint = agent_free_endpoint()
    server = agent_harness.start_server(endpoint)
    running = agent_harness.start_agent(agent_config(endpoint, source=f"pcd:{folder}"))
    agent_wait_for(lambda: running.agent.service.state == "idle", 60, "every keyframe acknowledged")
    kfs = sorted(server.keyframes(), key=lambda kf: kf.seq)
    assert [kf.seq for kf in kfs] == list(range(7))                       # no hole in the seqs
    assert [kf.frame_index for kf in kfs] == [0, 1, 2, 4, 5, 6, 7]
    assert running.agent.summary()["skipped_frames"] == 1
